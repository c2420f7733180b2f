"""Intrinsics priors and bounds in bundle adjustment, through pyceres, and which distortion is observable.

pycolmap builds the bundle adjustment problem (``create_default_ceres_bundle_adjuster``);
its ``.problem`` is a ``pyceres.Problem`` once pyceres is imported. Before it is solved,
:func:`add_intrinsics_priors` adds, for every camera whose parameters the problem refines:

- a prior on the focal length (relative σ), centred on the EXIF focal, for cameras with an EXIF
  focal in ``exif_focal = "soft"`` mode (σ = ``exif_focal_sigma_ratio``, a relative σ);
- a zero-mean prior on each distortion parameter (σ = ``ba_distortion_prior_sigma``, or more
  for a narrow field: :func:`distortion_prior_sigmas`);
- bounds: focal length in ``[min_focal_ratio, max_focal_ratio] · max(w, h)``, distortion
  parameters in ``±max_extra_param``;
- the distortion held at its prior value (0) until it is observable
  (:func:`distortion_observable`): the camera's observations must reach
  ``ba_distortion_min_radius`` of the half-diagonal away from the principal point, at
  least ``ba_distortion_min_observations`` of them. Checked over every image of the
  camera (``camera_mode = "single"``: all images share one). Off by default (0): on the
  mixed scenes holding it biased every focal length (docs/benchmarks.md).

All priors of one camera are one residual block (Ceres' ``NormalPrior``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pyceres  # also registers ceres::Problem with pycolmap's bindings
import pycolmap

from .observations import observed_xy
from .options import MapperConfig, bundle_adjustment_options

#: Camera models whose extra parameters are not zero at "no distortion" (no zero-mean prior).
_NON_ZERO_MEAN_MODELS = {"FOV"}


#: σ of the params entries a camera's prior leaves open: pyceres' NormalPrior spans the whole
#: block, and an information of 1e-24 per unit² is none, numerically.
_OPEN_SIGMA = 1e12


def intrinsics_prior(
    params: np.ndarray,
    focal_idxs: Sequence[int],
    prior_focal: float | None,
    focal_sigma_ratio: float,
    linear_priors: Sequence[tuple[int, float, float]] = (),
) -> pyceres.CostFunction:
    """A Gaussian prior over a camera's params block: residuals ``(p_i − μ_i) / σ_i``, one per entry.

    ``prior_focal``: each focal entry gets mean ``prior_focal`` and σ ``focal_sigma_ratio·prior_focal``
    (a relative σ: the log-focal prior to first order). ``linear_priors``: ``(index, mean, σ)``
    of other entries (distortion: mean 0; the principal point of the σ_f problem). The rest
    are open (σ ``_OPEN_SIGMA`` about their current value).

    It is Ceres' C++ ``NormalPrior``, not a Python cost function: pycolmap's solver and its
    covariance hold the GIL while Ceres' worker threads evaluate, so a Python residual there
    deadlocks as soon as a worker thread rather than the calling one reaches it (seen on a
    100-image model).
    """
    mean = np.array(params, dtype=float)
    sigma = np.full(len(mean), _OPEN_SIGMA)
    if prior_focal is not None:
        mean[list(focal_idxs)] = prior_focal
        sigma[list(focal_idxs)] = focal_sigma_ratio * prior_focal
    for idx, value, spread in linear_priors:
        mean[idx], sigma[idx] = value, spread
    return pyceres.factors.NormalPrior(mean, np.diag(sigma**2))


@dataclass
class PriorReport:
    """What :func:`add_intrinsics_priors` did to one problem."""

    num_focal_priors: int = 0
    num_distortion_priors: int = 0
    num_distortion_held: int = 0  # cameras whose distortion stayed at its prior value
    #: Params entries held constant, per camera the problem refines (its tangent space is the rest).
    constant_idxs: dict[int, set[int]] = field(default_factory=dict)
    #: The prior cost functions and manifolds, kept alive while the problem uses them.
    costs: list[pyceres.CostFunction] = field(default_factory=list)
    manifolds: list[pyceres.Manifold] = field(default_factory=list)


def _far_observations(rec: pycolmap.Reconstruction, image_ids: list[int], min_radius: float, enough: int) -> int:
    """Observations in ``image_ids`` (images of one camera) farther than ``min_radius`` of the
    half-diagonal from the principal point; counting stops at ``enough``."""
    count = 0
    for image_id in image_ids:
        image = rec.images[image_id]
        camera = image.camera
        half_diagonal = 0.5 * math.hypot(camera.width, camera.height)
        centre = np.array([camera.principal_point_x, camera.principal_point_y])
        xy = observed_xy(image)
        count += int(np.count_nonzero(np.linalg.norm(xy - centre, axis=1) >= min_radius * half_diagonal))
        if count >= enough:
            break
    return count


def _images_by_camera(rec: pycolmap.Reconstruction) -> dict[int, list[int]]:
    images: dict[int, list[int]] = {}
    for image_id in rec.reg_image_ids():
        images.setdefault(rec.images[image_id].camera_id, []).append(image_id)
    return images


def distortion_observable(
    rec: pycolmap.Reconstruction, camera_id: int, config: MapperConfig, image_ids: list[int] | None = None
) -> bool:
    """Whether the camera's observations determine its distortion: at least
    ``ba_distortion_min_observations`` of them (over all its registered images, or ``image_ids``)
    lie farther than ``ba_distortion_min_radius`` of the half-diagonal from the principal point."""
    enough = config.ba_distortion_min_observations
    if enough <= 0:
        return True
    if image_ids is None:
        image_ids = _images_by_camera(rec).get(camera_id, [])
    return _far_observations(rec, image_ids, config.ba_distortion_min_radius, enough) >= enough


#: Radial parameters whose displacement at normalised radius r goes as r**power (the leading
#: terms; the others keep the plain σ).
_RADIAL_POWERS = {"k": 2, "k1": 2, "k2": 4}


def distortion_prior_sigmas(camera: pycolmap.Camera, extra: list[int], config: MapperConfig) -> dict[int, float]:
    """σ of the zero-mean prior on each distortion parameter ``extra`` of one camera, by index.

    What a lens may have, on a physical scale: ``ba_distortion_prior_sigma`` (σ_0, normalised
    coordinates) or, where that is less, what displaces the image corner by
    ``ba_distortion_corner_sigma`` of its radius (k1 r_c² = that share, r_c the corner's
    normalised radius). A digital zoom keeps a lens's k1 (σ_0 holds), but a long lens's own
    pincushion, about 1 % at the corner of its narrow field, is a k1 of 0.1–0.2 or more in its
    normalised coordinates: σ_0 alone pulls such a focal down with its k1 (sacre-coeur's
    long-focal internet photos, about 2 %: docs/log/honest-focal.md).
    """
    sigma0 = config.ba_distortion_prior_sigma
    corner = 0.5 * math.hypot(camera.width, camera.height) / camera.mean_focal_length()
    names = [name.strip() for name in camera.params_info.split(",")]
    sigmas = {}
    for idx in extra:
        power = _RADIAL_POWERS.get(names[idx]) if idx < len(names) else None
        sigma = sigma0
        if power is not None and config.ba_distortion_corner_sigma > 0 and corner > 0:
            sigma = max(sigma0, config.ba_distortion_corner_sigma / corner**power)
        sigmas[idx] = sigma
    return sigmas


def _distortion_idxs(camera: pycolmap.Camera) -> list[int]:
    if camera.model.name in _NON_ZERO_MEAN_MODELS:
        return []
    return [int(i) for i in camera.extra_params_idxs()]


def _constant_idxs(camera: pycolmap.Camera, options: pycolmap.BundleAdjustmentOptions) -> set[int]:
    """The params entries pycolmap's adjuster keeps constant (as its SubsetManifold does)."""
    constant: set[int] = set()
    if not options.refine_focal_length:
        constant |= {int(i) for i in camera.focal_length_idxs()}
    if not options.refine_principal_point:
        constant |= {int(i) for i in camera.principal_point_idxs()}
    if not options.refine_extra_params:
        constant |= {int(i) for i in camera.extra_params_idxs()}
    return constant


def prior_focal_length(
    camera: pycolmap.Camera, database_camera: pycolmap.Camera | None, config: MapperConfig
) -> float | None:
    """The EXIF focal a camera's focal prior is centred on, or None (no prior)."""
    if config.exif_focal != "soft" or database_camera is None or not database_camera.has_prior_focal_length:
        return None
    return float(database_camera.mean_focal_length())


def _bound_intrinsics(
    problem: pyceres.Problem,
    camera: pycolmap.Camera,
    config: MapperConfig,
    focal_idxs: Sequence[int],
    extra_idxs: Sequence[int],
) -> None:
    """Bound the refined focal entries to the plausible range and the distortion entries to
    ``±max_extra_param``, after clipping their values into those bounds."""
    params = camera.params
    size = max(camera.width, camera.height)
    values = np.array(params)
    lower, upper = config.min_focal_ratio * size, config.max_focal_ratio * size
    clipped = False
    for idx in focal_idxs:
        if not lower <= values[idx] <= upper:
            values[idx] = min(max(values[idx], lower), upper)
            clipped = True
    for idx in extra_idxs:
        if abs(values[idx]) > config.max_extra_param:
            values[idx] = math.copysign(config.max_extra_param, values[idx])
            clipped = True
    if clipped:
        camera.params = values
    for idx in focal_idxs:
        problem.set_parameter_lower_bound(params, idx, lower)
        problem.set_parameter_upper_bound(params, idx, upper)
    for idx in extra_idxs:
        problem.set_parameter_lower_bound(params, idx, -config.max_extra_param)
        problem.set_parameter_upper_bound(params, idx, config.max_extra_param)


def add_intrinsics_priors(
    problem: pyceres.Problem,
    rec: pycolmap.Reconstruction,
    config: MapperConfig,
    options: pycolmap.BundleAdjustmentOptions,
    database_cache: pycolmap.DatabaseCache | None = None,
) -> PriorReport:
    """Priors, bounds and the observability rule on every camera the problem refines.

    ``database_cache`` gives the EXIF focal lengths (the cameras as imported); without it no
    camera has a focal prior. Cameras that are constant in the problem are left alone.
    A camera whose distortion is not observable gets distortion 0 (its prior value), held
    constant. Values outside the bounds are clipped into them first. Each distortion prior's
    σ is :func:`distortion_prior_sigmas`'s.
    """
    report = PriorReport()
    images_by_camera: dict[int, list[int]] | None = None
    for camera_id, camera in rec.cameras.items():
        params = camera.params
        if not problem.has_parameter_block(params) or problem.is_parameter_block_constant(params):
            continue
        constant = _constant_idxs(camera, options)
        report.constant_idxs[camera_id] = constant
        if not config.ba_priors:
            continue
        focal_idxs = [int(i) for i in camera.focal_length_idxs()]
        extra = [i for i in _distortion_idxs(camera) if i not in constant]
        if extra and images_by_camera is None:
            images_by_camera = _images_by_camera(rec)
        if extra and not distortion_observable(rec, camera_id, config, images_by_camera.get(camera_id, [])):
            values = np.array(params)
            values[extra] = 0.0
            camera.params = values
            params = camera.params
            constant |= set(extra)
            extra = []
            report.num_distortion_held += 1
        if constant:
            if len(constant) == len(params):
                problem.set_parameter_block_constant(params)
                del report.constant_idxs[camera_id]
                continue
            manifold = pyceres.SubsetManifold(len(params), sorted(constant))
            problem.set_manifold(params, manifold)
            report.manifolds.append(manifold)
        _bound_intrinsics(problem, camera, config, [i for i in focal_idxs if i not in constant], extra)
        database_camera = None
        if database_cache is not None and database_cache.exists_camera(camera_id):
            database_camera = database_cache.camera(camera_id)
        prior_focal = None
        if not set(focal_idxs) & constant:
            prior_focal = prior_focal_length(camera, database_camera, config)
        spreads = distortion_prior_sigmas(camera, extra, config)
        linear = [(i, 0.0, spreads[i]) for i in extra]
        if prior_focal is None and not linear:
            continue
        cost = intrinsics_prior(np.array(params), focal_idxs, prior_focal, config.exif_focal_sigma_ratio, linear)
        problem.add_residual_block(cost, None, [params])
        report.costs.append(cost)
        report.num_focal_priors += prior_focal is not None
        report.num_distortion_priors += bool(extra)
    return report


def solve_with_priors(
    rec: pycolmap.Reconstruction,
    config: MapperConfig,
    options: pycolmap.BundleAdjustmentOptions,
    ba_config: pycolmap.BundleAdjustmentConfig,
    database_cache: pycolmap.DatabaseCache | None = None,
) -> pycolmap.BundleAdjustmentSummary:
    """pycolmap's adjuster for ``ba_config`` with these priors and bounds added, solved; its summary."""
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, ba_config, rec)
    priors = add_intrinsics_priors(adjuster.problem, rec, config, options, database_cache)
    summary = adjuster.solve()
    del priors  # its cost functions had to outlive the solve
    return summary


def adjust_with_priors(
    rec: pycolmap.Reconstruction, config: MapperConfig, *, rounds: int = 3, max_iterations: int = 200
) -> None:
    """Global adjustments of all of ``rec`` (gauge: two camera poses) with these priors and bounds,
    ``rounds`` times from where the last stopped, outside any mapping session: for checks and
    benchmarks that re-adjust a finished model (the mapper's own are in :mod:`.bundle`)."""
    options = bundle_adjustment_options(config, "global")
    options.print_summary = False
    options.ceres.solver_options.max_num_iterations = max_iterations
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        ba_config.add_image(image_id)
    ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    for _ in range(rounds):
        solve_with_priors(rec, config, options, ba_config)
