"""Geometry API: the P3.5P minimal solver and the robust pose + focal estimator.

Arrays in, pycolmap objects out. The work happens in the native core
(``p35p_sfm._core``); this module converts inputs, names the results and turns
them into ``pycolmap.Rigid3d`` / ``pycolmap.Camera``.

Camera convention (as pycolmap's SIMPLE_PINHOLE):
``x - c = focal * (R X + t)[:2] / (R X + t)[2]`` with ``c`` the principal point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np
import pycolmap

from . import _core

__all__ = [
    "P35PSolution",
    "P35PStatus",
    "P35PBatchSolutions",
    "RansacOptions",
    "PoseFocalEstimate",
    "solve_p35p",
    "p35p_status",
    "solve_p35p_batch",
    "estimate_pose_focal",
    "camera_from_estimate",
    "focal_bounds_from_field_of_view",
    "relative_focal_sigma",
    "rotation_angle_deg",
]


_FLOAT64 = np.dtype(np.float64)


def _as_float64(values: object, name: str) -> np.ndarray:
    """``values`` as a native float64 ndarray (the binding makes it contiguous); ValueError naming ``name``."""
    if type(values) is np.ndarray and values.dtype is _FLOAT64:  # fast path: once per minimal solve
        return values
    if np.iscomplexobj(values):
        raise ValueError(f"{name} must be real, got complex values")
    try:
        return np.ascontiguousarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array: {error}") from None


def _principal_point(principal_point: Sequence[float]) -> tuple[float, float]:
    try:  # fast path for the usual tuple of two numbers (this runs once per minimal solve)
        cx, cy = principal_point
        return float(cx), float(cy)
    except (TypeError, ValueError):
        raise ValueError(f"principal_point must be two numbers (cx, cy), got {np.shape(principal_point)}") from None


def _rigid3d(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


# One camera from the P3.5P solver: ``R``, ``t`` (``cam_from_world``), ``focal`` (pixels) and
# ``residual`` (pixels, the error of the filtering coordinate). A native class, so that one
# minimal solve from Python costs one call; ``cam_from_world`` is added here.
P35PSolution = _core.P35PSolution
P35PSolution.cam_from_world = property(lambda self: _rigid3d(self.R, self.t), doc="The pose as a ``pycolmap.Rigid3d``.")


def solve_p35p(
    points2D: np.ndarray,
    points3D: np.ndarray,
    principal_point: Sequence[float] = (0.0, 0.0),
    *,
    filter: bool = True,
    epsilon: float = 0.01,
    half: str = "x",
) -> list[P35PSolution]:
    """Solve Wu's P3.5P minimal problem: pose + focal from 4 points, 7 coordinates used.

    Args:
        points2D: (4, 2) image points in pixels.
        points3D: (4, 3) world points.
        principal_point: (cx, cy) in pixels.
        filter: Keep only candidates whose 8th (filtering) coordinate reprojects
            within ``epsilon * focal`` pixels and whose 4 depths are positive.
        epsilon: Filter threshold relative to the focal length (0.01 ≈ 0.57°).
        half: Which coordinate of the 4th point is used to solve, ``"x"`` or ``"y"``;
            the other one filters.

    Returns:
        Up to 10 solutions (usually 1 with filtering on good data, 0 for outliers).
        Degenerate configurations (collinear or repeated points) give an empty list.

    Raises:
        ValueError: wrong shapes, non-finite values, bad ``half`` / ``epsilon``.
    """
    # One native call: it reads float64 arrays in place and hands other inputs
    # to _as_float64 / _principal_point below.
    return _core.solve_p35p(points2D, points3D, principal_point, filter, epsilon, half)


# How a solve ended: ``ok``, ``non_finite``, ``degenerate`` (collinear or repeated points),
# ``template_failed``, ``focal_unobservable`` (coplanar points seen head-on: the focal trades
# off against the depth, no solutions are returned). A native enum.
P35PStatus = _core.P35PStatus


def p35p_status(
    points2D: np.ndarray, points3D: np.ndarray, principal_point: Sequence[float] = (0.0, 0.0), *, half: str = "x"
) -> P35PStatus:
    """Why :func:`solve_p35p` on these points gives the solutions it gives (the filter aside).

    ``P35PStatus.focal_unobservable``: the 4 points are coplanar and their image is (up to
    rounding) an affine image of the plane, i.e. the plane is seen head-on; the focal length
    is then not determined by the input and the solver returns no solution.

    Raises:
        ValueError: as :func:`solve_p35p`.
    """
    return _core.solve_p35p_with_status(points2D, points3D, principal_point, True, 0.01, half)[1]


class P35PBatchSolutions(NamedTuple):
    """All solutions of a batch, one row each; ``problem_index`` says which problem a row solves."""

    R: np.ndarray  # (M, 3, 3)
    t: np.ndarray  # (M, 3)
    focal: np.ndarray  # (M,)
    residual: np.ndarray  # (M,)
    problem_index: np.ndarray  # (M,) int64, into the N problems


def solve_p35p_batch(
    points2D: np.ndarray,
    points3D: np.ndarray,
    principal_point: Sequence[float] = (0.0, 0.0),
    *,
    filter: bool = True,
    epsilon: float = 0.01,
    half: str = "x",
) -> P35PBatchSolutions:
    """Solve N P3.5P problems in one native call (see :func:`solve_p35p`).

    Args:
        points2D: (N, 4, 2) image points in pixels.
        points3D: (N, 4, 3) world points.
    """
    cx, cy = _principal_point(principal_point)
    rows, index = _core.solve_p35p_batch(
        _as_float64(points2D, "points2D"), _as_float64(points3D, "points3D"), cx, cy, bool(filter), float(epsilon), half
    )
    return P35PBatchSolutions(rows[:, :9].reshape(-1, 3, 3), rows[:, 9:12], rows[:, 12], rows[:, 13], index)


# The native options with their defaults: the one definition of the estimator's options
# (``p35p::RansacOptions`` in native/include/p35p/pose_focal_ransac.h).
_NATIVE_DEFAULTS = _core.RansacOptions()


@dataclass
class RansacOptions:
    """Options of the LO-RANSAC pose + focal estimator (the inlier threshold is ``max_error``).

    Fields and defaults are those of the native ``p35p::RansacOptions`` (a test checks that
    they match); the native ``check_options`` validates them, here at construction.
    """

    confidence: float = _NATIVE_DEFAULTS.confidence  # for adaptive termination
    min_iterations: int = _NATIVE_DEFAULTS.min_iterations
    max_iterations: int = _NATIVE_DEFAULTS.max_iterations
    min_num_inliers: int = _NATIVE_DEFAULTS.min_num_inliers  # fewer: no model
    seed: int = _NATIVE_DEFAULTS.seed  # same seed, same input: same result
    filter_epsilon: float = _NATIVE_DEFAULTS.filter_epsilon  # P3.5P filter threshold (times focal)
    local_optimization: bool = _NATIVE_DEFAULTS.local_optimization
    final_refinement: bool = _NATIVE_DEFAULTS.final_refinement
    # The final refinement fits the points within this many max_error (robust loss of scale
    # max_error): true inliers beyond max_error, e.g. of triangulated points, pin the focal too.
    # The inlier mask stays that of max_error.
    refinement_error_factor: float = _NATIVE_DEFAULTS.refinement_error_factor
    # Pixels; hypotheses outside [min_focal, max_focal] are rejected early.
    min_focal: float = _NATIVE_DEFAULTS.min_focal
    max_focal: float = _NATIVE_DEFAULTS.max_focal
    # Pixels; > 0 adds a prior to the refinement (e.g. from EXIF), with a relative standard deviation.
    focal_prior: float = _NATIVE_DEFAULTS.focal_prior
    focal_prior_sigma: float = _NATIVE_DEFAULTS.focal_prior_sigma

    def __post_init__(self) -> None:
        self.to_native(_NATIVE_DEFAULTS.max_error)

    def to_native(self, max_error: float) -> _core.RansacOptions:
        """The native options struct, with the inlier threshold ``max_error`` (pixels), checked.

        Raises:
            ValueError: naming the first invalid option.
        """
        native = _core.RansacOptions()
        for name, value in [("max_error", max_error), *((f.name, getattr(self, f.name)) for f in fields(self))]:
            # Plain Python scalars of the native field's type: the struct rejects numpy ones (np.True_, np.int64).
            kind = type(getattr(_NATIVE_DEFAULTS, name))
            try:
                setattr(native, name, kind(value))
            except (TypeError, ValueError, OverflowError):
                what = {bool: "a bool", int: "an integer"}.get(kind, "a number")
                raise ValueError(f"{name} must be {what} that the native option can hold, got {value!r}") from None
        native.check()
        return native


def focal_bounds_from_field_of_view(size: float, min_fov_deg: float, max_fov_deg: float) -> tuple[float, float]:
    """Focal bounds (pixels) for a field of view range across an image dimension of ``size`` pixels.

    A wider field of view means a shorter focal, so ``max_fov_deg`` gives ``min_focal``.
    """
    if not 0 < min_fov_deg < max_fov_deg < 180:
        raise ValueError(f"need 0 < min_fov < max_fov < 180 degrees, got {min_fov_deg}, {max_fov_deg}")

    def focal(fov: float) -> float:
        return 0.5 * size / math.tan(math.radians(fov) / 2)

    return focal(max_fov_deg), focal(min_fov_deg)


@dataclass
class PoseFocalEstimate:
    """Result of :func:`estimate_pose_focal`."""

    cam_from_world: pycolmap.Rigid3d
    focal_length: float
    inlier_mask: np.ndarray  # (N,) bool
    num_inliers: int
    num_iterations: int
    num_hypotheses: int  # models scored, after the P3.5P filter and the focal bounds
    principal_point: tuple[float, float] = field(default=(0.0, 0.0))


def estimate_pose_focal(
    points2D: np.ndarray,
    points3D: np.ndarray,
    principal_point: Sequence[float],
    *,
    max_error: float = _NATIVE_DEFAULTS.max_error,
    options: RansacOptions | None = None,
) -> PoseFocalEstimate | None:
    """Estimate camera pose and focal length from 2D-3D matches with outliers (LO-RANSAC + P3.5P).

    Args:
        points2D: (N, 2) image points in pixels, N >= 4.
        points3D: (N, 3) world points.
        principal_point: (cx, cy) in pixels (usually the image centre).
        max_error: Inlier threshold on the reprojection error, pixels.
        options: Further RANSAC options; defaults when None.

    Returns:
        The estimate, or None when no model reaches ``options.min_num_inliers``.

    Raises:
        ValueError: wrong shapes, N < 4, non-finite values, invalid options.
    """
    options = options or RansacOptions()
    cx, cy = _principal_point(principal_point)
    native = _core.estimate_pose_focal(
        _as_float64(points2D, "points2D"), _as_float64(points3D, "points3D"), cx, cy, options.to_native(max_error)
    )
    if native is None:
        return None
    return PoseFocalEstimate(
        cam_from_world=_rigid3d(native.R, native.t),
        focal_length=native.focal,
        inlier_mask=native.inlier_mask,
        num_inliers=native.num_inliers,
        num_iterations=native.num_iterations,
        num_hypotheses=native.num_hypotheses,
        principal_point=(cx, cy),
    )


def camera_from_estimate(
    estimate: PoseFocalEstimate,
    width: int,
    height: int,
    *,
    model: str = "SIMPLE_RADIAL",
    camera_id: int = pycolmap.INVALID_CAMERA_ID,
) -> pycolmap.Camera:
    """A ``pycolmap.Camera`` (SIMPLE_PINHOLE or SIMPLE_RADIAL) with the estimated focal length.

    The principal point is the one the estimate was made with; radial distortion starts at 0.
    """
    if model not in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL"):
        raise ValueError(f"model must be SIMPLE_PINHOLE or SIMPLE_RADIAL, got {model!r}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    camera = pycolmap.Camera.create_from_model_name(camera_id, model, estimate.focal_length, width, height)
    camera.principal_point_x, camera.principal_point_y = estimate.principal_point
    camera.has_prior_focal_length = False
    return camera


def relative_focal_sigma(
    points2D: np.ndarray,
    points3D: np.ndarray,
    cam_from_world: pycolmap.Rigid3d,
    focal_length: float,
    principal_point: Sequence[float] = (0.0, 0.0),
) -> float:
    """σ_f / f of a pose + focal fit on its inliers: the Gauss-Newton covariance of the 7 unknowns.

    The residuals are the reprojection errors of ``points2D`` (pixels) under the pinhole camera
    ``(cam_from_world, focal_length, principal_point)``; their variance is estimated from the
    fit itself (``Σ r² / (2N − 7)``). Far, narrow-field views and inliers bunched near the
    principal point give a large value: the focal trades against the distance there.
    Infinite when fewer than 5 points lie in front of the camera or the normal matrix is singular.
    """
    x = _as_float64(points2D, "points2D") - np.asarray(_principal_point(principal_point))
    world = _as_float64(points3D, "points3D")
    cam = world @ cam_from_world.rotation.matrix().T + cam_from_world.translation
    front = cam[:, 2] > 1e-12
    x, cam = x[front], cam[front]
    n = len(cam)
    if n < 5:
        return math.inf
    f = float(focal_length)
    inv_z = 1.0 / cam[:, 2]
    u, v = cam[:, 0] * inv_z, cam[:, 1] * inv_z
    residuals = np.concatenate([f * u - x[:, 0], f * v - x[:, 1]])
    # d(projection)/d(camera point): f/z [[1, 0, -u], [0, 1, -v]]; camera point = exp(ω) R X + t.
    du = f * inv_z[:, None] * np.column_stack([np.ones(n), np.zeros(n), -u])
    dv = f * inv_z[:, None] * np.column_stack([np.zeros(n), np.ones(n), -v])

    def d_rotation(d: np.ndarray) -> np.ndarray:  # d · (-[p]×) for each row, p = camera point (≈ R X)
        return np.cross(cam, d)

    jacobian = np.zeros((2 * n, 7))
    jacobian[:n, :3], jacobian[n:, :3] = d_rotation(du), d_rotation(dv)
    jacobian[:n, 3:6], jacobian[n:, 3:6] = du, dv
    jacobian[:n, 6], jacobian[n:, 6] = u, v
    # Scale the focal column to relative units (f · ∂/∂f): the result is σ_f / f directly.
    jacobian[:, 6] *= f
    variance = float(residuals @ residuals) / max(2 * n - 7, 1)
    try:
        covariance = np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return math.inf
    value = variance * covariance[6, 6]
    return math.sqrt(value) if np.isfinite(value) and value >= 0 else math.inf


def rotation_angle_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """Angle (degrees) of the rotation between rotation matrices, that of ``R_a R_bᵀ``.

    ``(..., 3, 3)`` arrays broadcast: ``R[:, None]`` against ``R[None, :]`` gives all pairs.
    The trace of ``R_a R_bᵀ`` is the element-wise dot product of the two matrices.
    """
    trace = np.einsum("...ij,...ij->...", np.asarray(rotation_a), np.asarray(rotation_b))
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
