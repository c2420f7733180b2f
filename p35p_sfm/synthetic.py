"""Synthetic scenes with a different, known focal length per image.

pycolmap's ``synthesize_dataset`` gives every camera the same intrinsics. Here
each image gets its own camera (one rig per image) and its own focal length;
the camera is moved back along its viewing direction when a long focal would
push the scene out of the frame, and every observation is re-projected with the
new camera. Two products:

- :func:`synthesize_scene_database`: a feature/match database (keypoints with
  pixel noise, verified matches with a share of outliers) whose cameras carry
  only the default guess ``f = 1.2 * max(w, h)``, as for photos without EXIF;
  the mapper has to find each focal length itself.
- :func:`render_scene_images`: textured PNG images of such a scene, for the
  end-to-end demo (features and matching run on the pictures).
- :func:`render_planar_lattice_images`: textured PNG images of points on a
  jittered lattice on one tilted plane, laid out so the rendered patches hardly
  overlap (the planar registration test and benchmark).
- :func:`render_strip_images`: an unordered collection along a long textured wall,
  each image overlapping only its neighbourhood, under random names (retrieval
  matching and the scaling benchmark); :func:`overlapping_pairs` gives its true pairs.

All return the ground-truth :class:`pycolmap.Reconstruction`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from .mapper.observations import points2D_xy

logger = logging.getLogger(__name__)

#: Focal length guessed for a photo without EXIF, as a multiple of max(width, height).
DEFAULT_PRIOR_FACTOR = 1.2

#: Part of the half-frame the scene fills (along its wider extent) after the dolly.
_FILL = 0.85
#: Closest camera distance to the scene centre, in scene radii.
_MIN_DISTANCE_RADII = 1.5

#: Demo focal factors (multiples of the default guess): some far from it on both sides.
DEMO_FOCAL_FACTORS = (0.5, 0.7, 1.0, 1.3, 1.7, 2.2, 2.6, 3.0)


def default_prior_focal(width: int, height: int) -> float:
    """The focal length pycolmap assumes for an image without EXIF: 1.2·max(w, h)."""
    return DEFAULT_PRIOR_FACTOR * max(width, height)


def _draw_focal_factors(
    num_images: int,
    focal_factors: Sequence[float] | None,
    focal_range: tuple[float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    if focal_factors is not None:
        factors = np.asarray(focal_factors, dtype=float)
        if factors.shape != (num_images,):
            raise ValueError(f"focal_factors needs {num_images} entries, got {factors.shape}")
    else:
        low, high = focal_range
        # Log-uniform: zooming in by 2x is as likely as zooming out by 2x.
        factors = np.exp(rng.uniform(np.log(low), np.log(high), num_images))
    if np.any(factors <= 0):
        raise ValueError("focal factors must be positive")
    return factors


def _project(
    camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions and depths of world points ``xyz`` (N, 3)."""
    in_cam = xyz @ cam_from_world.rotation.matrix().T + cam_from_world.translation
    depth = in_cam[:, 2]
    uv = in_cam[:, :2] / depth[:, None]
    f, cx, cy = camera.focal_length, camera.principal_point_x, camera.principal_point_y
    return uv * f + np.array([cx, cy]), depth


def _set_focal_and_frame(rec: pycolmap.Reconstruction, image: pycolmap.Image, focal: float, xyz: np.ndarray) -> None:
    """Give ``image`` its focal and dolly it until its points fill about the same part of the frame.

    Without the dolly a long focal would push the scene out of the frame and a
    short one would leave it a small blob in the middle, where focal length
    and distortion are poorly observable.
    """
    camera = rec.cameras[image.camera_id]
    params = np.array(camera.params)
    params[camera.focal_length_idxs()] = focal
    camera.params = params
    frame = rec.frames[image.frame_id]
    pose = frame.rig_from_world  # one camera per rig: cam_from_world == rig_from_world
    rotation = pose.rotation.matrix()
    centre = -rotation.T @ pose.translation
    target = xyz.mean(axis=0)
    # Never closer than this to the scene centre: the camera stays outside the point cloud.
    min_distance = _MIN_DISTANCE_RADII * np.max(np.linalg.norm(xyz - target, axis=1))
    half = np.array([camera.width, camera.height]) / 2.0
    # Fixed orientation, centre moved along the line to the scene centre; a few
    # rounds because the perspective changes as the camera moves.
    for _ in range(6):
        uv, depth = _project(camera, pycolmap.Rigid3d(pose.rotation, -rotation @ centre), xyz)
        fill = np.max(np.abs(uv - half) / half) if np.all(depth > 0) else np.inf
        if abs(fill - _FILL) < 0.02:
            break
        scale = fill / _FILL if np.isfinite(fill) else 2.0
        offset = (centre - target) * scale
        distance = np.linalg.norm(offset)
        centre = target + offset * max(1.0, min_distance / distance)
    frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, -rotation @ centre)


def _reproject_observations(rec: pycolmap.Reconstruction, rng: np.random.Generator) -> None:
    """Re-project every observation; drop those that leave the frame.

    A dropped observation's 2D point is moved to a random place in the image so
    it stays a plain unmatched keypoint (as the synthesizer's distractors are).
    """
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        cam_from_world = image.cam_from_world()
        for idx, point2D in enumerate(image.points2D):
            if not point2D.has_point3D():
                continue
            xyz = rec.points3D[point2D.point3D_id].xyz
            uv, depth = _project(camera, cam_from_world, xyz[None])
            inside = depth[0] > 0 and 0 <= uv[0, 0] < camera.width and 0 <= uv[0, 1] < camera.height
            if inside:
                point2D.xy = uv[0]
            else:
                rec.delete_observation(image.image_id, idx)
                image.points2D[idx].xy = rng.uniform([0, 0], [camera.width, camera.height])


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at ``centre`` looking at ``target``, rolled by ``roll`` radians."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    rotation = np.array([c * x + s * y, -s * x + c * y, z])  # rows: camera axes in world
    return pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)


def _flatten(rec: pycolmap.Reconstruction, rng: np.random.Generator) -> None:
    """Put every point on the plane z = 0 and the cameras on a cap above it, looking at its centre.

    Cameras all around a plane would see it edge-on or from behind; on the cap
    (10°–50° from the normal) each sees it obliquely from the same side.
    """
    for point in rec.points3D.values():
        point.xyz = np.array([point.xyz[0], point.xyz[1], 0.0])
    for frame in rec.frames.values():
        tilt = np.radians(rng.uniform(10.0, 50.0))
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        direction = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        frame.rig_from_world = _look_at(5.0 * direction, np.zeros(3), rng.uniform(-0.3, 0.3))


def _ground_truth(
    *,
    num_images: int,
    width: int,
    height: int,
    focal_factors: Sequence[float] | None,
    focal_range: tuple[float, float],
    num_points3D: int,
    num_distractors: int,
    planar: bool,
    seed: int,
    database: pycolmap.Database | None = None,
) -> tuple[pycolmap.Reconstruction, np.random.Generator]:
    rng = np.random.default_rng(seed)
    pycolmap.set_random_seed(seed)
    prior = default_prior_focal(width, height)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=num_images,
        num_cameras_per_rig=1,
        num_frames_per_rig=1,
        num_points3D=num_points3D,
        camera_width=width,
        camera_height=height,
        camera_model_id=pycolmap.CameraModelId.SIMPLE_RADIAL,
        camera_params=[prior, width / 2.0, height / 2.0, 0.0],
        camera_has_prior_focal_length=False,
        num_points2D_without_point3D=num_distractors,
        inlier_match_ratio=1.0,
    )
    rec = pycolmap.synthesize_dataset(options, database)
    if planar:
        _flatten(rec, rng)
    factors = _draw_focal_factors(num_images, focal_factors, focal_range, rng)
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    for factor, image_id in zip(factors, sorted(rec.images)):
        _set_focal_and_frame(rec, rec.images[image_id], factor * prior, xyz)
    _reproject_observations(rec, rng)
    return rec, rng


def _scene_matches(
    rec: pycolmap.Reconstruction,
    image_id1: int,
    image_id2: int,
    outlier_ratio: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, int]:
    """True matches between two images plus random wrong ones; returns (matches, num_true)."""
    image1, image2 = rec.images[image_id1], rec.images[image_id2]
    by_point = {p.point3D_id: idx for idx, p in enumerate(image2.points2D) if p.has_point3D()}
    true = np.array(
        [
            (idx, by_point[p.point3D_id])
            for idx, p in enumerate(image1.points2D)
            if p.has_point3D() and p.point3D_id in by_point
        ],
        dtype=np.uint32,
    ).reshape(-1, 2)
    num_wrong = int(round(outlier_ratio / (1.0 - outlier_ratio) * len(true)))
    # Wrong matches use keypoints not matched yet, so each keypoint appears once per pair.
    free1 = np.setdiff1d(np.arange(image1.num_points2D()), true[:, 0])
    free2 = np.setdiff1d(np.arange(image2.num_points2D()), true[:, 1])
    num_wrong = min(num_wrong, len(free1), len(free2))
    wrong = np.stack(
        [rng.choice(free1, num_wrong, replace=False), rng.choice(free2, num_wrong, replace=False)],
        axis=1,
    ).astype(np.uint32)
    return np.concatenate([true, wrong]), len(true)


def _fundamental(rec: pycolmap.Reconstruction, image_id1: int, image_id2: int) -> np.ndarray:
    image1, image2 = rec.images[image_id1], rec.images[image_id2]
    cam2_from_cam1 = image2.cam_from_world() * image1.cam_from_world().inverse()
    t = cam2_from_cam1.translation
    cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    k1 = rec.cameras[image1.camera_id].calibration_matrix()
    k2 = rec.cameras[image2.camera_id].calibration_matrix()
    return np.linalg.inv(k2).T @ cross @ cam2_from_cam1.rotation.matrix() @ np.linalg.inv(k1)


def _write_verified_pair(
    database: pycolmap.Database, rec: pycolmap.Reconstruction, image_id1: int, image_id2: int, matches: np.ndarray
) -> None:
    """The matches of an image pair, all verified inliers of the true fundamental matrix."""
    database.write_matches(image_id1, image_id2, matches)
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    geometry.F = _fundamental(rec, image_id1, image_id2)
    geometry.inlier_matches = matches
    database.write_two_view_geometry(image_id1, image_id2, geometry)


def _write_scene_matches(
    database: pycolmap.Database,
    rec: pycolmap.Reconstruction,
    rng: np.random.Generator,
    outlier_ratio: float,
    num_groups: int,
    min_num_matches: int,
) -> None:
    """Replace the database's matches with verified matches of every pair in one group (see
    :func:`synthesize_scene_database`), ``outlier_ratio`` of them wrong, and its fundamental matrix."""
    database.clear_matches()
    database.clear_two_view_geometries()
    image_ids = sorted(rec.images)
    group = {image_id: k * num_groups // len(image_ids) for k, image_id in enumerate(image_ids)}
    for i, image_id1 in enumerate(image_ids):
        for image_id2 in image_ids[i + 1 :]:
            if group[image_id1] != group[image_id2]:
                continue
            matches, num_true = _scene_matches(rec, image_id1, image_id2, outlier_ratio, rng)
            if num_true < min_num_matches:
                continue
            _write_verified_pair(database, rec, image_id1, image_id2, matches)


def synthesize_scene_database(
    database_path: Path,
    *,
    num_images: int = 10,
    width: int = 1024,
    height: int = 768,
    focal_factors: Sequence[float] | None = None,
    focal_range: tuple[float, float] = (0.5, 3.0),
    num_points3D: int = 400,
    num_distractors: int = 100,
    noise_px: float = 0.5,
    outlier_ratio: float = 0.1,
    num_groups: int = 1,
    min_num_matches: int = 15,
    planar: bool = False,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """Write a synthetic feature/match database and return its ground truth.

    Each image has its own camera (SIMPLE_RADIAL, no distortion) whose focal
    length is ``factor * 1.2 * max(width, height)``; the factors are
    ``focal_factors`` or drawn log-uniformly from ``focal_range``. The database
    cameras hold only the guess ``1.2 * max(width, height)`` with
    ``has_prior_focal_length=False``.

    Keypoints get Gaussian noise of ``noise_px`` (the ground truth stays
    noise-free). The verified matches of every pair contain a share
    ``outlier_ratio`` of wrong matches. With ``num_groups > 1`` the images are
    split into that many groups with no matches between groups: a scene that
    falls apart into several models. Pairs with fewer than ``min_num_matches``
    true matches get no matches at all. ``planar=True`` puts every point
    exactly on one plane (z = 0), seen obliquely by all cameras.

    An existing file at ``database_path`` is replaced.
    """
    if not 0 <= outlier_ratio < 1:
        raise ValueError("outlier_ratio must be in [0, 1)")
    if not 1 <= num_groups <= num_images:
        raise ValueError("num_groups must be between 1 and num_images")
    database_path = Path(database_path)
    database_path.unlink(missing_ok=True)
    with pycolmap.Database.open(database_path) as database:
        rec, rng = _ground_truth(
            num_images=num_images,
            width=width,
            height=height,
            focal_factors=focal_factors,
            focal_range=focal_range,
            num_points3D=num_points3D,
            num_distractors=num_distractors,
            planar=planar,
            seed=seed,
            database=database,
        )
        prior = default_prior_focal(width, height)
        for camera in database.read_all_cameras():
            params = np.array(camera.params)
            params[camera.focal_length_idxs()] = prior
            camera.params = params
            camera.has_prior_focal_length = False
            database.update_camera(camera)
        for image_id, image in rec.images.items():
            keypoints = database.read_keypoints(image_id)
            xy = points2D_xy(image)
            keypoints[:, :2] = xy + rng.normal(0.0, noise_px, xy.shape)
            database.update_keypoints(image_id, keypoints.astype(np.float32))
        _write_scene_matches(database, rec, rng, outlier_ratio, num_groups, min_num_matches)
    image_ids = sorted(rec.images)
    logger.info(
        "synthetic database %s: %d images, %d points, focal factors %s",
        database_path,
        num_images,
        rec.num_points3D(),
        ", ".join(f"{rec.cameras[rec.images[i].camera_id].focal_length / prior:.2f}" for i in image_ids),
    )
    return rec


def render_scene_images(
    image_dir: Path,
    *,
    num_images: int = 8,
    width: int = 1024,
    height: int = 768,
    focal_factors: Sequence[float] | None = DEMO_FOCAL_FACTORS,
    focal_range: tuple[float, float] = (0.5, 3.0),
    num_points3D: int = 400,
    num_distractors: int = 100,
    planar: bool = False,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """Render a synthetic textured scene, one PNG per image, and return its ground truth.

    The images show a textured patch at each ground-truth 2D point (pycolmap's
    ``synthesize_images``), so SIFT features and matching work on them. Each
    image has its own focal length, ``factor * 1.2 * max(width, height)``;
    by default the demo factors 0.5×–3×, several far from the guess a
    reconstruction without EXIF starts from. ``focal_factors=None`` draws them
    log-uniformly from ``focal_range``. ``image_dir`` is created if needed; the
    image names are those of the returned ground truth. ``planar=True`` as in
    :func:`synthesize_scene_database`.

    The textured patches overlap when there are too many of them, which costs
    SIFT matches: 400 points give about 230 verified matches per pair at
    1024×768, 1500 points only about 100.
    """
    if focal_factors is not None and len(focal_factors) != num_images:
        focal_factors = [focal_factors[k % len(focal_factors)] for k in range(num_images)]
    image_dir = Path(image_dir)
    image_dir.mkdir(parents=True, exist_ok=True)
    rec, _ = _ground_truth(
        num_images=num_images,
        width=width,
        height=height,
        focal_factors=focal_factors,
        focal_range=focal_range,
        num_points3D=num_points3D,
        num_distractors=num_distractors,
        planar=planar,
        seed=seed,
    )
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, image_dir)
    logger.info("rendered %d synthetic images into %s", num_images, image_dir)
    return rec


def render_planar_lattice_images(
    directory: Path,
    *,
    num_images: int = 8,
    focal_factors: Sequence[float] = (1.0, 0.6, 1.5, 2.5, 0.8, 1.2, 2.0, 3.0),
    tilt_deg: float = 35.0,
    grid: int = 20,
    width: int = 1024,
    height: int = 768,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """Render a scene whose 3D points lie exactly on one tilted plane; return its ground truth.

    The points sit on a jittered ``grid`` x ``grid`` lattice in a square of side 2 on the
    plane through the origin whose normal is tilted by ``tilt_deg`` from the z axis, so
    that the rendered patches (pycolmap's ``synthesize_images``, one PNG per image in
    ``directory``, named ``planar_00.png``, ``planar_01.png``, ...) hardly overlap. Image k
    (id and camera id k + 1) has its own SIMPLE_RADIAL camera (no distortion) of focal
    ``focal_factors[k % len] * 1.2 * max(width, height)``, looks at the origin from a
    direction 10°–30° from the plane normal and stands at the distance where the square
    fills about 80 % of the frame. Its keypoints are exactly the projections of the points
    more than 20 px inside the frame; every point seen by two or more images has a track.

    How it differs from ``render_scene_images(planar=True)``: that one flattens pycolmap's
    ``synthesize_dataset`` scene (random points moved onto z = 0, cameras 10°–50° from the
    normal, each dollied to fill 85 % of the frame, with distractor keypoints); this one
    builds the scene itself, with a lattice rather than random points (no two patches on
    top of each other, so SIFT matches nearly every point), a narrower cone of views, a
    distance set by the focal alone and no distractors.
    """
    rng = np.random.default_rng(seed)
    tilt = math.radians(tilt_deg)
    normal = np.array([0.0, math.sin(tilt), math.cos(tilt)])
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(normal, e1)
    lattice = (np.arange(grid) + 0.5) / grid * 2 - 1
    u, v = np.meshgrid(lattice, lattice)
    uv = np.stack([u.ravel(), v.ravel()], axis=1) + rng.uniform(-0.3, 0.3, (grid * grid, 2)) / grid
    xyz = uv[:, :1] * e1 + uv[:, 1:] * e2

    rec = pycolmap.Reconstruction()
    observations: dict[int, list[tuple[int, int]]] = {}
    for k in range(num_images):
        image_id = camera_id = k + 1
        focal = focal_factors[k % len(focal_factors)] * DEFAULT_PRIOR_FACTOR * max(width, height)
        camera = pycolmap.Camera.create_from_model_name(camera_id, "SIMPLE_RADIAL", focal, width, height)
        rec.add_camera_with_trivial_rig(camera)
        # Viewing direction: the plane normal turned by up to 30° about a random axis.
        angle = math.radians(rng.uniform(10, 30))
        axis = np.cross(normal, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        direction = pycolmap.Rotation3d(axis * angle).matrix() @ normal  # from the origin to the camera
        distance = 1.0 * focal / (0.8 * min(width, height) / 2) * 1.1
        centre = direction * distance
        forward = -direction
        right = np.cross(forward, rng.normal(size=3) * 0.1 + np.array([0.0, 1.0, 0.0]))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        in_cam = xyz @ rotation.T + cam_from_world.translation
        projected = focal * in_cam[:, :2] / in_cam[:, 2:] + np.array([width / 2, height / 2])
        inside = np.flatnonzero(
            (in_cam[:, 2] > 0) & np.all((projected >= 20) & (projected < np.array([width, height]) - 20), axis=1)
        )
        image = pycolmap.Image(
            name=f"planar_{k:02d}.png", keypoints=projected[inside], camera_id=camera_id, image_id=image_id
        )
        rec.add_image_with_trivial_frame(image, cam_from_world)
        for point2D_idx, point_index in enumerate(inside):
            observations.setdefault(int(point_index), []).append((image_id, point2D_idx))
    for point_index, elements in observations.items():
        if len(elements) >= 2:
            track = pycolmap.Track([pycolmap.TrackElement(i, j) for i, j in elements])
            rec.add_point3D(xyz[point_index], track)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, directory)
    return rec


def render_strip_images(
    directory: Path,
    *,
    num_images: int = 30,
    width: int = 640,
    height: int = 480,
    points_per_image: int = 250,
    overlap: float = 4.0,
    focal_range: tuple[float, float] = (0.6, 2.0),
    relief: float = 0.4,
    seed: int = 0,
    render: bool = True,
) -> pycolmap.Reconstruction:
    """Images along a long textured wall, in random order under random names; return the ground truth.

    The wall is the strip 0 <= x <= L, 0 <= z <= 3 of the plane y = 0, with 3D relief of up to
    ``relief`` in y (not planar). Camera k looks at the wall from y < 0 at x = k * step and
    sees a window about 3 wide; the windows of neighbouring cameras overlap, each image
    sharing points with the ``overlap`` nearest cameras on each side and with no others. Each
    camera has its own SIMPLE_RADIAL camera (no distortion) whose focal length is drawn
    log-uniformly from ``focal_range`` times the default guess ``1.2 * max(w, h)`` (the
    camera stands where its window has the same size), a random yaw, pitch and roll of a few
    degrees. Names are random (``<8 hex digits>.png``), image ids follow the shuffled order.
    With ``render`` the images are drawn into ``directory`` (pycolmap's ``synthesize_images``).
    """
    rng = np.random.default_rng(seed)
    window = 3.0  # wall width each camera sees
    step = window / (overlap + 1.0)
    length = step * (num_images - 1) + window
    density = points_per_image / (window * 3.0 * 0.8)
    num_points = int(density * length * 3.0)
    xyz = np.stack(
        [rng.uniform(0, length, num_points), rng.uniform(-relief, relief, num_points), rng.uniform(0, 3.0, num_points)],
        axis=1,
    )
    order = rng.permutation(num_images)
    names = sorted({rng.bytes(4).hex() for _ in range(num_images * 2)})
    names = [f"{name}.png" for name in rng.permutation(names)[:num_images]]
    prior = DEFAULT_PRIOR_FACTOR * max(width, height)
    factors = np.exp(rng.uniform(np.log(focal_range[0]), np.log(focal_range[1]), num_images))
    rec = pycolmap.Reconstruction()
    observations: dict[int, list[tuple[int, int]]] = {}
    for image_id, position in enumerate(order, start=1):
        focal = factors[image_id - 1] * prior
        camera = pycolmap.Camera.create_from_model_name(image_id, "SIMPLE_RADIAL", focal, width, height)
        rec.add_camera_with_trivial_rig(camera)
        target = np.array([window / 2 + position * step, 0.0, 1.5])
        distance = focal * window * 0.9 / width
        yaw, pitch = rng.uniform(-0.08, 0.08, 2)
        centre = target + distance * np.array([np.sin(yaw), -np.cos(yaw), np.sin(pitch)])
        cam_from_world = _look_at(centre, target, rng.uniform(-0.1, 0.1))
        rotation = cam_from_world.rotation.matrix()
        in_cam = xyz @ rotation.T + cam_from_world.translation
        projected = focal * in_cam[:, :2] / in_cam[:, 2:] + np.array([width / 2, height / 2])
        inside = np.flatnonzero(
            (in_cam[:, 2] > 0) & np.all((projected >= 8) & (projected < np.array([width, height]) - 8), axis=1)
        )
        image = pycolmap.Image(
            name=names[image_id - 1], keypoints=projected[inside], camera_id=image_id, image_id=image_id
        )
        rec.add_image_with_trivial_frame(image, cam_from_world)
        for point2D_idx, point_index in enumerate(inside):
            observations.setdefault(int(point_index), []).append((image_id, point2D_idx))
    for point_index, elements in observations.items():
        if len(elements) >= 2:
            rec.add_point3D(xyz[point_index], pycolmap.Track([pycolmap.TrackElement(i, j) for i, j in elements]))
    if render:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        pycolmap.set_random_seed(seed)  # the patches' textures: the same images every time
        pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, directory)
    return rec


def overlapping_pairs(rec: pycolmap.Reconstruction, min_shared: int = 15) -> set[tuple[str, str]]:
    """Name pairs (sorted) of the ground truth's images that see at least ``min_shared`` common points."""
    shared: dict[tuple[int, int], int] = {}
    for point in rec.points3D.values():
        ids = sorted({element.image_id for element in point.track.elements})
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                shared[ids[a], ids[b]] = shared.get((ids[a], ids[b]), 0) + 1
    names = {image_id: image.name for image_id, image in rec.images.items()}
    return {
        tuple(sorted((names[a], names[b])))  # type: ignore[misc]
        for (a, b), count in shared.items()
        if count >= min_shared
    }


def _write_strip_images(
    database: pycolmap.Database, truth: pycolmap.Reconstruction, prior: float, noise_px: float, rng: np.random.Generator
) -> None:
    """The truth's cameras (the default guess ``prior``, no prior flag), rigs, frames and images,
    with its 2D points plus Gaussian noise of ``noise_px`` as keypoints."""
    for camera_id in sorted(truth.cameras):
        camera = truth.cameras[camera_id]
        guess = pycolmap.Camera.create_from_model_name(camera_id, "SIMPLE_RADIAL", prior, camera.width, camera.height)
        guess.has_prior_focal_length = False
        database.write_camera(guess, use_camera_id=True)
    for rig_id in sorted(truth.rigs):
        database.write_rig(truth.rigs[rig_id], use_rig_id=True)
    for image_id in sorted(truth.images):
        image = truth.images[image_id]
        database.write_image(
            pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id), use_image_id=True
        )
        database.write_frame(truth.frames[image.frame_id], use_frame_id=True)
        xy = points2D_xy(image)
        database.write_keypoints(image_id, (xy + rng.normal(0.0, noise_px, xy.shape)).astype(np.float32))


def synthesize_strip_database(
    database_path: Path,
    *,
    num_images: int = 20,
    cut: int | None = None,
    cut_matches: int = 25,
    cut_span: int = 1,
    width: int = 640,
    height: int = 480,
    points_per_image: int = 250,
    overlap: float = 5.0,
    noise_px: float = 0.5,
    outlier_ratio: float = 0.1,
    min_num_matches: int = 15,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """A feature/match database of :func:`render_strip_images`' wall (not rendered); its ground truth.

    With ``cut`` the strip links weakly in one place: of the image pairs that straddle the
    boundary between the ``cut`` leftmost images and the others, only those at most ``cut_span``
    places apart along the strip keep matches, ``cut_matches`` of their true ones each (plus the
    share of wrong ones): too few for an image of one side to register into a model of the
    other, enough to show they belong together. Without it every overlapping pair is matched
    (the same scene, unsplit).

    Keypoints, cameras and matches as in :func:`synthesize_scene_database` (Gaussian noise of
    ``noise_px``, ``outlier_ratio`` wrong matches per pair, default focal guess without a prior,
    pairs with fewer than ``min_num_matches`` true matches left out). An existing file at
    ``database_path`` is replaced.
    """
    if cut is not None and not 0 < cut < num_images:
        raise ValueError(f"cut must be between 1 and {num_images - 1}, got {cut}")
    database_path = Path(database_path)
    truth = render_strip_images(
        database_path.parent,
        num_images=num_images,
        width=width,
        height=height,
        points_per_image=points_per_image,
        overlap=overlap,
        seed=seed,
        render=False,
    )
    rng = np.random.default_rng(seed + 1)
    # Position along the wall (left to right) of each image.
    rank = {
        image_id: k
        for k, image_id in enumerate(sorted(truth.images, key=lambda i: truth.images[i].projection_center()[0]))
    }
    database_path.unlink(missing_ok=True)
    with pycolmap.Database.open(database_path) as database:
        _write_strip_images(database, truth, default_prior_focal(width, height), noise_px, rng)
        image_ids = sorted(truth.images)
        for i, image_id1 in enumerate(image_ids):
            for image_id2 in image_ids[i + 1 :]:
                left, right = sorted((rank[image_id1], rank[image_id2]))
                crosses = cut is not None and left < cut <= right
                if crosses and right - left > cut_span:
                    continue
                matches, num_true = _scene_matches(truth, image_id1, image_id2, outlier_ratio, rng)
                if num_true < min_num_matches:
                    continue
                if crosses:
                    true = rng.choice(num_true, min(cut_matches, num_true), replace=False)
                    wrong = num_true + np.arange(int(round(len(true) * (len(matches) - num_true) / num_true)))
                    matches = matches[np.concatenate([true, wrong])]
                _write_verified_pair(database, truth, image_id1, image_id2, matches)
    return truth
