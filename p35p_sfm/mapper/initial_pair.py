"""The initial pair: its untrusted focal lengths (two-view math), then its registration.

The initial pair's untrusted focal lengths are found before it is triangulated
(:func:`calibrate_initial_pair`): a structure built on the default guess would be
too distorted for the next images to register into it.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from ..geometry import estimate_pose_focal
from .bundle import adjust_global_bundle
from .options import MapperConfig, triangulator_options
from .registration import RegistrationResult, focal_is_trusted, notify_registered, ransac_options, set_focal
from .session import MappingSession

logger = logging.getLogger(__name__)

# Work budgets of the focal search, fixed rather than settings: each lies where more work stops
# changing the outcome, so it only trades time, and a user has no figure to set it by.
#: P3.5P iterations per scoring view: good candidates have a high inlier ratio, bad ones score badly anyway.
_SCORING_VIEW_ITERATIONS = 300
#: Tracks per scoring view (a random subset beyond): a few hundred tell good focal lengths from bad ones.
_SCORING_TRACKS = 300
#: Points in front of both cameras choose between decompositions: a few hundred vote as all would.
_POSE_VOTERS = 200
#: RANSAC trials of a pair's F and H. The matches are verified already (inlier ratio near 1):
#: pycolmap's default of at least 1000 would cost more than the rest of the fit. Capped: the
#: homography of a non-planar pair finds few inliers and would use every trial.
_TWO_VIEW_MIN_TRIALS = 100
_TWO_VIEW_MAX_TRIALS = 2000


# --------------------------------------------------------------------------- initial focal lengths


def _centred_keypoints(session: MappingSession, image_id: int) -> np.ndarray:
    camera = session.reconstruction.cameras[session.reconstruction.images[image_id].camera_id]
    return session.keypoints(image_id) - np.array([camera.principal_point_x, camera.principal_point_y])


def essential_focal(F: np.ndarray, focal1: float, min_focal2: float, max_focal2: float) -> float:
    """The focal of image 2 that makes ``K2ᵀ F K1`` closest to an essential matrix, in a range.

    ``F`` maps principal-point-centred pixels. With ``E = diag(f, f, 1) M``, ``M = F K1`` of
    rank 2, and ``w = f²``, the two non-zero squared singular values of ``E`` have the sum
    ``T = a w + c`` and the product ``P = p w² + q w`` (``A = M Mᵀ``: ``a = A00 + A11``,
    ``c = A22``, ``p`` the upper-left 2×2 minor, ``q`` the other two principal minors).
    They are most nearly equal where ``P / T²`` peaks, at ``w = q c / (a q - 2 p c)``; the
    ratio rises up to that point and falls after it, so outside the range the nearer end wins.
    """
    m = F @ np.diag([focal1, focal1, 1.0])
    A = m @ m.T
    a, c = A[0, 0] + A[1, 1], A[2, 2]
    p = A[0, 0] * A[1, 1] - A[0, 1] ** 2
    q = A[0, 0] * A[2, 2] - A[0, 2] ** 2 + A[1, 1] * A[2, 2] - A[1, 2] ** 2
    denominator = a * q - 2 * p * c
    # No peak (ratio rising for every w): the largest focal is the best one.
    w = q * c / denominator if denominator > 0 else math.inf
    return float(np.clip(math.sqrt(w), min_focal2, max_focal2))


def _triangulate_midpoint(rotation: np.ndarray, t: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Mid-point triangulation in camera-1 coordinates (camera 2 = ``[R | t]``); NaN behind a camera.

    ``n1``, ``n2`` are (N, 2) normalised image points.
    """
    rays1 = np.column_stack([n1, np.ones(len(n1))])
    rays2 = np.column_stack([n2, np.ones(len(n2))]) @ rotation  # rows: R^T r2
    centre2 = -rotation.T @ t
    # Depths l1, l2 minimising |l1 r1 - (c2 + l2 r2)|: a 2x2 system per point.
    a11 = np.einsum("ij,ij->i", rays1, rays1)
    a12 = -np.einsum("ij,ij->i", rays1, rays2)
    a22 = np.einsum("ij,ij->i", rays2, rays2)
    b1 = rays1 @ centre2
    b2 = -(rays2 @ centre2)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a11 * a22 - a12 * a12
        l1 = (b1 * a22 - a12 * b2) / det
        l2 = (a11 * b2 - a12 * b1) / det
    points = 0.5 * (l1[:, None] * rays1 + centre2 + l2[:, None] * rays2)
    points[~((l1 > 0) & (l2 > 0))] = np.nan
    return points


def _relative_pose(E: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of camera 2: the decomposition of ``E`` with most points in front of both cameras."""
    u, _, vt = np.linalg.svd(E)
    u *= np.sign(np.linalg.det(u))
    vt *= np.sign(np.linalg.det(vt))
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    candidates = [(r, t) for r in (u @ w @ vt, u @ w.T @ vt) for t in (u[:, 2], -u[:, 2])]
    in_front = [np.isfinite(_triangulate_midpoint(r, t, n1, n2)[:, 0]).sum() for r, t in candidates]
    return candidates[int(np.argmax(in_front))]


def _view_cost(config: MapperConfig, view: _ScoringView, points3D: np.ndarray) -> float:
    """How badly an image fits a triangulated pair: mean truncated squared error (MSAC), pixels².

    The image is registered into ``points3D`` by P3.5P; points the pair could
    not triangulate count as outliers.
    """
    threshold2 = config.init_max_error**2
    valid = np.all(np.isfinite(points3D), axis=1)
    if valid.sum() < config.abs_pose_min_num_inliers:
        return threshold2
    options = dataclasses.replace(
        ransac_options(config, view.camera, view.image_id), max_iterations=_SCORING_VIEW_ITERATIONS
    )
    estimate = estimate_pose_focal(
        view.points2D[valid], points3D[valid], (0.0, 0.0), max_error=config.init_max_error, options=options
    )
    if estimate is None:
        return threshold2
    pose = estimate.cam_from_world
    in_cam = points3D[valid] @ pose.rotation.matrix().T + pose.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = estimate.focal_length * in_cam[:, :2] / in_cam[:, 2:3]
    errors2 = np.sum((projected - view.points2D[valid]) ** 2, axis=1)
    errors2[~np.isfinite(errors2) | (in_cam[:, 2] <= 0)] = threshold2
    return float((np.minimum(errors2, threshold2).sum() + (~valid).sum() * threshold2) / len(valid))


@dataclass
class _ScoringView:
    """An image that judges focal candidates of an initial pair through the tracks it shares with it."""

    image_id: int
    camera: pycolmap.Camera
    rows: np.ndarray  # rows of the pair's matches that this image also sees
    points2D: np.ndarray  # its principal-point-centred pixels of those tracks


def _scoring_views(
    session: MappingSession, image_id1: int, image_id2: int, pair_idx1: np.ndarray, count: int
) -> list[_ScoringView]:
    """The ``count`` images sharing most tracks (at least the registration minimum) with the pair."""
    graph = session.correspondence_graph
    rec = session.reconstruction
    config = session.config
    views = []
    for image_id in rec.images:
        if image_id in (image_id1, image_id2) or graph.num_matches_between_images(image_id1, image_id) == 0:
            continue
        matches = graph.extract_matches_between_images(image_id1, image_id)
        _, rows, cols = np.intersect1d(pair_idx1, matches[:, 0], return_indices=True)
        if len(rows) >= config.abs_pose_min_num_inliers:
            views.append((len(rows), image_id, rows, matches[cols, 1]))
    views.sort(key=lambda v: v[0], reverse=True)
    rng = np.random.default_rng(config.seed)
    chosen = []
    for _, image_id, rows, idx in views[:count]:
        if len(rows) > _SCORING_TRACKS:
            keep = rng.choice(len(rows), _SCORING_TRACKS, replace=False)
            rows, idx = rows[keep], idx[keep]
        camera = rec.cameras[rec.images[image_id].camera_id]
        chosen.append(_ScoringView(image_id, camera, rows, _centred_keypoints(session, image_id)[idx]))
    return chosen


def _grid_search(cost, dims: int, low: float, high: float, steps: int) -> tuple[np.ndarray, object]:
    """Minimise ``cost(coords)`` over a ``dims``-D grid on [low, high], then a finer grid around the best.

    ``cost`` returns ``(value, payload)``; gives the best coordinates and their payload.
    """
    coarse = np.linspace(low, high, steps)
    step = coarse[1] - coarse[0]
    best = None
    for coords in np.array(np.meshgrid(*[coarse] * dims, indexing="ij")).reshape(dims, -1).T:
        value, payload = cost(coords)
        if best is None or value < best[0]:
            best = (value, coords, payload)
    offsets = np.linspace(-step, step, 7 if dims == 1 else 5)
    centre = best[1]
    for delta in np.array(np.meshgrid(*[offsets] * dims, indexing="ij")).reshape(dims, -1).T:
        if not np.any(delta):
            continue
        value, payload = cost(centre + delta)
        if value < best[0]:
            best = (value, centre + delta, payload)
    return best[1], best[2]


@dataclass
class _TwoViewModels:
    """F and H of a pair's verified matches (principal-point-centred pixels)."""

    matches: np.ndarray  # (N, 2) point2D indices
    x1: np.ndarray
    x2: np.ndarray
    fundamental: dict
    homography: dict | None

    @property
    def homography_ratio(self) -> float:
        """H inliers / F inliers: near 1 when one plane explains the matches."""
        if self.homography is None:
            return 0.0
        return self.homography["num_inliers"] / max(self.fundamental["num_inliers"], 1)


def _two_view_models(session: MappingSession, image_id1: int, image_id2: int) -> _TwoViewModels | None:
    """F and H of a pair (cached per session); None when F has fewer inliers than a registration needs."""
    key = (image_id1, image_id2)
    if key in session.two_view_models:
        return session.two_view_models[key]
    config = session.config
    matches = session.correspondence_graph.extract_matches_between_images(image_id1, image_id2)
    x1 = _centred_keypoints(session, image_id1)[matches[:, 0]]
    x2 = _centred_keypoints(session, image_id2)[matches[:, 1]]
    ransac = pycolmap.RANSACOptions(
        max_error=config.init_max_error,
        random_seed=config.seed,
        min_num_trials=_TWO_VIEW_MIN_TRIALS,
        max_num_trials=_TWO_VIEW_MAX_TRIALS,
    )
    fundamental = pycolmap.estimate_fundamental_matrix(x1, x2, ransac)
    models = None
    if fundamental is not None and fundamental["num_inliers"] >= config.abs_pose_min_num_inliers:
        homography = pycolmap.estimate_homography_matrix(x1, x2, ransac)
        models = _TwoViewModels(matches, x1, x2, fundamental, homography)
    session.two_view_models[key] = models
    return models


def pair_fixes_focals(session: MappingSession, image_id1: int, image_id2: int) -> bool:
    """Whether the pair's geometry can fix its untrusted focal lengths.

    Two unknown focal lengths (distinct cameras) need a pair that is not dominated
    by one plane: H inliers below ``init_max_homography_ratio`` × F inliers (as
    COLMAP's two-view classification tells planar from general). A pair with a
    trusted focal, or one shared camera, needs no more than the third view.
    """
    rec = session.reconstruction
    camera1 = rec.cameras[rec.images[image_id1].camera_id]
    camera2 = rec.cameras[rec.images[image_id2].camera_id]
    if camera1.camera_id == camera2.camera_id:
        return True
    if focal_is_trusted(session, camera1) or focal_is_trusted(session, camera2):
        return True
    models = _two_view_models(session, image_id1, image_id2)
    if models is None:
        return True  # no F to judge by: calibration fails anyway and the registration decides
    return models.homography_ratio < session.config.init_max_homography_ratio


def _too_thin_to_calibrate(
    session: MappingSession,
    image_id1: int,
    image_id2: int,
    num_inliers: int,
    planar_two_unknowns: bool,
    views: Sequence[_ScoringView],
) -> bool:
    """Whether the pair's focal lengths are left as the database has them, as stock's are.

    A few dozen tracks in the judging views, from noisy matches, let a wrong focal pair score
    best (docs/log/foreign-databases.md); only where the evidence is thin twice over: a pair below
    the strict inlier requirement (chosen after a relaxation) or planar with two unknown focal
    lengths (two cameras), and fewer than ``init_calibration_min_tracks`` tracks. Clean small
    scenes share few tracks too but calibrate well.
    """
    config = session.config
    thin_pair = num_inliers < config.init_min_num_inliers or planar_two_unknowns
    num_tracks = sum(len(view.rows) for view in views)
    if not (thin_pair and num_tracks < config.init_calibration_min_tracks):
        return False
    logger.info(
        "initial pair %d + %d: %d tracks in the judging views < %d, focal lengths left as they are",
        image_id1,
        image_id2,
        num_tracks,
        config.init_calibration_min_tracks,
    )
    return True


def calibrate_initial_pair(
    session: MappingSession, image_id1: int, image_id2: int
) -> tuple[float, float, pycolmap.Rigid3d] | None:
    """Focal lengths and relative pose for an initial pair whose focal lengths are not trusted.

    Two views hardly fix two focal lengths. In a general scene the fundamental
    matrix leaves at least a one-parameter family of focal pairs (exactly that
    when the optical axes meet, as for cameras aimed at one object): for each
    focal of image 1 on a log grid, the focal of image 2 that makes
    ``K2ᵀ F K1`` essential. A planar scene (one homography explains the
    matches) leaves both focal lengths free, searched on a 2-D grid with the
    poses from the homography (both decompositions that keep the points in
    front). Each candidate is judged by the two images
    sharing most tracks with the pair: the pair is triangulated with the
    candidate focals and each image registered into it by P3.5P; the candidate
    whose structure they fit best wins and is refined on a finer grid. A
    trusted focal stays fixed; images sharing one camera get one focal.

    Returns:
        ``(focal1, focal2, cam2_from_cam1)``, or None when both focal lengths are
        trusted, the two-view geometry fails or no other image shares enough
        tracks with the pair.
    """
    rec = session.reconstruction
    camera1 = rec.cameras[rec.images[image_id1].camera_id]
    camera2 = rec.cameras[rec.images[image_id2].camera_id]
    free1 = not focal_is_trusted(session, camera1)
    free2 = not focal_is_trusted(session, camera2)
    if not (free1 or free2):
        return None
    models = _two_view_models(session, image_id1, image_id2)
    if models is None:
        return None
    planar = models.homography_ratio >= session.config.init_max_homography_ratio
    inliers = np.asarray((models.homography if planar else models.fundamental)["inlier_mask"], dtype=bool)
    # A plane leaves one more focal free after three views: it takes a fourth to judge.
    views = _scoring_views(session, image_id1, image_id2, models.matches[inliers][:, 0], count=2)
    if not views or (planar and len(views) < 2):
        return None
    two_unknowns = free1 and free2 and camera1.camera_id != camera2.camera_id
    if _too_thin_to_calibrate(session, image_id1, image_id2, int(inliers.sum()), planar and two_unknowns, views):
        return None
    search = _FocalSearch(session.config, camera1, camera2, free1, free2, models, inliers, planar, views)
    f1, f2, rotation, translation = search.run()
    logger.info(
        "initial pair focal lengths %.1f, %.1f (x max(w,h): %.2f, %.2f)%s, judged by images %s (%s tracks)",
        f1,
        f2,
        f1 / search.size1,
        f2 / search.size2,
        " on a plane" if planar else "",
        [v.image_id for v in views],
        [len(v.rows) for v in views],
    )
    return f1, f2, pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation)


class _FocalSearch:
    """The grid search of :func:`calibrate_initial_pair`: candidate focal pairs, the relative
    poses each allows, and their cost in the scoring views."""

    def __init__(
        self,
        config: MapperConfig,
        camera1: pycolmap.Camera,
        camera2: pycolmap.Camera,
        free1: bool,
        free2: bool,
        models: _TwoViewModels,
        inliers: np.ndarray,
        planar: bool,
        views: list[_ScoringView],
    ) -> None:
        self.config, self.camera1, self.camera2 = config, camera1, camera2
        self.free1, self.free2, self.planar, self.views = free1, free2, planar, views
        self.fundamental, self.homography = models.fundamental, models.homography
        self.x1, self.x2 = models.x1[inliers], models.x2[inliers]
        self.size1 = max(camera1.width, camera1.height)
        self.size2 = max(camera2.width, camera2.height)
        self.shared = camera1.camera_id == camera2.camera_id
        self.two_free = free1 and free2 and not self.shared and planar
        # Points in front of both cameras choose between decompositions: a few hundred vote as all would.
        self.voters = np.linspace(0, len(self.x1) - 1, min(len(self.x1), _POSE_VOTERS)).astype(int)

    def run(self) -> tuple[float, float, np.ndarray, np.ndarray]:
        """The best focal pair on the grid (refined on a finer one) and its relative pose (R, t)."""
        config = self.config
        coords, (rotation, translation) = _grid_search(
            self.cost,
            2 if self.two_free else 1,
            math.log(config.init_focal_search_min_ratio),
            math.log(config.init_focal_search_max_ratio),
            config.init_focal_search_steps if not self.two_free else (config.init_focal_search_steps + 1) // 2 + 3,
        )
        f1, f2 = self.focals(coords)
        return f1, f2, rotation, translation

    def focals(self, coords: np.ndarray) -> tuple[float, float]:
        """Candidate focal pair at search coordinates (log focal ratios of the free images)."""
        size1, size2 = self.size1, self.size2
        if self.two_free:
            return size1 * math.exp(coords[0]), size2 * math.exp(coords[1])
        f = math.exp(coords[0])
        if self.shared:  # one camera for both images (single-camera mode): one focal
            return size1 * f, size1 * f
        if not self.free1:
            return self.camera1.mean_focal_length(), size2 * f
        if not self.free2:
            return size1 * f, self.camera2.mean_focal_length()
        config = self.config
        return size1 * f, essential_focal(
            self.fundamental["F"], size1 * f, config.min_focal_ratio * size2, config.max_focal_ratio * size2
        )

    def poses(self, f1: float, f2: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Relative poses (R, t) the two-view geometry allows for these focal lengths."""
        n1, n2 = self.x1[self.voters] / f1, self.x2[self.voters] / f2
        if not self.planar:
            E = np.diag([f2, f2, 1.0]) @ self.fundamental["F"] @ np.diag([f1, f1, 1.0])
            return [_relative_pose(E, n1, n2)]
        # A plane leaves two decompositions with the points in front; the views decide.
        normalised = np.diag([1 / f2, 1 / f2, 1.0]) @ self.homography["H"] @ np.diag([f1, f1, 1.0])
        _, rotations, translations, _ = cv2.decomposeHomographyMat(normalised, np.eye(3))
        candidates = [(r, t.ravel()) for r, t in zip(rotations, translations)]
        in_front = [np.isfinite(_triangulate_midpoint(r, t, n1, n2)[:, 0]).sum() for r, t in candidates]
        return [c for c, n in zip(candidates, in_front) if n >= 0.9 * max(in_front)]

    def cost(self, coords: np.ndarray) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
        """Summed :func:`_view_cost` of the views for the candidate at ``coords``, with its best pose."""
        f1, f2 = self.focals(coords)
        best = None
        for rotation, translation in self.poses(f1, f2):
            total = 0.0
            for view in self.views:
                points = _triangulate_midpoint(rotation, translation, self.x1[view.rows] / f1, self.x2[view.rows] / f2)
                total += _view_cost(self.config, view, points)
            if best is None or total < best[0]:
                best = (total, (rotation, translation))
        return best


# --------------------------------------------------------------------------- initialisation


def find_initial_pair(session: MappingSession) -> tuple[int, int, pycolmap.Rigid3d] | None:
    """The next untried initial pair, relaxing the requirements when none is left.

    A pair that cannot fix its two unknown focal lengths (:func:`pair_fixes_focals`)
    is passed over while another pair is left, relaxed or not; once none is, the planar
    pairs passed over are tried in the order they were offered (remembered by the session:
    the mapper offers a pair once per relaxation, and the relaxations may have run out in an
    earlier call).
    """
    mapper = session.mapper
    options = session.mapper_options
    check = session.config.init_calibrate_focal
    while True:
        found = mapper.find_initial_image_pair(options, -1, -1)  # -1: let the mapper choose
        if found is not None:
            (image_id1, image_id2), cam2_from_cam1 = found
            if not check or pair_fixes_focals(session, image_id1, image_id2):
                return image_id1, image_id2, cam2_from_cam1
            logger.info("initial pair %d + %d: planar, cannot fix two focal lengths", image_id1, image_id2)
            if all(pair[:2] != (image_id1, image_id2) for pair in session.planar_pairs):
                session.planar_pairs.append((image_id1, image_id2, cam2_from_cam1))
            continue
        if session.init_relaxations >= session.config.init_num_relaxations:
            return session.planar_pairs.pop(0) if session.planar_pairs else None
        # Like stock COLMAP: halve the minimum inliers, then the minimum angle, in turn.
        session.init_relaxations += 1
        if session.init_relaxations % 2 == 1:
            options.init_min_num_inliers = max(1, options.init_min_num_inliers // 2)
        else:
            options.init_min_tri_angle /= 2
        mapper.reset_initialization_stats()
        logger.info(
            "relaxing the initial pair: min inliers %d, min angle %.1f°",
            options.init_min_num_inliers,
            options.init_min_tri_angle,
        )


class InitOutcome(enum.Enum):
    """What became of an attempt to start a model (:func:`initialize_model`)."""

    #: The pair is registered, triangulated and adjusted: grow the model from it.
    INITIALIZED = "initialized"
    #: The pair kept too few 3D points (or lost a frame): discard the model and try again
    #: (the mapper will not offer this pair again).
    PAIR_FAILED = "pair failed"
    #: No initial pair is left, even with the requirements relaxed: no more models.
    NO_PAIR_LEFT = "no pair left"


def initialize_model(session: MappingSession) -> InitOutcome:
    """Start the session's model: find an initial pair, set its focal lengths
    (:func:`calibrate_initial_pair`), register, triangulate and bundle-adjust it."""
    config = session.config
    mapper = session.mapper
    rec = session.reconstruction
    options = session.mapper_options
    pair = find_initial_pair(session)
    if pair is None:
        return InitOutcome.NO_PAIR_LEFT
    image_id1, image_id2, cam2_from_cam1 = pair
    calibration = calibrate_initial_pair(session, image_id1, image_id2) if config.init_calibrate_focal else None
    if calibration is not None:
        focal1, focal2, cam2_from_cam1 = calibration
        for image_id, focal in ((image_id1, focal1), (image_id2, focal2)):
            set_focal(rec.cameras[rec.images[image_id].camera_id], focal)
    # Positional: the binding's keyword names are wrong.
    mapper.register_initial_image_pair(options, image_id1, image_id2, cam2_from_cam1)
    session.mapper_frame_ids = {rec.images[i].frame_id for i in (image_id1, image_id2)}
    init_tri = triangulator_options(config, min_angle=options.init_min_tri_angle)
    for image_id in (image_id1, image_id2):
        mapper.triangulate_image(init_tri, image_id)
    # Two views hardly constrain focal lengths (not at all when the optical axes meet):
    # refined here calibrated ones wander off; the third image and global BA calibrate them.
    # A pair left at the database's guess is refined as stock refines it: held at a wrong
    # focal, its points miss the filter's threshold and the pair is lost.
    refine = calibration is None and config.init_refine_uncalibrated
    adjust_global_bundle(session, refine_intrinsics=refine)
    rec.normalize()
    mapper.filter_points(options)
    # A pair that keeps fewer points than the inliers it was chosen for is thin structure for
    # the next views' focal lengths (docs/benchmarks.md): pass it over while the requirements are strict.
    min_points = max(config.abs_pose_min_num_inliers, options.init_min_num_inliers)
    if rec.num_reg_frames() < 2 or rec.num_points3D() < min_points:
        logger.info("initial pair %d + %d failed: %d points", image_id1, image_id2, rec.num_points3D())
        return InitOutcome.PAIR_FAILED
    for image_id in (image_id1, image_id2):
        image = rec.images[image_id]
        xy = session.keypoints(image_id)[image.get_observation_point2D_idxs()]
        notify_registered(
            session,
            RegistrationResult(
                image_id=image_id,
                registered=True,
                reason="",
                estimator="initial-pair",
                num_correspondences=len(xy),
                num_inliers=len(xy),
                focal_length=rec.cameras[image.camera_id].mean_focal_length(),
                points2D=xy,
                inlier_mask=np.ones(len(xy), dtype=bool),
            ),
        )
    logger.info(
        "initial pair %s + %s: %d points", rec.images[image_id1].name, rec.images[image_id2].name, rec.num_points3D()
    )
    return InitOutcome.INITIALIZED
