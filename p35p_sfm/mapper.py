"""Incremental structure from motion with P3.5P registration of images of unknown focal.

The loop is ours; the pieces are pycolmap's: ``DatabaseCache`` and
``IncrementalMapper`` (initial pair, next-best-view order, triangulation,
track completion, retriangulation, point filtering), its
``ObservationManager`` and ``IncrementalTriangulator``, and the Ceres bundle
adjuster. What we replace is registration: an image whose focal length is not
trusted is registered by :func:`p35p_sfm.geometry.estimate_pose_focal`
(LO-RANSAC around Wu's P3.5P, which, unlike P4Pf, also works on planar
scenes); an image with a trusted focal goes through pycolmap's calibrated
absolute pose estimator. The initial pair's untrusted focal lengths are
found before it is triangulated (:func:`calibrate_initial_pair`): a structure
built on the default guess would be too distorted for the next images to
register into it.

Registering frames from outside ``IncrementalMapper.register_next_image``
leaves the mapper's private per-camera/per-rig counters behind, so the
mapper's own local bundle adjustment and frame filtering would fail
(``IndexError: unordered_map::at``). Local and global bundle adjustment are
therefore configured here (``BundleAdjustmentConfig`` +
``create_default_bundle_adjuster``), and frames are filtered through the
observation manager.

The two steps the ``register`` feature reuses on an existing model are
:func:`register_image` and :func:`adjust_local_bundle`, both working on a
:class:`MappingSession`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pycolmap

from .events import BundleAdjusted, ImageRegistered, ModelFinished, Observer, PointsFiltered, notify
from .geometry import RansacOptions, estimate_pose_focal

logger = logging.getLogger(__name__)

_INVALID_POINT3D_ID = pycolmap.INVALID_POINT3D_ID

#: Ways to treat a focal length from EXIF (``has_prior_focal_length=True``).
EXIF_FOCAL_MODES = ("trust", "soft", "ignore")


@dataclass
class MapperConfig:
    """Every knob of the incremental mapper (plain values, so it round-trips through TOML)."""

    # Database
    min_num_matches: int = 15  # image pairs with fewer verified matches are ignored
    # Initial pair
    init_min_num_inliers: int = 100
    init_max_error: float = 4.0  # pixels
    init_max_forward_motion: float = 0.95
    init_min_tri_angle: float = 16.0  # degrees
    init_max_reg_trials: int = 2
    init_num_relaxations: int = 4  # halve min inliers, then min angle, in turn, this many times
    init_num_trials: int = 50  # initial pairs tried per model before giving up
    init_calibrate_focal: bool = True  # search the initial pair's untrusted focal lengths (third-view score)
    init_focal_search_min_ratio: float = 0.35  # search range, multiples of max(width, height)
    init_focal_search_max_ratio: float = 6.0
    init_focal_search_steps: int = 15
    # Registration of the next images
    abs_pose_max_error: float = 8.0  # pixels, RANSAC inlier threshold
    abs_pose_min_num_inliers: int = 30
    abs_pose_min_inlier_ratio: float = 0.25
    max_reg_trials: int = 3  # attempts per image and model; retried only after the model changed
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 10000
    # Focal length
    exif_focal: str = "trust"  # "trust": fixed-focal registration; "soft": P3.5P with a prior; "ignore"
    exif_focal_sigma: float = 0.1  # relative standard deviation of the EXIF prior in "soft" mode
    min_focal_ratio: float = 0.1  # plausible focal range, multiples of max(width, height)
    max_focal_ratio: float = 10.0
    max_extra_param: float = 1.0  # larger distortion parameters mark a camera as bogus
    # Triangulation
    tri_min_angle: float = 1.5  # degrees
    tri_create_max_angle_error: float = 2.0  # degrees
    tri_continue_max_angle_error: float = 2.0  # degrees
    tri_merge_max_reproj_error: float = 4.0  # pixels
    tri_complete_max_reproj_error: float = 4.0  # pixels
    tri_ignore_two_view_tracks: bool = True
    # Bundle adjustment
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    ba_local_num_images: int = 6
    ba_local_max_num_iterations: int = 25
    ba_local_max_refinements: int = 2
    ba_local_max_refinement_change: float = 0.001
    ba_global_images_ratio: float = 1.1  # global BA once the model grew by 10 % ...
    ba_global_points_ratio: float = 1.1
    ba_global_images_freq: int = 500  # ... or by this many images / points
    ba_global_points_freq: int = 250000
    ba_global_max_num_iterations: int = 50
    ba_global_max_refinements: int = 5
    ba_global_max_refinement_change: float = 0.0005
    # Filtering
    filter_max_reproj_error: float = 4.0  # pixels
    filter_min_tri_angle: float = 1.5  # degrees
    # Models
    multiple_models: bool = True
    max_num_models: int = 50
    min_model_size: int = 3  # smaller models are discarded
    # Run
    extract_colors: bool = True
    num_threads: int = 2  # -1: all cores
    seed: int = 0

    def __post_init__(self) -> None:
        if self.exif_focal not in EXIF_FOCAL_MODES:
            raise ValueError(f"exif_focal must be one of {EXIF_FOCAL_MODES}, got {self.exif_focal!r}")
        if not 0 < self.min_focal_ratio < self.max_focal_ratio:
            raise ValueError(
                f"need 0 < min_focal_ratio < max_focal_ratio, got {self.min_focal_ratio}, {self.max_focal_ratio}"
            )
        positive = (
            "init_min_num_inliers", "init_max_error", "abs_pose_max_error", "abs_pose_min_num_inliers",
            "max_reg_trials", "ba_local_max_num_iterations", "ba_local_max_refinements",
            "ba_global_max_num_iterations", "ba_global_max_refinements", "max_num_models",
            "filter_max_reproj_error", "exif_focal_sigma", "init_max_reg_trials", "init_num_trials",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.abs_pose_min_num_inliers < 4:
            raise ValueError("abs_pose_min_num_inliers must be at least 4")
        if self.ba_local_num_images < 2:
            raise ValueError("ba_local_num_images must be at least 2")
        if self.ba_global_images_ratio <= 1 or self.ba_global_points_ratio <= 1:
            raise ValueError("ba_global_*_ratio must be greater than 1")
        if not 0 <= self.abs_pose_min_inlier_ratio <= 1:
            raise ValueError("abs_pose_min_inlier_ratio must be in [0, 1]")
        if not 0 <= self.init_max_forward_motion <= 1:
            raise ValueError("init_max_forward_motion must be in [0, 1]")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError("num_threads must be -1 (all cores) or positive")
        if self.seed < 0:
            raise ValueError("seed must be non-negative")


# --------------------------------------------------------------------------- options


def _mapper_options(config: MapperConfig) -> pycolmap.IncrementalMapperOptions:
    return pycolmap.IncrementalMapperOptions(
        init_min_num_inliers=config.init_min_num_inliers,
        init_max_error=config.init_max_error,
        init_max_forward_motion=config.init_max_forward_motion,
        init_min_tri_angle=config.init_min_tri_angle,
        init_max_reg_trials=config.init_max_reg_trials,
        abs_pose_max_error=config.abs_pose_max_error,
        abs_pose_min_num_inliers=config.abs_pose_min_num_inliers,
        abs_pose_min_inlier_ratio=config.abs_pose_min_inlier_ratio,
        ba_local_num_images=config.ba_local_num_images,
        min_focal_length_ratio=config.min_focal_ratio,
        max_focal_length_ratio=config.max_focal_ratio,
        max_extra_param=config.max_extra_param,
        filter_max_reproj_error=config.filter_max_reproj_error,
        filter_min_tri_angle=config.filter_min_tri_angle,
        max_reg_trials=config.max_reg_trials,
        num_threads=config.num_threads,
        random_seed=config.seed,
    )


def _triangulation_options(config: MapperConfig, min_angle: float | None = None) -> pycolmap.IncrementalTriangulatorOptions:
    return pycolmap.IncrementalTriangulatorOptions(
        create_max_angle_error=config.tri_create_max_angle_error,
        continue_max_angle_error=config.tri_continue_max_angle_error,
        merge_max_reproj_error=config.tri_merge_max_reproj_error,
        complete_max_reproj_error=config.tri_complete_max_reproj_error,
        min_angle=config.tri_min_angle if min_angle is None else min_angle,
        ignore_two_view_tracks=config.tri_ignore_two_view_tracks,
        min_focal_length_ratio=config.min_focal_ratio,
        max_focal_length_ratio=config.max_focal_ratio,
        max_extra_param=config.max_extra_param,
        random_seed=config.seed,
    )


def _ba_options(config: MapperConfig, scope: str, *, robust: bool = False) -> pycolmap.BundleAdjustmentOptions:
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = config.ba_refine_focal_length
    options.refine_principal_point = config.ba_refine_principal_point
    options.refine_extra_params = config.ba_refine_extra_params
    options.print_summary = False
    solver = options.ceres.solver_options
    # Ceres wants a real count; -1 means all cores.
    solver.num_threads = config.num_threads if config.num_threads > 0 else (os.cpu_count() or 1)
    solver.function_tolerance = 0.0
    solver.parameter_tolerance = 0.0
    solver.max_linear_solver_iterations = 100
    if scope == "local":
        # Loose tolerance: the local problem is re-solved after every registration anyway.
        solver.gradient_tolerance = 10.0
        solver.max_num_iterations = config.ba_local_max_num_iterations
    else:
        solver.gradient_tolerance = 1.0
        solver.max_num_iterations = config.ba_global_max_num_iterations
    if robust:
        options.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
        options.ceres.loss_function_scale = 1.0
    return options


# --------------------------------------------------------------------------- session


class MappingSession:
    """One model under construction: pycolmap's mapper around it plus our own bookkeeping.

    ``IncrementalMapper`` owns the reconstruction's observation manager and
    triangulator between :meth:`begin_model` and :meth:`end_model`. One
    mapper serves several models in a row (it remembers which initial pairs
    failed), so a session is reused after :meth:`end_model`.
    """

    def __init__(
        self,
        database_cache: pycolmap.DatabaseCache,
        config: MapperConfig,
        observers: Sequence[Observer] = (),
        keypoints: dict[int, np.ndarray] | None = None,
    ) -> None:
        """``keypoints``: (N, 2) pixel positions per image id (:func:`read_keypoints`), read from
        the model's images when absent."""
        self.database_cache = database_cache
        self.config = config
        self.observers = tuple(observers)
        self.mapper = pycolmap.IncrementalMapper(database_cache)
        self.mapper_options = _mapper_options(config)
        self.triangulation_options = _triangulation_options(config)
        self._reconstruction: pycolmap.Reconstruction | None = None
        self._keypoints: dict[int, np.ndarray] = dict(keypoints or {})
        #: Frames registered by the mapper itself (the initial pair), which its counters know.
        self.mapper_frame_ids: set[int] = set()
        #: How often the initial-pair requirements have been relaxed.
        self.init_relaxations = 0

    # -- model lifetime
    def begin_model(self, reconstruction: pycolmap.Reconstruction) -> None:
        """Attach ``reconstruction`` (empty, or an existing model) and load the database into it."""
        self.mapper.begin_reconstruction(reconstruction)
        self._reconstruction = reconstruction

    def end_model(self, discard: bool = False) -> None:
        """Detach the current model; ``discard=True`` de-registers all its frames first."""
        if discard:
            # The mapper's end_reconstruction(discard=True) decrements its private counters
            # for every registered frame; frames registered from outside it were never
            # counted, so those are de-registered here first.
            rec = self.reconstruction
            for frame_id in list(rec.reg_frame_ids()):
                if frame_id not in self.mapper_frame_ids:
                    self.observation_manager.deregister_frame(frame_id)
        self.mapper.end_reconstruction(discard)
        self._reconstruction = None
        self.mapper_frame_ids = set()

    # -- views of pycolmap's state
    @property
    def reconstruction(self) -> pycolmap.Reconstruction:
        if self._reconstruction is None:
            raise RuntimeError("no model attached: call begin_model first")
        return self._reconstruction

    @property
    def observation_manager(self) -> pycolmap.ObservationManager:
        return self.mapper.observation_manager

    @property
    def triangulator(self) -> pycolmap.IncrementalTriangulator:
        return self.mapper.triangulator

    @property
    def correspondence_graph(self) -> pycolmap.CorrespondenceGraph:
        return self.database_cache.correspondence_graph

    def keypoints(self, image_id: int) -> np.ndarray:
        """(N, 2) pixel positions of an image's 2D points (fixed for the run, so cached).

        Read from the database when the session was given them (one array per image),
        else from the model's image, one 2D point at a time (a millisecond per thousand).
        """
        xy = self._keypoints.get(image_id)
        if xy is None:
            points2D = self.reconstruction.images[image_id].points2D
            xy = np.array([p.xy for p in points2D], dtype=np.float64).reshape(-1, 2)
            self._keypoints[image_id] = xy
        return xy

    def notify(self, event) -> None:
        notify(self.observers, event)


def read_keypoints(database: pycolmap.Database, cache: pycolmap.DatabaseCache) -> dict[int, np.ndarray]:
    """(N, 2) keypoint positions of every image in ``cache``, as its 2D points hold them."""
    return {image_id: database.read_keypoints(image_id)[:, :2].astype(np.float64) for image_id in cache.images}


# --------------------------------------------------------------------------- registration


@dataclass
class RegistrationResult:
    """Outcome of :func:`register_image`."""

    image_id: int
    registered: bool
    reason: str  # why it failed; "" on success
    estimator: str  # "p35p" (focal estimated) or "p3p" (focal trusted)
    num_correspondences: int = 0
    num_inliers: int = 0
    focal_length: float = math.nan
    points2D: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) pixels of the 2D-3D matches
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) their 3D points, as matched
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (N,)


def _notify_registered(session: MappingSession, result: RegistrationResult) -> None:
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


def _point3D_ids_at(image: pycolmap.Image, point2D_idxs: np.ndarray) -> np.ndarray:
    """point3D_id of each of the given 2D points of ``image`` (INVALID for untriangulated ones).

    Read one point at a time (pycolmap has no bulk accessor), so only the points asked for.
    """
    points2D = image.points2D
    return np.array([points2D[i].point3D_id for i in point2D_idxs.tolist()], dtype=np.uint64)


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
        point3D_ids = _point3D_ids_at(other, matches[:, 1])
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


def _focal_is_trusted(session: MappingSession, camera: pycolmap.Camera) -> bool:
    """Whether registration would first try ``camera`` with its focal fixed."""
    return not _focal_plan(session, camera, _camera_in_model(session, camera))[0]


def _ransac_options(config: MapperConfig, camera: pycolmap.Camera, seed: int, focal_prior: float = 0.0) -> RansacOptions:
    """P3.5P RANSAC options: plausible focal range of ``camera``, iterations capped for the min inlier ratio."""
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
        seed=seed,
        min_focal=config.min_focal_ratio * size,
        max_focal=config.max_focal_ratio * size,
        focal_prior=focal_prior,
        focal_prior_sigma=config.exif_focal_sigma,
    )


def _set_focal(camera: pycolmap.Camera, focal: float) -> None:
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
        options=_ransac_options(config, camera, config.seed * 1_000_003 + image_id, prior),
    )
    if estimate is None:
        return None
    camera.params = params
    _set_focal(camera, estimate.focal_length)
    return estimate.cam_from_world, np.asarray(estimate.inlier_mask, dtype=bool)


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
    converges, but slowly: 100-230 ms per image of 6000 matches, 35-45 ms with the intrinsics.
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


def register_image(
    session: MappingSession, image_id: int, *, estimate_focal: bool | None = None
) -> RegistrationResult:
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
    result = RegistrationResult(
        image_id=image_id, registered=False, reason="", estimator="p35p" if plan[0] else "p3p"
    )
    if image.has_pose:
        result.reason = "already registered"
        return result

    point2D_idxs, point3D_ids = find_2d3d_correspondences(session, image_id)
    result.num_correspondences = len(point2D_idxs)
    if len(point2D_idxs) < config.abs_pose_min_num_inliers:
        result.reason = f"{len(point2D_idxs)} 2D-3D correspondences < {config.abs_pose_min_num_inliers}"
        return result
    points2D = session.keypoints(image_id)[point2D_idxs]
    model_points3D = rec.points3D
    points3D = np.array([model_points3D[int(i)].xyz for i in point3D_ids])
    result.points2D, result.points3D = points2D, points3D
    min_inliers = max(config.abs_pose_min_num_inliers, config.abs_pose_min_inlier_ratio * len(point2D_idxs))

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
                break
            reasons.append(f"{result.estimator}: {result.num_inliers} inliers < {min_inliers:.0f}")
        else:
            reasons.append(f"{result.estimator}: no model")
        camera.params = saved_params
    else:
        result.reason = "; ".join(reasons)
        return result

    rec.frames[image.frame_id].set_cam_from_world(image.camera_id, cam_from_world)
    session.observation_manager.register_frame(image.frame_id)
    _continue_tracks(session, image_id, point2D_idxs[inlier_mask], point3D_ids[inlier_mask])
    session.mapper.triangulate_image(session.triangulation_options, image_id)
    result.registered = True
    _notify_registered(session, result)
    logger.info(
        "registered %s (%s, %d/%d inliers, focal %.1f): %d images, %d points",
        image.name, result.estimator, result.num_inliers, len(inlier_mask), result.focal_length,
        rec.num_reg_images(), rec.num_points3D(),
    )
    return result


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


# --------------------------------------------------------------------------- bundle adjustment


@dataclass
class LocalBundleReport:
    """What one local bundle adjustment changed (observation counts) and how many images it held."""

    num_images: int = 0  # images in the bundle; 0 when none is connected and nothing was adjusted
    num_adjusted: int = 0
    num_merged: int = 0
    num_completed: int = 0
    num_filtered: int = 0

    @property
    def change_ratio(self) -> float:
        if self.num_adjusted == 0:
            return 0.0
        return (self.num_merged + self.num_completed + self.num_filtered) / self.num_adjusted


def _registered_counts(rec: pycolmap.Reconstruction) -> tuple[dict[int, int], dict[int, int]]:
    """Registered images per camera and registered frames per rig."""
    per_camera: dict[int, int] = {}
    per_rig: dict[int, int] = {}
    for image_id in rec.reg_image_ids():
        camera_id = rec.images[image_id].camera_id
        per_camera[camera_id] = per_camera.get(camera_id, 0) + 1
    for frame_id in rec.reg_frame_ids():
        rig_id = rec.frames[frame_id].rig_id
        per_rig[rig_id] = per_rig.get(rig_id, 0) + 1
    return per_camera, per_rig


#: Longest track a local bundle adjustment moves beyond its images' own points (as stock COLMAP).
_MAX_VARIABLE_TRACK_LENGTH = 15


def _adjust_local_bundle_once(
    session: MappingSession, image_id: int, point3D_ids: set[int], *, robust: bool
) -> LocalBundleReport:
    rec = session.reconstruction
    config = session.config
    report = LocalBundleReport()
    local_bundle = session.mapper.find_local_bundle(session.mapper_options, image_id)
    image_ids: set[int] = set()
    if local_bundle:
        ba_config = pycolmap.BundleAdjustmentConfig()
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
        frame_ids = {rec.images[i].frame_id for i in [image_id, *local_bundle]}
        for frame_id in frame_ids:
            for data_id in rec.frames[frame_id].image_ids:
                ba_config.add_image(data_id.id)
        image_ids = set(ba_config.images)
        report.num_images = len(image_ids)
        # Cameras and rigs also seen outside the bundle stay fixed: the bundle alone
        # would pull them towards its own few images.
        per_camera, per_rig = _registered_counts(rec)
        in_bundle: dict[int, int] = {}
        for i in image_ids:
            camera_id = rec.images[i].camera_id
            in_bundle[camera_id] = in_bundle.get(camera_id, 0) + 1
        for camera_id, count in in_bundle.items():
            if count < per_camera.get(camera_id, 0):
                ba_config.set_constant_cam_intrinsics(camera_id)
        frames_in_bundle: dict[int, int] = {}
        for frame_id in frame_ids:
            rig_id = rec.frames[frame_id].rig_id
            frames_in_bundle[rig_id] = frames_in_bundle.get(rig_id, 0) + 1
        for rig_id, count in frames_in_bundle.items():
            if count < per_rig.get(rig_id, 0):
                for sensor_id in rec.rigs[rig_id].non_ref_sensors:
                    ba_config.set_constant_sensor_from_rig_pose(sensor_id)
        # New and short-track points move; long tracks are already stable and slow BA down.
        variable = set()
        points3D = rec.points3D
        for point3D_id in point3D_ids:
            if rec.exists_point3D(point3D_id) and points3D[point3D_id].track.length() <= _MAX_VARIABLE_TRACK_LENGTH:
                ba_config.add_variable_point(point3D_id)
                variable.add(point3D_id)
        options = _ba_options(config, "local", robust=robust)
        summary = pycolmap.create_default_bundle_adjuster(options, ba_config, rec).solve()
        report.num_adjusted = summary.num_residuals // 2
        tri_options = session.triangulation_options
        report.num_merged = session.triangulator.merge_tracks(tri_options, variable)
        report.num_completed = session.triangulator.complete_tracks(tri_options, variable)
        report.num_completed += session.triangulator.complete_image(tri_options, image_id)
    manager = session.observation_manager
    report.num_filtered = manager.filter_points3D_in_images(
        config.filter_max_reproj_error, config.filter_min_tri_angle, image_ids
    )
    report.num_filtered += manager.filter_points3D(
        config.filter_max_reproj_error, config.filter_min_tri_angle, point3D_ids
    )
    return report


def adjust_local_bundle(session: MappingSession, image_id: int) -> LocalBundleReport:
    """Bundle-adjust ``image_id`` with its most connected images, then merge, complete and filter.

    The local bundle holds ``config.ba_local_num_images`` images (the given one
    and those sharing most 3D points with it); focal lengths of cameras seen
    only inside the bundle are refined. The points modified since the last
    refinement (new or continued tracks) are adjusted too. Repeats up to
    ``ba_local_max_refinements`` times while more than
    ``ba_local_max_refinement_change`` of the observations change; the first
    round uses a robust loss. Sends :class:`BundleAdjusted` (``"local"``) and,
    if points were dropped, :class:`PointsFiltered`.
    """
    config = session.config
    total = LocalBundleReport()
    for round_index in range(config.ba_local_max_refinements):
        point3D_ids = set(session.triangulator.get_modified_points3D())
        report = _adjust_local_bundle_once(session, image_id, point3D_ids, robust=round_index == 0)
        total.num_images = report.num_images
        total.num_adjusted = max(total.num_adjusted, report.num_adjusted)
        total.num_merged += report.num_merged
        total.num_completed += report.num_completed
        total.num_filtered += report.num_filtered
        if report.change_ratio < config.ba_local_max_refinement_change:
            break
    session.triangulator.clear_modified_points3D()
    session.notify(BundleAdjusted(session.reconstruction, "local"))
    if total.num_filtered:
        session.notify(PointsFiltered(session.reconstruction, total.num_filtered))
    return total


def adjust_global_bundle(session: MappingSession, *, refine_intrinsics: bool = True) -> bool:
    """One bundle adjustment of the whole model (gauge: two camera poses). False if not possible.

    ``refine_intrinsics=False`` keeps every camera fixed whatever the config says.
    """
    rec = session.reconstruction
    session.observation_manager.filter_observations_with_negative_depth()
    reg_frame_ids = rec.reg_frame_ids()
    ba_config = pycolmap.BundleAdjustmentConfig()
    for frame_id in reg_frame_ids:
        for data_id in rec.frames[frame_id].image_ids:
            ba_config.add_image(data_id.id)
    if len(ba_config.images) < 2:
        return False
    ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = _ba_options(session.config, "global")
    if not refine_intrinsics:
        options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
    summary = pycolmap.create_default_bundle_adjuster(options, ba_config, rec).solve()
    return summary.is_solution_usable()


def _filter_frames(session: MappingSession) -> int:
    """De-register frames with implausible intrinsics or no observations left."""
    config = session.config
    manager = session.observation_manager
    frame_ids = manager.filter_frames(config.min_focal_ratio, config.max_focal_ratio, config.max_extra_param, 1)
    for frame_id in frame_ids:
        manager.deregister_frame(frame_id)
    if frame_ids:
        logger.info("filtered %d frame(s) with implausible intrinsics: %s", len(frame_ids), frame_ids)
    return len(frame_ids)


def refine_globally(session: MappingSession) -> None:
    """Complete/merge tracks, retriangulate, then alternate global BA and filtering until stable.

    Sends :class:`BundleAdjusted` (``"global"``) and, if points were dropped,
    :class:`PointsFiltered`.
    """
    config = session.config
    rec = session.reconstruction
    mapper = session.mapper
    tri_options = session.triangulation_options
    mapper.complete_and_merge_tracks(tri_options)
    mapper.retriangulate(tri_options)
    num_filtered = 0
    for _ in range(config.ba_global_max_refinements):
        num_observations = rec.compute_num_observations()
        if not adjust_global_bundle(session):
            break
        rec.normalize()
        filtered = mapper.filter_points(session.mapper_options)
        num_filtered += filtered
        changed = mapper.complete_and_merge_tracks(tri_options) + filtered
        if num_observations == 0 or changed / num_observations < config.ba_global_max_refinement_change:
            break
    triangulator = session.triangulator
    triangulator.clear_modified_points3D()
    _filter_frames(session)
    session.notify(BundleAdjusted(rec, "global"))
    if num_filtered:
        session.notify(PointsFiltered(rec, num_filtered))


# --------------------------------------------------------------------------- initial focal lengths


def _centred_keypoints(session: MappingSession, image_id: int) -> np.ndarray:
    camera = session.reconstruction.cameras[session.reconstruction.images[image_id].camera_id]
    return session.keypoints(image_id) - np.array([camera.principal_point_x, camera.principal_point_y])


def _essential_focal(F: np.ndarray, focal1: float, min_focal2: float, max_focal2: float) -> float:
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


def _view_cost(config: MapperConfig, view: "_ScoringView", points3D: np.ndarray) -> float:
    """How badly an image fits a triangulated pair: mean truncated squared error (MSAC), pixels².

    The image is registered into ``points3D`` by P3.5P; points the pair could
    not triangulate count as outliers.
    """
    threshold2 = config.init_max_error**2
    valid = np.all(np.isfinite(points3D), axis=1)
    if valid.sum() < config.abs_pose_min_num_inliers:
        return threshold2
    # Few iterations: good candidates have a high inlier ratio, bad ones score badly anyway.
    options = dataclasses.replace(_ransac_options(config, view.camera, config.seed + view.image_id), max_iterations=300)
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
    # A few hundred tracks tell good focal lengths from bad ones; more only cost time.
    rng = np.random.default_rng(config.seed)
    chosen = []
    for _, image_id, rows, idx in views[:count]:
        if len(rows) > 300:
            keep = rng.choice(len(rows), 300, replace=False)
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


#: A pair is planar (F meaningless) when a homography explains this share of the F inliers.
_PLANAR_INLIER_RATIO = 0.8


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
    config = session.config
    rec = session.reconstruction
    camera1 = rec.cameras[rec.images[image_id1].camera_id]
    camera2 = rec.cameras[rec.images[image_id2].camera_id]
    free1 = not _focal_is_trusted(session, camera1)
    free2 = not _focal_is_trusted(session, camera2)
    if not (free1 or free2):
        return None
    matches = session.correspondence_graph.extract_matches_between_images(image_id1, image_id2)
    x1 = _centred_keypoints(session, image_id1)[matches[:, 0]]
    x2 = _centred_keypoints(session, image_id2)[matches[:, 1]]
    # The matches are verified already (inlier ratio near 1): pycolmap's default of at least
    # 1000 trials would cost more than the rest of the fit. Capped: the homography of a
    # non-planar pair finds few inliers and would use every trial.
    ransac = pycolmap.RANSACOptions(
        max_error=config.init_max_error, random_seed=config.seed, min_num_trials=100, max_num_trials=2000
    )
    fundamental = pycolmap.estimate_fundamental_matrix(x1, x2, ransac)
    if fundamental is None or fundamental["num_inliers"] < config.abs_pose_min_num_inliers:
        return None
    homography = pycolmap.estimate_homography_matrix(x1, x2, ransac)
    planar = homography is not None and homography["num_inliers"] >= _PLANAR_INLIER_RATIO * fundamental["num_inliers"]
    inliers = np.asarray((homography if planar else fundamental)["inlier_mask"], dtype=bool)
    matches, x1, x2 = matches[inliers], x1[inliers], x2[inliers]
    # A plane leaves one more focal free after three views: it takes a fourth to judge.
    views = _scoring_views(session, image_id1, image_id2, matches[:, 0], count=2)
    if not views or (planar and len(views) < 2):
        return None

    size1 = max(camera1.width, camera1.height)
    size2 = max(camera2.width, camera2.height)
    shared = camera1.camera_id == camera2.camera_id
    two_free = free1 and free2 and not shared and planar

    def focals(coords: np.ndarray) -> tuple[float, float]:
        """Candidate focal pair at search coordinates (log focal ratios of the free images)."""
        if two_free:
            return size1 * math.exp(coords[0]), size2 * math.exp(coords[1])
        f = math.exp(coords[0])
        if shared:  # one camera for both images (single-camera mode): one focal
            return size1 * f, size1 * f
        if not free1:
            return camera1.mean_focal_length(), size2 * f
        if not free2:
            return size1 * f, camera2.mean_focal_length()
        return size1 * f, _essential_focal(
            fundamental["F"], size1 * f, config.min_focal_ratio * size2, config.max_focal_ratio * size2
        )

    # Points in front of both cameras choose between decompositions: a few hundred vote as all would.
    voters = np.linspace(0, len(x1) - 1, min(len(x1), 200)).astype(int)

    def poses(f1: float, f2: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Relative poses (R, t) the two-view geometry allows for these focal lengths."""
        n1, n2 = x1[voters] / f1, x2[voters] / f2
        if not planar:
            E = np.diag([f2, f2, 1.0]) @ fundamental["F"] @ np.diag([f1, f1, 1.0])
            return [_relative_pose(E, n1, n2)]
        # A plane leaves two decompositions with the points in front; the views decide.
        normalised = np.diag([1 / f2, 1 / f2, 1.0]) @ homography["H"] @ np.diag([f1, f1, 1.0])
        _, rotations, translations, _ = cv2.decomposeHomographyMat(normalised, np.eye(3))
        candidates = [(r, t.ravel()) for r, t in zip(rotations, translations)]
        in_front = [np.isfinite(_triangulate_midpoint(r, t, n1, n2)[:, 0]).sum() for r, t in candidates]
        return [c for c, n in zip(candidates, in_front) if n >= 0.9 * max(in_front)]

    def cost(coords: np.ndarray) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
        f1, f2 = focals(coords)
        best = None
        for rotation, translation in poses(f1, f2):
            total = 0.0
            for view in views:
                points = _triangulate_midpoint(rotation, translation, x1[view.rows] / f1, x2[view.rows] / f2)
                total += _view_cost(config, view, points)
            if best is None or total < best[0]:
                best = (total, (rotation, translation))
        return best

    coords, (rotation, translation) = _grid_search(
        cost,
        2 if two_free else 1,
        math.log(config.init_focal_search_min_ratio),
        math.log(config.init_focal_search_max_ratio),
        config.init_focal_search_steps if not two_free else (config.init_focal_search_steps + 1) // 2 + 3,
    )
    f1, f2 = focals(coords)
    logger.info(
        "initial pair focal lengths %.1f, %.1f (x max(w,h): %.2f, %.2f)%s, judged by images %s",
        f1, f2, f1 / size1, f2 / size2, " on a plane" if planar else "", [v.image_id for v in views],
    )
    return f1, f2, pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation)


# --------------------------------------------------------------------------- the loop


def _find_initial_pair(session: MappingSession) -> tuple[int, int, pycolmap.Rigid3d] | None:
    """The next untried initial pair, relaxing the requirements when none is left."""
    mapper = session.mapper
    options = session.mapper_options
    while True:
        found = mapper.find_initial_image_pair(options, -1, -1)  # -1: let the mapper choose
        if found is not None:
            (image_id1, image_id2), cam2_from_cam1 = found
            return image_id1, image_id2, cam2_from_cam1
        if session.init_relaxations >= session.config.init_num_relaxations:
            return None
        # Like stock COLMAP: halve the minimum inliers, then the minimum angle, in turn.
        session.init_relaxations += 1
        if session.init_relaxations % 2 == 1:
            options.init_min_num_inliers = max(1, options.init_min_num_inliers // 2)
        else:
            options.init_min_tri_angle /= 2
        mapper.reset_initialization_stats()
        logger.info(
            "relaxing the initial pair: min inliers %d, min angle %.1f°",
            options.init_min_num_inliers, options.init_min_tri_angle,
        )


def _initialize(session: MappingSession) -> bool | None:
    """Register, triangulate and bundle-adjust an initial pair.

    Returns True on success, False when the pair was bad (discard the model and
    try again: the mapper will not offer the pair again), None when no pair is left.
    """
    config = session.config
    mapper = session.mapper
    rec = session.reconstruction
    options = session.mapper_options
    pair = _find_initial_pair(session)
    if pair is None:
        return None
    image_id1, image_id2, cam2_from_cam1 = pair
    calibration = calibrate_initial_pair(session, image_id1, image_id2) if config.init_calibrate_focal else None
    if calibration is not None:
        focal1, focal2, cam2_from_cam1 = calibration
        for image_id, focal in ((image_id1, focal1), (image_id2, focal2)):
            _set_focal(rec.cameras[rec.images[image_id].camera_id], focal)
    # Positional: the binding's keyword names are wrong.
    mapper.register_initial_image_pair(options, image_id1, image_id2, cam2_from_cam1)
    session.mapper_frame_ids = {rec.images[i].frame_id for i in (image_id1, image_id2)}
    init_tri = _triangulation_options(config, min_angle=options.init_min_tri_angle)
    for image_id in (image_id1, image_id2):
        mapper.triangulate_image(init_tri, image_id)
    # Two views hardly constrain focal lengths (not at all when the optical axes meet):
    # refined here they wander off; the third image and global BA calibrate them.
    adjust_global_bundle(session, refine_intrinsics=False)
    rec.normalize()
    mapper.filter_points(options)
    if rec.num_reg_frames() < 2 or rec.num_points3D() < config.abs_pose_min_num_inliers:
        logger.info("initial pair %d + %d failed: %d points", image_id1, image_id2, rec.num_points3D())
        return False
    for image_id in (image_id1, image_id2):
        image = rec.images[image_id]
        xy = session.keypoints(image_id)[image.get_observation_point2D_idxs()]
        _notify_registered(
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
    return True


class _GrowthSchedule:
    """When to run a global bundle adjustment: after relative or absolute growth of the model."""

    def __init__(self, config: MapperConfig, rec: pycolmap.Reconstruction) -> None:
        self.config = config
        self.mark(rec)

    def mark(self, rec: pycolmap.Reconstruction) -> None:
        self.images = rec.num_reg_images()
        self.points = rec.num_points3D()

    def due(self, rec: pycolmap.Reconstruction) -> bool:
        c = self.config
        images, points = rec.num_reg_images(), rec.num_points3D()
        return (
            images >= c.ba_global_images_ratio * self.images
            or images >= c.ba_global_images_freq + self.images
            or points >= c.ba_global_points_ratio * self.points
            or points >= c.ba_global_points_freq + self.points
        )


def _grow_model(session: MappingSession) -> None:
    """Register images one at a time (next best first) until none can join.

    Always ends with a global refinement: the last round that registers nothing
    runs one and retries the failed images after it.
    """
    config = session.config
    rec = session.reconstruction
    mapper = session.mapper
    trials: dict[int, int] = {}
    failed_at: dict[int, int] = {}  # image -> model epoch of its last failure
    epoch = 0  # grows whenever the model changes enough to retry failed images
    schedule = _GrowthSchedule(config, rec)
    refined_since_last_registration = True
    while True:
        candidates = [
            image_id
            for image_id in mapper.find_next_images(session.mapper_options, False)
            if trials.get(image_id, 0) < config.max_reg_trials and failed_at.get(image_id, -1) < epoch
        ]
        registered = None
        for image_id in candidates:
            trials[image_id] = trials.get(image_id, 0) + 1
            result = register_image(session, image_id)
            if result.registered:
                registered = result
                break
            failed_at[image_id] = epoch
            logger.debug("image %d not registered: %s", image_id, result.reason)
        if registered is None:
            if refined_since_last_registration:
                break
            # A global refinement may rescue the failed images: retry them once after it.
            refine_globally(session)
            schedule.mark(rec)
            refined_since_last_registration = True
            epoch += 1
            continue
        epoch += 1
        refined_since_last_registration = False
        # A local adjustment after every registration, also when a global refinement follows:
        # its robust loss and filtering deal with the new image's outliers (its pose and focal
        # come from RANSAC) before the global one, whose loss is not robust, fits everything
        # to them. Skipping it cost accuracy, most where the focal lengths differ
        # (fountain-P11 with crops: camera centres 22 mm instead of 17 mm at 400 px).
        local = adjust_local_bundle(session, registered.image_id)
        # While the local bundle holds the whole model, the local adjustment was a global one
        # (robust, then plain, with the same merging, completion and filtering): the global
        # refinement waits until the model outgrows the bundle.
        if schedule.due(rec) and local.num_images < rec.num_reg_images():
            refine_globally(session)
            schedule.mark(rec)
            refined_since_last_registration = True


def _remaining_cache(
    cache: pycolmap.DatabaseCache, done: set[str], config: MapperConfig
) -> pycolmap.DatabaseCache | None:
    """A database cache of the images no model holds yet (None if fewer than two)."""
    names = {image.name for image in cache.images.values()} - done
    if len(names) < 2:
        return None
    options = pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches, image_names=names)
    return pycolmap.DatabaseCache.create_from_cache(cache, options)


def run_mapper(
    database_path: Path,
    image_dir: Path | None,
    config: MapperConfig,
    observers: Sequence[Observer] = (),
) -> list[pycolmap.Reconstruction]:
    """Reconstruct the scene in a feature/match database, one model per connected part.

    Args:
        database_path: pycolmap database with keypoints, matches and two-view geometries.
        image_dir: where the images are, for point colours (None: no colours).
        config: the mapper's knobs.
        observers: called with :mod:`p35p_sfm.events` as the models grow.

    Returns:
        The models in the order they were built (``ModelFinished.model_index``);
        the first starts from the best initial pair and is usually the largest.
        A model holds the database images it was built from (all images for
        the first, those left over for later ones); only its registered images
        have poses.
    """
    database_path = Path(database_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"no database at {database_path}")
    pycolmap.set_random_seed(config.seed)
    start = time.perf_counter()
    with pycolmap.Database.open(database_path) as database:
        cache = pycolmap.DatabaseCache.create(
            database, pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches)
        )
        keypoints = read_keypoints(database, cache)
    logger.info("database %s: %d images, %d cameras", database_path, cache.num_images(), cache.num_cameras())
    models: list[pycolmap.Reconstruction] = []
    done: set[str] = set()
    remaining: pycolmap.DatabaseCache | None = cache if cache.num_images() >= 2 else None
    while remaining is not None and len(models) < config.max_num_models:
        session = MappingSession(remaining, config, observers, keypoints)
        model = _reconstruct_one(session, image_dir, len(models))
        if model is None:
            break
        models.append(model)
        done |= {model.images[i].name for i in model.reg_image_ids()}
        if not config.multiple_models:
            break
        # A fresh cache (and mapper) without the registered images: the next model
        # cannot start from, or re-register, images a model already holds.
        remaining = _remaining_cache(cache, done, config)
    logger.info(
        "mapping done in %.1f s: %d model(s), %s images registered of %d",
        time.perf_counter() - start, len(models), "+".join(str(m.num_reg_images()) for m in models),
        cache.num_images(),
    )
    return models


def _reconstruct_one(session: MappingSession, image_dir: Path | None, model_index: int) -> pycolmap.Reconstruction | None:
    """Build one model; discard bad starts and too small models and try another pair.

    None when no initial pair is left (or ``init_num_trials`` starts failed).
    """
    config = session.config
    for _ in range(config.init_num_trials):
        rec = pycolmap.Reconstruction()
        session.begin_model(rec)
        status = _initialize(session)
        if status is None:
            session.end_model(discard=True)
            return None
        if status:
            _grow_model(session)
            if rec.num_reg_images() >= config.min_model_size:
                session.end_model(discard=False)
                if image_dir is not None and config.extract_colors:
                    rec.extract_colors_for_all_images(str(image_dir))
                session.notify(ModelFinished(rec, model_index))
                logger.info("model %d: %d images, %d points", model_index, rec.num_reg_images(), rec.num_points3D())
                return rec
            logger.info("discarding a model of %d images (< %d)", rec.num_reg_images(), config.min_model_size)
        session.end_model(discard=True)
    return None
