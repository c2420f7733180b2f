"""A stated uncertainty per focal length: σ_f from the covariance of the final adjustment.

The problem is the one a global bundle adjustment of the model solves (every registered
image, gauge: two camera poses, the intrinsics priors and bounds of :mod:`.priors`), at
the model's current (adjusted) state. ``pycolmap.estimate_ba_covariance`` marginalises the
3D points (Schur complement) and the poses, and returns each camera's intrinsics block;
σ_f is the square root of the focal entry's variance (the mean of the focal entries for
models with two). The prior residuals are part of the problem, so a focal the images
leave open is as sure as its prior says and no surer.

The reprojection residuals are in pixels and the covariance takes them as having unit
variance; the model's actual residual spread is not known in advance, so the covariance is
scaled by the residuals' variance per coordinate when that is larger than 1 (never smaller:
below one pixel, feature noise is not the only error there is).

The adjustments hold each principal point at the image centre, which the true one is not;
with the focal fixed to it the covariance would count feature noise alone. σ_f is instead
taken from the problem in which the principal point is free under a prior centred on its
value (σ = ``focal_sigma_principal_point``·max(w, h), times the zoom the focal suggests: a
digital zoom moves it away from the centre): the focal's trade-off against it, large for a
narrow field of view, is then part of the stated uncertainty.

Every refined focal also has a prior of relative σ 100 % in that problem: a focal the images
leave open (a narrow view of a flat, distant wall: focal against depth) then has σ_f ≈ f
instead of making the whole covariance undefined.

The covariance is dense in the poses, so its cost grows about with the square of the images
(6.5 CPU s at 1200). A model of more than ``focal_sigma_tile_images`` images is cut into tiles of its
covisibility graph (:func:`partition.partition_view_graph`: METIS, each tile grown by
``focal_sigma_tile_overlap`` neighbouring images) and each tile's core gets the σ_f of the tile's
own problem: a focal is fixed by its image's points and near neighbours, and the neighbours
beyond the tile add little (at 1200 images, tiles of 300 + 50 gave 1.000–1.009× the whole
model's σ_f; never less, since a tile holds less data).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyceres
import pycolmap

from ..partition import ViewGraph, partition_view_graph
from .observations import point_positions, reprojection_errors
from .options import MapperConfig, bundle_adjustment_options
from .priors import PriorReport, add_intrinsics_priors, intrinsics_prior

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FocalReport:
    """One image's focal length and how well it is known: the per-image fields of
    ``summary.json`` (``reconstruct``) and ``register.json`` (``register``)."""

    focal_length: float | None = None  # pixels; None: the image is not registered
    focal_sigma: float | None = None  # σ_f (pixels), covariance of the final adjustment; None: unknown
    focal_sigma_ratio: float | None = None  # focal_sigma / focal_length
    focal_flagged: bool = False  # focal_sigma_ratio above the flag ratio: the focal length is poorly determined

    @classmethod
    def of(cls, focal_length: float, focal_sigma: float | None, flag_ratio: float) -> FocalReport:
        """The report of a registered image; ``flag_ratio``: ``MapperConfig.focal_sigma_flag_ratio``."""
        if focal_sigma is None:
            return cls(float(focal_length))
        ratio = focal_sigma / focal_length
        return cls(float(focal_length), float(focal_sigma), float(ratio), bool(ratio > flag_ratio))

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def residual_variance(rec: pycolmap.Reconstruction) -> float:
    """Mean squared reprojection error per image coordinate (px²) over the model's observations."""
    total, count = 0.0, 0
    xyz_of = point_positions(rec)
    for image_id in rec.reg_image_ids():
        error = reprojection_errors(rec, image_id, xyz_of)
        good = np.all(np.isfinite(error), axis=1)
        total += float(np.sum(error[good] ** 2))
        count += 2 * int(good.sum())
    return total / count if count else 1.0


#: σ_f / f of the prior that every refined focal gets in the σ_f problem. A narrow view of a flat,
#: distant wall trades its focal against its depth (nearly) exactly: without a prior the
#: covariance of the whole model is not defined (every σ_f would be lost); with it, that focal's
#: σ_f says "unknown" (≈ 100 %) and the others change by a part in 10⁴ or less. Where 100 % leaves
#: the problem too ill-conditioned for the covariance, 10 % is tried ...
_OPEN_FOCAL_SIGMAS = (1.0, 0.1)
#: ... and a σ_f that is then this share of the prior's or more is the prior's, not the images':
#: reported as the first (100 %).
_OPEN_SHARE = 0.7


def _add_open_focal_priors(
    problem: pyceres.Problem,
    rec: pycolmap.Reconstruction,
    camera_ids: set[int],
    priors: PriorReport,
    sigma_ratio: float,
) -> list[pyceres.CostFunction]:
    """A prior of relative σ ``sigma_ratio`` about its value on the focal of each of ``camera_ids``
    whose focal the problem refines (see :data:`_OPEN_FOCAL_SIGMAS`); the cost functions."""
    costs = []
    for camera_id in sorted(camera_ids):
        camera = rec.cameras[camera_id]
        focal_idxs = [int(i) for i in camera.focal_length_idxs()]
        if set(focal_idxs) & priors.constant_idxs[camera_id]:
            continue
        cost = intrinsics_prior(np.array(camera.params), focal_idxs, camera.mean_focal_length(), sigma_ratio)
        problem.add_residual_block(cost, None, [camera.params])
        costs.append(cost)
    return costs


def _add_principal_point_priors(
    problem: pyceres.Problem, rec: pycolmap.Reconstruction, camera_ids: set[int], sigma_ratio: float
) -> list[pyceres.CostFunction]:
    """A prior on the principal point of each of ``camera_ids`` (cameras the problem refines),
    centred on its value, σ = ``sigma_ratio``·max(w, h) times the zoom the focal suggests
    (focal / max(w, h), at least 1).

    The adjustments hold the principal point at the image centre; the true one is elsewhere by
    an unknown amount, and a focal length that trades off against it (a narrow field of view)
    is less sure than the problem with it fixed says. Returns the cost functions (the problem
    does not own them).
    """
    costs = []
    for camera_id in sorted(camera_ids):
        camera = rec.cameras[camera_id]
        params = camera.params
        size = max(camera.width, camera.height)
        # A digital zoom about the centre moves a principal point away from it by the zoom:
        # taken as the focal over max(w, h), a full-frame camera's at most.
        sigma = sigma_ratio * size * max(1.0, camera.mean_focal_length() / size)
        linear = [(int(i), float(params[i]), sigma) for i in camera.principal_point_idxs()]
        cost = intrinsics_prior(np.array(params), [], None, 1.0, linear)
        problem.add_residual_block(cost, None, [params])
        costs.append(cost)
    return costs


def focal_sigmas(
    rec: pycolmap.Reconstruction,
    config: MapperConfig,
    database_cache: pycolmap.DatabaseCache | None = None,
    *,
    constant_image_ids: set[int] | frozenset[int] = frozenset(),
) -> dict[int, float]:
    """σ_f (pixels) of every camera the final adjustment refines, by camera id; tile by tile for
    a model of more than ``config.focal_sigma_tile_images`` estimated images (module docstring).

    ``constant_image_ids``: images whose pose and camera are held fixed (``register``: the
    model's images), so the σ_f of the others is conditional on them. Cameras the problem
    holds constant, or whose covariance cannot be computed (rank-deficient problem), have
    no entry.
    """
    # Held poses are not in the covariance: only the images it estimates count for its cost.
    if len(set(rec.reg_image_ids()) - constant_image_ids) > config.focal_sigma_tile_images:
        return _tiled_focal_sigmas(rec, config, database_cache, frozenset(constant_image_ids))
    return _whole_focal_sigmas(_registered_copy(rec), config, database_cache, frozenset(constant_image_ids))


def _registered_copy(rec: pycolmap.Reconstruction, image_ids: set[int] | None = None) -> pycolmap.Reconstruction:
    """A copy of ``rec`` holding only its registered images (only those of ``image_ids``, when
    given): estimate_ba_covariance reads the pose of every frame and fails on unregistered ones."""
    copy = pycolmap.Reconstruction(rec)
    if image_ids is not None:
        for image_id in rec.reg_image_ids():
            if image_id not in image_ids:
                copy.deregister_frame(copy.images[image_id].frame_id)
    copy.tear_down()
    return copy


def _tiled_focal_sigmas(
    rec: pycolmap.Reconstruction,
    config: MapperConfig,
    database_cache: pycolmap.DatabaseCache | None,
    constant_image_ids: frozenset[int],
) -> dict[int, float]:
    """:func:`focal_sigmas` tile by tile (module docstring). A camera whose images lie in several
    tiles' cores gets the σ_f of the tile holding most of them: an upper bound."""
    reg_image_ids = sorted(rec.reg_image_ids())
    tiles = partition_view_graph(
        _covisibility_graph(rec, reg_image_ids), config.focal_sigma_tile_images, config.focal_sigma_tile_overlap
    )
    by_name = {rec.images[i].name: i for i in reg_image_ids}
    sigmas: dict[int, float] = {}
    support: dict[int, int] = {}
    for tile in tiles:
        members = {by_name[name] for name in tile.images}
        if {by_name[name] for name in tile.core} <= constant_image_ids:
            continue  # nothing of its core is estimated
        part = _registered_copy(rec, members)
        tile_sigmas = _whole_focal_sigmas(part, config, database_cache, constant_image_ids & members)
        core_cameras = [rec.images[by_name[name]].camera_id for name in tile.core]
        for camera_id in set(core_cameras) & tile_sigmas.keys():
            count = core_cameras.count(camera_id)
            if count > support.get(camera_id, 0):
                sigmas[camera_id], support[camera_id] = tile_sigmas[camera_id], count
    return sigmas


def _covisibility_graph(rec: pycolmap.Reconstruction, image_ids: list[int]) -> ViewGraph:
    """The registered images ``image_ids`` and, per pair of them, the 3D points both observe."""
    index = {image_id: k for k, image_id in enumerate(image_ids)}
    by_length: dict[int, list[list[int]]] = {}
    for point in rec.points3D.values():
        track = sorted({index[element.image_id] for element in point.track.elements})
        by_length.setdefault(len(track), []).append(track)
    n = len(image_ids)
    codes = [np.empty(0, np.int64)]
    for length, tracks in by_length.items():  # the pairs of all tracks of one length at once
        rows = np.asarray(tracks, dtype=np.int64)
        first, second = np.triu_indices(length, 1)
        codes.append((rows[:, first] * n + rows[:, second]).ravel())
    pairs, counts = np.unique(np.concatenate(codes), return_counts=True)
    return ViewGraph([rec.images[i].name for i in image_ids], np.stack([pairs // n, pairs % n], axis=1), counts)


def _whole_focal_sigmas(
    rec: pycolmap.Reconstruction,
    config: MapperConfig,
    database_cache: pycolmap.DatabaseCache | None,
    constant_image_ids: frozenset[int],
) -> dict[int, float]:
    """:func:`focal_sigmas` from the covariance of the whole problem of ``rec``, a copy of the
    model that holds only its registered images (:func:`_registered_copy`)."""
    reg_image_ids = list(rec.reg_image_ids())
    if len(reg_image_ids) < 2:
        return {}
    options = bundle_adjustment_options(config, "global")
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in reg_image_ids:
        ba_config.add_image(image_id)
    variable_cameras = {rec.images[i].camera_id for i in reg_image_ids if i not in constant_image_ids}
    if constant_image_ids:
        for image_id in constant_image_ids:
            if rec.exists_image(image_id) and rec.images[image_id].has_pose:
                ba_config.set_constant_rig_from_world_pose(rec.images[image_id].frame_id)
        for camera_id in {rec.images[i].camera_id for i in reg_image_ids} - variable_cameras:
            ba_config.set_constant_cam_intrinsics(camera_id)
    else:
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    # A principal point the adjustments refined is in the covariance already.
    pp_sigma = 0.0 if config.ba_refine_principal_point else config.focal_sigma_principal_point
    if pp_sigma > 0:
        options.refine_principal_point = True
    scale = max(1.0, residual_variance(rec))
    for open_sigma in _OPEN_FOCAL_SIGMAS:
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, ba_config, rec)
        priors = add_intrinsics_priors(adjuster.problem, rec, config, options, database_cache)
        refined = variable_cameras & priors.constant_idxs.keys()  # those add_intrinsics_priors found refined
        # σ in the problem such that, after the scaling below, it is the σ asked for.
        priors.costs += _add_open_focal_priors(adjuster.problem, rec, refined, priors, open_sigma / math.sqrt(scale))
        if pp_sigma > 0:
            priors.costs += _add_principal_point_priors(adjuster.problem, rec, refined, pp_sigma / math.sqrt(scale))
        covariance = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
        if covariance is not None:
            break
    if covariance is None:
        logger.warning("focal uncertainty: the covariance of the final adjustment could not be computed")
        return {}
    sigmas: dict[int, float] = {}
    for camera_id in sorted(variable_cameras):
        camera = rec.cameras[camera_id]
        if camera_id not in priors.constant_idxs:
            continue  # held constant: no covariance
        constant = priors.constant_idxs[camera_id]
        tangent = [i for i in range(len(camera.params)) if i not in constant]  # rows of the block
        idxs = [tangent.index(int(i)) for i in camera.focal_length_idxs() if int(i) in tangent]
        block = covariance.get_other_params_cov(camera.params)
        if block is None or not idxs:
            continue
        block = np.asarray(block)
        weights = np.zeros(block.shape[0])
        weights[idxs] = 1.0 / len(idxs)
        variance = float(weights @ block @ weights) * scale
        if variance >= 0 and math.isfinite(variance):
            sigma = math.sqrt(variance)
            if open_sigma < _OPEN_FOCAL_SIGMAS[0] and sigma >= _OPEN_SHARE * open_sigma * camera.mean_focal_length():
                sigma = _OPEN_FOCAL_SIGMAS[0] * camera.mean_focal_length()  # the prior's, not the images'
            sigmas[camera_id] = sigma
    return sigmas
