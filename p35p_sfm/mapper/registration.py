"""Registration of the next image: 2D-3D correspondences, then P3.5P or calibrated absolute pose.

An image whose focal length is not trusted is registered by
:func:`p35p_sfm.geometry.estimate_pose_focal` (LO-RANSAC around Wu's P3.5P, which,
unlike P4Pf, also works on planar scenes); an image with a trusted focal goes through
pycolmap's calibrated absolute pose estimator. The inliers continue their tracks and
the image's other matches are triangulated.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from ..events import ImageRegistered
from ..geometry import RansacOptions, estimate_pose_focal, relative_focal_sigma
from .observations import observations, observed_point3D_ids, point3D_id_lookup, points3D_xyz
from .options import MapperConfig
from .session import MappingSession

logger = logging.getLogger(__name__)


_INVALID_POINT3D_ID = pycolmap.INVALID_POINT3D_ID

#: P3.5P iterations when a focal length is re-estimated (fixed, not a setting: the observations
#: passed bundle adjustment and filtering, nearly all are inliers, so more iterations find nothing).
_REVISIT_ITERATIONS = 200


@dataclass
class RegistrationResult:
    """Outcome of :func:`register_image`."""

    image_id: int
    registered: bool
    reason: str  # why it failed; "" on success
    estimator: str  # "p35p" (focal estimated), "p3p" (focal trusted) or "structure-less" (2D-2D)
    num_correspondences: int = 0
    num_inliers: int = 0
    focal_length: float = math.nan
    focal_sigma_ratio: float = math.nan  # σ_f / f of a P3.5P focal (Gauss-Newton, on the inliers)
    points2D: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) pixels of the 2D-3D matches
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) their 3D points, before it joined
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (N,)


def notify_registered(session: MappingSession, result: RegistrationResult) -> None:
    """Send the session's observers :class:`ImageRegistered` for a registered image."""
    session.notify(
        ImageRegistered(
            reconstruction=session.reconstruction,
            image_id=result.image_id,
            points2D=result.points2D,
            inlier_mask=result.inlier_mask,
            focal_length=result.focal_length,
            estimator=result.estimator,
        )
    )


def find_2d3d_correspondences(session: MappingSession, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of an unregistered image through the correspondence graph.

    Every 2D point of ``image_id`` matched to a triangulated point of a
    registered image (whose camera is not bogus) gives one pair; a 2D point
    seen with several 3D points keeps each of them once.

    Returns:
        ``(point2D_idxs, point3D_ids)``, two equal-length integer arrays.
    """
    rec = session.reconstruction
    graph = session.correspondence_graph
    config = session.config
    pairs = []
    for other_id in rec.reg_image_ids():
        if other_id == image_id or graph.num_matches_between_images(image_id, other_id) == 0:
            continue
        other = rec.images[other_id]
        if rec.cameras[other.camera_id].has_bogus_params(
            config.min_focal_ratio, config.max_focal_ratio, config.max_extra_param
        ):
            continue
        matches = graph.extract_matches_between_images(image_id, other_id)
        point3D_ids = point3D_id_lookup(other)[matches[:, 1]]
        valid = point3D_ids != _INVALID_POINT3D_ID
        pairs.append(np.stack([matches[valid, 0].astype(np.uint64), point3D_ids[valid]], axis=1))
    if not pairs:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint64)
    unique = np.unique(np.concatenate(pairs), axis=0)
    return unique[:, 0].astype(np.int64), unique[:, 1]


def _camera_in_model(session: MappingSession, camera: pycolmap.Camera) -> bool:
    """Whether ``camera`` is shared with an image already in the model (and so refined from it)."""
    rec = session.reconstruction
    return any(rec.images[i].camera_id == camera.camera_id for i in rec.reg_image_ids())


def _focal_plan(session: MappingSession, camera: pycolmap.Camera, in_model: bool) -> list[bool]:
    """Registration attempts for ``camera``: True = estimate the focal (P3.5P), False = keep it.

    ``in_model``: :func:`_camera_in_model` of the camera.
    """
    config = session.config
    if camera.has_bogus_params(config.min_focal_ratio, config.max_focal_ratio, config.max_extra_param):
        return [True]
    if in_model:
        return [False]
    if camera.has_prior_focal_length and config.exif_focal == "trust":
        # EXIF can lie (digital zoom, crops): P3.5P is the fallback.
        return [False, True]
    return [True]


def focal_is_trusted(session: MappingSession, camera: pycolmap.Camera) -> bool:
    """Whether registration would first try ``camera`` with its focal fixed."""
    return not _focal_plan(session, camera, _camera_in_model(session, camera))[0]


def ransac_options(
    config: MapperConfig, camera: pycolmap.Camera, image_id: int, focal_prior: float = 0.0
) -> RansacOptions:
    """P3.5P RANSAC options for an image: plausible focal range of ``camera``, iterations capped
    for the min inlier ratio, and a random stream of its own for each (``config.seed``, image)."""
    size = max(camera.width, camera.height)
    # Enough samples to find a model at the smallest acceptable inlier ratio; more
    # would only be spent on images that are then rejected for their ratio anyway.
    ratio = max(config.abs_pose_min_inlier_ratio, 0.05)
    needed = math.log(1.0 - config.ransac_confidence) / math.log(1.0 - ratio**4)
    max_iterations = max(50, min(config.ransac_max_iterations, math.ceil(needed)))
    return RansacOptions(
        confidence=config.ransac_confidence,
        min_iterations=min(50, max_iterations),
        max_iterations=max_iterations,
        min_num_inliers=config.abs_pose_min_num_inliers,
        seed=config.seed * 1_000_003 + image_id,
        min_focal=config.min_focal_ratio * size,
        max_focal=config.max_focal_ratio * size,
        focal_prior=focal_prior,
        focal_prior_sigma=config.exif_focal_sigma_ratio,
        refinement_error_factor=config.abs_pose_refinement_error_factor,
    )


def set_focal(camera: pycolmap.Camera, focal: float) -> None:
    """Set the focal length and put the principal point at the image centre."""
    params = np.array(camera.params, dtype=np.float64)
    params[list(camera.focal_length_idxs())] = focal
    params[list(camera.principal_point_idxs())] = (camera.width / 2.0, camera.height / 2.0)
    camera.params = params


def _estimate_with_unknown_focal(
    session: MappingSession, camera: pycolmap.Camera, image_id: int, points2D: np.ndarray, points3D: np.ndarray
) -> tuple[pycolmap.Rigid3d, np.ndarray] | None:
    """P3.5P LO-RANSAC; on success the camera gets the focal, its principal point the image centre."""
    # Start from the database camera: an earlier, filtered attempt may have left bogus values.
    params = np.array(session.database_cache.camera(camera.camera_id).params, dtype=np.float64)
    config = session.config
    centre = (camera.width / 2.0, camera.height / 2.0)
    prior = 0.0
    if camera.has_prior_focal_length and config.exif_focal == "soft":
        prior = session.database_cache.camera(camera.camera_id).mean_focal_length()
    estimate = estimate_pose_focal(
        points2D,
        points3D,
        centre,
        max_error=config.abs_pose_max_error,
        options=ransac_options(config, camera, image_id, prior),
    )
    if estimate is None:
        return None
    camera.params = params
    set_focal(camera, estimate.focal_length)
    return estimate.cam_from_world, np.asarray(estimate.inlier_mask, dtype=bool)


def _focal_sigma_ratio_of(
    camera: pycolmap.Camera, points2D: np.ndarray, points3D: np.ndarray, cam_from_world: pycolmap.Rigid3d
) -> float:
    """σ_f / f of ``camera``'s focal from a pose fit on these inliers (distortion ignored)."""
    return relative_focal_sigma(
        points2D,
        points3D,
        cam_from_world,
        camera.mean_focal_length(),
        (camera.principal_point_x, camera.principal_point_y),
    )


def _estimate_with_known_focal(
    session: MappingSession,
    camera: pycolmap.Camera,
    points2D: np.ndarray,
    points3D: np.ndarray,
    *,
    refine_intrinsics: bool,
) -> tuple[pycolmap.Rigid3d, np.ndarray] | None:
    """pycolmap's calibrated absolute pose: P3P LO-RANSAC with the focal fixed, then a refinement.

    The refinement adjusts the focal length and distortion with the pose, as stock COLMAP's
    does, when ``refine_intrinsics`` (the camera is not yet in the model, else it was refined
    from that image).
    Refining the pose alone against an unrefined camera (EXIF focal, no distortion) also
    converges, but several times more slowly (docs/benchmarks.md).
    """
    config = session.config
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = False
    estimation.ransac.max_error = config.abs_pose_max_error
    estimation.ransac.min_inlier_ratio = config.abs_pose_min_inlier_ratio
    estimation.ransac.confidence = config.ransac_confidence
    estimation.ransac.max_num_trials = config.ransac_max_iterations
    estimation.ransac.random_seed = config.seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = refinement.refine_extra_params = refine_intrinsics
    answer = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, estimation, refinement)
    if answer is None:
        return None
    return answer["cam_from_world"], np.asarray(answer["inlier_mask"], dtype=bool)


def register_image(session: MappingSession, image_id: int, *, estimate_focal: bool | None = None) -> RegistrationResult:
    """Register one image into the session's model from its 2D-3D correspondences.

    The focal length is estimated with P3.5P when the camera's focal is not
    trusted (no EXIF prior, EXIF ``soft`` or ``ignore``, bogus values). A
    camera already refined from another image of the model keeps its focal;
    a trusted EXIF focal is tried fixed first (then refined with the pose on
    the inliers) and P3.5P is the fallback. ``estimate_focal`` forces one path.

    On success the camera holds the focal (principal point at the image
    centre), the frame holds the pose and is registered, every inlier 2D point
    continues its 3D point's track, the image's other matches are triangulated
    (all these points are marked modified for the next
    :func:`adjust_local_bundle`), and :class:`ImageRegistered` is sent. On
    failure the model is unchanged.
    """
    rec = session.reconstruction
    config = session.config
    image = rec.images[image_id]
    camera = rec.cameras[image.camera_id]
    in_model = _camera_in_model(session, camera)
    plan = _focal_plan(session, camera, in_model) if estimate_focal is None else [estimate_focal]
    result = RegistrationResult(image_id=image_id, registered=False, reason="", estimator="p35p" if plan[0] else "p3p")
    if image.has_pose:
        result.reason = "already registered"
        return result

    point2D_idxs, point3D_ids = find_2d3d_correspondences(session, image_id)
    points2D = session.keypoints(image_id)[point2D_idxs]
    points3D = points3D_xyz(rec, point3D_ids)
    result.num_correspondences = len(point2D_idxs)
    result.points2D, result.points3D = points2D, points3D
    if len(point2D_idxs) < config.abs_pose_min_num_inliers:
        result.reason = f"{len(point2D_idxs)} 2D-3D correspondences < {config.abs_pose_min_num_inliers}"
        return result
    found = _estimate_pose(session, camera, image_id, plan, in_model, result)
    if found is None:
        return result
    cam_from_world, inlier_mask = found

    rec.frames[image.frame_id].set_cam_from_world(image.camera_id, cam_from_world)
    session.observation_manager.register_frame(image.frame_id)
    _continue_tracks(session, image_id, point2D_idxs[inlier_mask], point3D_ids[inlier_mask])
    session.mapper.triangulate_image(session.triangulation_options, image_id)
    _record_registration(session, result, f"{result.estimator}, {result.num_inliers}/{len(inlier_mask)} inliers")
    return result


def _record_registration(session: MappingSession, result: RegistrationResult, described: str) -> None:
    """The bookkeeping of a registered image (its pose, tracks and new points in the model): σ_f / f
    of an estimated focal for the weak-focal hold and the revisits (re-estimated from scratch next
    time), :class:`ImageRegistered`, and one log line (``described``: how it registered)."""
    rec = session.reconstruction
    image_id = result.image_id
    if math.isfinite(result.focal_sigma_ratio) or result.estimator in ("p35p", "structure-less"):
        session.focal_sigma_ratio[image_id] = (
            result.focal_sigma_ratio if math.isfinite(result.focal_sigma_ratio) else math.inf
        )
    session.focal_evidence.pop(image_id, None)
    result.registered = True
    notify_registered(session, result)
    logger.info(
        "registered %s (%s, focal %.1f ± %.1f %%): %d images, %d points",
        rec.images[image_id].name,
        described,
        result.focal_length,
        100 * result.focal_sigma_ratio,
        rec.num_reg_images(),
        rec.num_points3D(),
    )


def register_image_structure_less(session: MappingSession, image_id: int) -> RegistrationResult:
    """Register one image from its 2D-2D matches with the registered images (no 3D points needed).

    pycolmap's structure-less resectioning (a generalized relative pose against the registered
    images, Sampson error) at the database focal, then its pose refinement on the points it
    continued or triangulated, which refines the focal length too, as stock's fallback does (a
    camera the mapper registered before, e.g. the initial pair's shared one, is kept as it is).
    Not for an image whose camera is shared only with images ours registered. The focal's σ_f / f
    is that of a pose + focal fit on the image's observations, so :func:`revisit_focals` and the
    weak-focal hold treat it as a P3.5P focal. On failure the model is unchanged.
    """
    rec = session.reconstruction
    image = rec.images[image_id]
    camera = rec.cameras[image.camera_id]
    result = RegistrationResult(image_id=image_id, registered=False, reason="", estimator="structure-less")
    # pycolmap's mapper resets (and refines) a camera its own counters have not seen registered,
    # and keeps one they have: a camera shared with images that ours registered must stay out.
    counted = session.mapper.num_reg_images_per_camera.get(image.camera_id, 0) > 0
    if image.has_pose or rec.num_reg_images() < 2 or (_camera_in_model(session, camera) and not counted):
        result.reason = "not eligible for structure-less registration"
        return result
    # For images that see too few 3D points, not for those whose many 2D-3D matches held no pose:
    # their 2D-2D matches come from the same matching, and a RANSAC over wrong ones runs to its
    # cap (15-35 s an image on a stray photo's 190 correspondences).
    if not _few_but_consistent_3d_matches(session, camera, image_id):
        result.reason = "structure-less: its 2D-3D matches are many, or agree on no pose"
        return result
    attempt = (image_id, frozenset(rec.reg_image_ids()))
    if attempt in session.structure_less_failed:
        result.reason = "structure-less: failed before against the same images"
        return result
    saved_params = np.array(camera.params)
    options = pycolmap.IncrementalMapperOptions(session.mapper_options.todict())
    options.abs_pose_min_inlier_ratio = max(options.abs_pose_min_inlier_ratio, _STRUCTURE_LESS_MIN_INLIER_RATIO)
    if not session.mapper.register_next_structure_less_image(options, image_id):
        camera.params = saved_params
        session.structure_less_failed.add(attempt)
        result.reason = "structure-less: no pose"
        return result
    config = session.config
    if camera.has_bogus_params(config.min_focal_ratio, config.max_focal_ratio, config.max_extra_param):
        # The refinement ran off (a focal out of its bounds, or a distortion past max_extra_param):
        # undone now rather than filtered later.
        params = ", ".join(f"{value:.4g}" for value in camera.params)
        result.reason = f"structure-less: implausible intrinsics ({camera.params_info}: {params})"
        session.structure_less_failed.add(attempt)
        session.observation_manager.deregister_frame(image.frame_id)
        camera.params = saved_params
        return result
    session.mapper_frame_ids.add(image.frame_id)  # registered by the mapper: its counters know it
    session.mapper.triangulate_image(session.triangulation_options, image_id)
    _, point3D_ids, points2D = observations(image)
    points3D = points3D_xyz(rec, point3D_ids)
    result.num_correspondences = result.num_inliers = len(point3D_ids)
    result.points2D, result.points3D = points2D, points3D
    result.inlier_mask = np.ones(len(point3D_ids), dtype=bool)
    result.focal_length = camera.mean_focal_length()
    # On the points it continued and triangulated: weak (held) until a revisit where they are few.
    result.focal_sigma_ratio = _focal_sigma_ratio_of(camera, points2D, points3D, image.cam_from_world())
    _record_registration(session, result, f"structure-less, {result.num_inliers} observations")
    return result


def _few_but_consistent_3d_matches(session: MappingSession, camera: pycolmap.Camera, image_id: int) -> bool:
    """Whether the image's 2D-3D matches are too few for a registration (< 2 × the inliers one
    needs) yet agree on a pose: what a photo of the scene that sees little of the model shows.

    Structure-less registration is for such images. An image whose many 2D-3D matches held no
    pose, or whose few agree on none, is not of this scene or not yet seen: its 2D-2D matches
    come from the same matching, and pycolmap's structure-less RANSAC over wrong ones runs to its
    cap (15-35 s an image on a stray photo's 190 correspondences, against ms here).
    """
    config = session.config
    point2D_idxs, point3D_ids = find_2d3d_correspondences(session, image_id)
    if len(point2D_idxs) >= 2 * config.abs_pose_min_num_inliers:
        return False
    if len(point2D_idxs) < _STRUCTURE_LESS_MIN_AGREEING:
        return False
    options = dataclasses.replace(
        ransac_options(config, camera, image_id), min_num_inliers=_STRUCTURE_LESS_MIN_AGREEING
    )
    estimate = estimate_pose_focal(
        session.keypoints(image_id)[point2D_idxs],
        points3D_xyz(session.reconstruction, point3D_ids),
        (camera.width / 2.0, camera.height / 2.0),
        max_error=config.abs_pose_max_error,
        options=options,
    )
    return estimate is not None and estimate.num_inliers >= _STRUCTURE_LESS_MIN_AGREEING


def _estimate_pose(
    session: MappingSession,
    camera: pycolmap.Camera,
    image_id: int,
    plan: list[bool],
    in_model: bool,
    result: RegistrationResult,
) -> tuple[pycolmap.Rigid3d, np.ndarray] | None:
    """Try the ``plan``'s estimators (:func:`_focal_plan`) on ``result``'s correspondences until one
    finds enough inliers; fills ``result`` (its reason on failure, when the camera is restored)."""
    config = session.config
    points2D, points3D = result.points2D, result.points3D
    min_inliers = max(config.abs_pose_min_num_inliers, config.abs_pose_min_inlier_ratio * result.num_correspondences)
    saved_params = np.array(camera.params)
    reasons = []
    for estimate in plan:
        result.estimator = "p35p" if estimate else "p3p"
        if estimate:
            found = _estimate_with_unknown_focal(session, camera, image_id, points2D, points3D)
        else:
            found = _estimate_with_known_focal(session, camera, points2D, points3D, refine_intrinsics=not in_model)
        if found is not None:
            cam_from_world, inlier_mask = found
            result.num_inliers, result.inlier_mask = int(inlier_mask.sum()), inlier_mask
            result.focal_length = camera.mean_focal_length()
            if result.num_inliers >= min_inliers:
                if estimate:
                    result.focal_sigma_ratio = _focal_sigma_ratio_of(
                        camera, points2D[inlier_mask], points3D[inlier_mask], cam_from_world
                    )
                return found
            reasons.append(f"{result.estimator}: {result.num_inliers} inliers < {min_inliers:.0f}")
        else:
            reasons.append(f"{result.estimator}: no model")
        camera.params = saved_params
    result.reason = "; ".join(reasons)
    return None


def _continue_tracks(session: MappingSession, image_id: int, point2D_idxs: np.ndarray, point3D_ids: np.ndarray) -> None:
    """Add the inlier observations: each 2D point and each 3D point at most once."""
    manager = session.observation_manager
    triangulator = session.triangulator
    used2D: set[int] = set()
    used3D: set[int] = set()
    for point2D_idx, point3D_id in zip(point2D_idxs.tolist(), point3D_ids.tolist()):
        if point2D_idx in used2D or point3D_id in used3D:
            continue
        used2D.add(point2D_idx)
        used3D.add(point3D_id)
        manager.add_observation(point3D_id, pycolmap.TrackElement(image_id, point2D_idx))
        triangulator.add_modified_point3D(point3D_id)


#: Inlier share assumed by the structure-less RANSAC, which sets its trials (pycolmap derives the
#: cap from it): 0.25 allows ~38 000 samples of its 6-point generalized solver, 15-35 s on a stray
#: photo's wrong matches; 0.5, ~600. Verified 2D-2D matches of a photo of the scene are mostly inliers.
_STRUCTURE_LESS_MIN_INLIER_RATIO = 0.5
#: 2D-3D matches that must agree on a P3.5P pose before a structure-less registration is tried
#: (a chance consensus of 12 within 8 px on a stray photo is out of reach).
_STRUCTURE_LESS_MIN_AGREEING = 12


#: Fewest observations (each on a track seen by two other images) a focal re-estimate needs.
_REVISIT_MIN_TRACK_LENGTH = 3


def revisit_focals(session: MappingSession) -> list[int]:
    """Re-estimate P3.5P focal lengths against the grown model; reset those that disagree.

    For every registered image whose focal came from P3.5P (its camera not shared
    with another registered image), P3.5P runs again on its
    observations of points that two other images also see (so fixed mostly by
    evidence other than its own), undistorted with the camera's current radial
    term. Where the re-estimate is sure (σ_f / f at most ``focal_weak_sigma_ratio``)
    and moves the focal by more than ``focal_revisit_min_change`` and 3 σ, the
    camera takes it and the frame its pose: the next bundle adjustment continues
    from there. Every re-estimate also updates the image's σ_f / f, so weak
    images are released from being held once the model around them is sure.
    An image is re-estimated again only once its well-seen observations reached
    ``focal_revisit_evidence_ratio`` times those of its last re-estimate: the
    evidence about its focal has not changed otherwise (far along a long chain of
    images, most images' have not).

    Returns:
        The ids of the images whose focal length was reset.
    """
    rec = session.reconstruction
    per_camera: dict[int, int] = {}
    for i in rec.reg_image_ids():
        per_camera[rec.images[i].camera_id] = per_camera.get(rec.images[i].camera_id, 0) + 1
    # One pass over the points: those that two other images see too, with their positions.
    well_seen = {
        point3D_id: point.xyz
        for point3D_id, point in rec.points3D.items()
        if point.track.length() >= _REVISIT_MIN_TRACK_LENGTH
    }
    return [
        image_id
        for image_id in sorted(session.focal_sigma_ratio)
        if rec.images[image_id].has_pose
        and per_camera.get(rec.images[image_id].camera_id, 0) == 1
        and _revisit_focal(session, image_id, well_seen)
    ]


def _revisit_focal(session: MappingSession, image_id: int, well_seen: dict[int, np.ndarray]) -> bool:
    """Re-estimate one image's focal on its observations of ``well_seen`` points (positions by id)
    when they are enough and grew enough (:func:`revisit_focals`); True when it was reset."""
    config = session.config
    rec = session.reconstruction
    image = rec.images[image_id]
    camera = rec.cameras[image.camera_id]
    observed, point3D_ids = observed_point3D_ids(image)
    point3D_ids = point3D_ids.tolist()
    keep = [k for k, point3D_id in enumerate(point3D_ids) if point3D_id in well_seen]
    idxs = observed[keep]
    if len(idxs) < config.abs_pose_min_num_inliers:
        return False
    last = session.focal_evidence.get(image_id)
    ratio = config.focal_revisit_evidence_ratio
    if last is not None and ratio > 1 and len(idxs) < ratio * last:
        return False
    session.focal_evidence[image_id] = len(idxs)
    focal = camera.mean_focal_length()
    centre = np.array([camera.principal_point_x, camera.principal_point_y])
    # Undistorted pixels at the current focal: P3.5P is a pinhole model.
    normalised = camera.cam_from_img(session.keypoints(image_id)[idxs])
    undistorted = focal * normalised + centre
    xyz = np.array([well_seen[point3D_ids[k]] for k in keep])
    # The observations passed bundle adjustment and filtering: nearly all are inliers.
    options = dataclasses.replace(ransac_options(config, camera, image_id), max_iterations=_REVISIT_ITERATIONS)
    estimate = estimate_pose_focal(undistorted, xyz, centre, max_error=config.abs_pose_max_error, options=options)
    if estimate is None or estimate.num_inliers < config.abs_pose_min_num_inliers:
        return False
    inliers = np.asarray(estimate.inlier_mask, dtype=bool)
    sigma = relative_focal_sigma(
        undistorted[inliers], xyz[inliers], estimate.cam_from_world, estimate.focal_length, centre
    )
    session.focal_sigma_ratio[image_id] = sigma
    change = estimate.focal_length / focal - 1.0
    if not (sigma <= config.focal_weak_sigma_ratio and abs(change) > max(config.focal_revisit_min_change, 3 * sigma)):
        return False
    params = np.array(camera.params, dtype=np.float64)
    params[list(camera.focal_length_idxs())] = estimate.focal_length
    camera.params = params
    rec.frames[image.frame_id].set_cam_from_world(image.camera_id, estimate.cam_from_world)
    logger.info(
        "focal of %s reset %.1f -> %.1f (%+.1f %%, sigma %.1f %%, %d/%d inliers)",
        image.name,
        focal,
        estimate.focal_length,
        100 * change,
        100 * sigma,
        estimate.num_inliers,
        len(idxs),
    )
    return True
