"""Local and global bundle adjustment, frame filtering.

Registering frames from outside ``IncrementalMapper.register_next_image``
leaves the mapper's private per-camera/per-rig counters behind, so the
mapper's own local bundle adjustment and frame filtering would fail
(``IndexError: unordered_map::at``). Local and global bundle adjustment are
therefore configured here (``BundleAdjustmentConfig`` +
``create_default_bundle_adjuster``), and frames are filtered through the
observation manager.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pycolmap

from ..events import BundleAdjusted, PointsFiltered
from .options import bundle_adjustment_options
from .priors import solve_with_priors
from .session import MappingSession

logger = logging.getLogger(__name__)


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


def _solve(
    session: MappingSession, options: pycolmap.BundleAdjustmentOptions, ba_config: pycolmap.BundleAdjustmentConfig
):
    """pycolmap's adjuster with our intrinsics priors and bounds (:mod:`.priors`) added; its summary."""
    return solve_with_priors(session.reconstruction, session.config, options, ba_config, session.database_cache)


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
        frame_ids = {rec.images[i].frame_id for i in [image_id, *local_bundle]}
        held_frames = frame_ids & session.held_frame_ids
        for frame_id in held_frames:
            ba_config.set_constant_rig_from_world_pose(frame_id)
        if not held_frames:  # held poses fix the gauge themselves
            ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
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
        # ... and so do the cameras the session holds (weak focal lengths among them).
        held = session.intrinsics_held_camera_ids()
        for camera_id, count in in_bundle.items():
            if count < per_camera.get(camera_id, 0) or camera_id in held:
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
            try:  # a modified point may have been merged away or filtered since
                short = points3D[point3D_id].track.length() <= _MAX_VARIABLE_TRACK_LENGTH
            except KeyError:
                continue
            if short:
                ba_config.add_variable_point(point3D_id)
                variable.add(point3D_id)
        options = bundle_adjustment_options(config, "local", robust=robust)
        summary = _solve(session, options, ba_config)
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


def adjust_global_bundle(
    session: MappingSession,
    *,
    refine_intrinsics: bool = True,
    function_tolerance: float = 0.0,
    max_num_iterations: int | None = None,
) -> bool:
    """One bundle adjustment of the whole model (gauge: two camera poses). False if not possible.

    ``refine_intrinsics=False`` keeps every camera fixed whatever the config says.
    ``function_tolerance``: the relative cost decrease of an iteration below which Ceres stops
    (0: only the gradient and the iteration limit stop it, as in stock COLMAP).
    ``max_num_iterations``: that limit (None: ``ba_global_max_num_iterations``).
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
    held_frames = set(reg_frame_ids) & session.held_frame_ids
    for frame_id in held_frames:
        ba_config.set_constant_rig_from_world_pose(frame_id)
    if len(held_frames) < 2:  # two held poses fix the gauge themselves
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    for camera_id in session.held_camera_ids & {rec.images[i].camera_id for i in ba_config.images}:
        ba_config.set_constant_cam_intrinsics(camera_id)
    options = bundle_adjustment_options(session.config, "global")
    options.ceres.solver_options.function_tolerance = function_tolerance
    if max_num_iterations is not None:
        options.ceres.solver_options.max_num_iterations = max_num_iterations
    if not refine_intrinsics:
        options.refine_focal_length = options.refine_extra_params = options.refine_principal_point = False
    summary = _solve(session, options, ba_config)
    return summary.is_solution_usable()


def adjust_given_model(session: MappingSession, image_ids: set[int]) -> int:
    """One bundle adjustment of ``image_ids`` (poses, cameras) and every point they observe, the
    other images' poses and cameras held: the new images of ``register`` adjusted together once
    all have joined. Then their points with large errors or small angles are filtered.

    Returns the number of points filtered (0 when nothing could be adjusted).
    """
    rec = session.reconstruction
    config = session.config
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in sorted(image_ids):
        ba_config.add_image(image_id)
    # The points' observations in other images enter with those images' poses fixed; their
    # cameras are fixed here.
    own_cameras = {rec.images[i].camera_id for i in image_ids}
    for image_id in rec.reg_image_ids():
        camera_id = rec.images[image_id].camera_id
        if image_id not in image_ids and camera_id not in own_cameras:
            ba_config.set_constant_cam_intrinsics(camera_id)
    for camera_id in own_cameras & session.intrinsics_held_camera_ids():
        ba_config.set_constant_cam_intrinsics(camera_id)
    summary = _solve(session, bundle_adjustment_options(config, "global"), ba_config)
    if not summary.is_solution_usable():
        logger.warning("the joint adjustment of the new images failed: %s", summary.message)
        return 0
    num_filtered = session.observation_manager.filter_points3D_in_images(
        config.filter_max_reproj_error, config.filter_min_tri_angle, set(image_ids)
    )
    session.notify(BundleAdjusted(rec, "local"))
    if num_filtered:
        session.notify(PointsFiltered(rec, num_filtered))
    return num_filtered


def adjust_seam(session: MappingSession, frame_ids: set[int]) -> int:
    """Adjust the poses and cameras of ``frame_ids`` and every point their images observe, the
    other frames and cameras held (their observations of those points enter with them fixed):
    the seam of two joined models, whose interiors each model adjusted already. Then the points
    of the seam with large errors or small angles are filtered and the tracks there completed
    and merged, ``ba_local_max_refinements`` rounds at most (the first with a robust loss).

    Returns the number of points filtered. With no frame outside the seam, the gauge is fixed by
    two camera poses (a global adjustment).
    """
    rec = session.reconstruction
    config = session.config
    image_ids = {data_id.id for frame_id in frame_ids for data_id in rec.frames[frame_id].image_ids}
    num_filtered = 0
    for round_index in range(config.ba_local_max_refinements):
        ba_config = pycolmap.BundleAdjustmentConfig()
        for image_id in sorted(image_ids):
            ba_config.add_image(image_id)
        point3D_ids = {p.point3D_id for i in image_ids for p in rec.images[i].points2D if p.has_point3D()}
        for point3D_id in point3D_ids:
            ba_config.add_variable_point(point3D_id)
        if set(rec.reg_frame_ids()) <= frame_ids:
            ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        for camera_id in session.intrinsics_held_camera_ids() & {rec.images[i].camera_id for i in image_ids}:
            ba_config.set_constant_cam_intrinsics(camera_id)
        options = bundle_adjustment_options(config, "global", robust=round_index == 0)
        _solve(session, options, ba_config)
        filtered = session.observation_manager.filter_points3D_in_images(
            config.filter_max_reproj_error, config.filter_min_tri_angle, image_ids
        )
        num_filtered += filtered
        changed = filtered + session.mapper.complete_and_merge_tracks(session.triangulation_options)
        if changed < config.ba_local_max_refinement_change * max(1, len(point3D_ids)):
            break
    session.notify(BundleAdjusted(rec, "local"))
    if num_filtered:
        session.notify(PointsFiltered(rec, num_filtered))
    return num_filtered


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


def refine_globally(session: MappingSession, *, final: bool = True, max_num_iterations: int | None = None) -> None:
    """Complete/merge tracks, retriangulate, then alternate global BA and filtering until stable.

    ``final=False`` (a refinement while the model still grows) stops each adjustment once an
    iteration lowers the cost by less than ``ba_global_growth_function_tolerance``: on long
    chains of images the last tens of iterations move the cost by 1e-5 each, and the next
    refinement continues from there anyway. ``max_num_iterations`` caps each adjustment (None:
    ``ba_global_max_num_iterations``).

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
        tolerance = 0.0 if final else config.ba_global_growth_function_tolerance
        if not adjust_global_bundle(session, function_tolerance=tolerance, max_num_iterations=max_num_iterations):
            break
        if not session.held_frame_ids:  # held poses keep the model's frame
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
