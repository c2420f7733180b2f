"""The checks every pose + focal estimate must pass, shared by the tests and the fuzzer.

:func:`estimate_violations` lists what is wrong with an estimate (nothing, for a valid one);
the fuzzer counts the violations by kind, the tests assert there are none
(:func:`assert_valid_estimate`). Valid means: finite pose and focal, a proper rotation, the
focal within the options' bounds, an inlier mask that agrees with ``num_inliers`` and holds
only points in front of the camera within ``max_error`` pixels, and at least 4 distinct,
non-collinear inlier world points (3 points fix only 6 of the 7 unknowns).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..geometry import PoseFocalEstimate, RansacOptions

# The kinds of violation, in the order they are checked.
VIOLATIONS = ("bad_shape", "nan_output", "bad_focal", "bad_rotation", "inlier_violation", "degenerate_model")

# Largest |R R^T - I| of a rotation.
ROTATION_TOLERANCE = 1e-6
# Inlier point sets whose second singular value is below this fraction of the first are
# collinear: well inside the estimator's own threshold (a std ratio of 1e-5).
COLLINEAR_SPREAD = 1e-6


@dataclass(frozen=True)
class Violation:
    kind: str  # one of VIOLATIONS
    detail: dict = field(default_factory=dict)  # plain numbers and lists (JSON)


def rotation_defect(R: np.ndarray) -> np.ndarray:
    """Per matrix of (..., 3, 3): max |R R^T - I|, or inf for a reflection."""
    with np.errstate(all="ignore"):
        defect = np.abs(np.einsum("...ij,...kj->...ik", R, R) - np.eye(3)).max(axis=(-2, -1))
        return np.where(np.linalg.det(R) > 0, defect, np.inf)


def _exact_scale(*arrays: np.ndarray) -> int:
    """A power-of-2 exponent that brings the arrays' magnitudes below 1 (exact scaling, so that
    coordinates near the double range do not overflow in R X + t; projections are unchanged)."""
    largest = max(float(np.abs(a).max(initial=0.0)) for a in arrays)
    return int(np.frexp(largest)[1]) if 0.0 < largest < math.inf else 0


def _inlier_set_violations(
    R: np.ndarray, t: np.ndarray, focal: float, x_in: np.ndarray, X_in: np.ndarray, max_error: float
) -> list[Violation]:
    """What is wrong with the inliers of an estimate (principal-point-centred pixels ``x_in``,
    points ``X_in``): behind the camera or beyond ``max_error``, or too few or collinear."""
    found = []
    e = _exact_scale(X_in, t)
    with np.errstate(all="ignore"):
        Xc = np.ldexp(X_in, -e) @ R.T + np.ldexp(t, -e)
        error = np.linalg.norm(focal * Xc[:, :2] / Xc[:, 2:3] - x_in, axis=1)
    # Rounding of the native normalisation: relative to the coordinates' magnitude.
    tolerance = max_error * (1 + 1e-6) + 1e-9 * np.abs(x_in).max(initial=1.0)
    if not (np.all(Xc[:, 2] > 0) and np.all(error <= tolerance)):
        found.append(
            Violation(
                "inlier_violation",
                {
                    "what": "depth/error",
                    "min_depth": float(Xc[:, 2].min(initial=math.inf)),
                    "max_error": float(error.max(initial=0)),
                    "threshold": max_error,
                },
            )
        )
    distinct = np.unique(X_in, axis=0)
    scaled = np.ldexp(distinct, -_exact_scale(distinct))
    centred = scaled - scaled.mean(axis=0)
    spread = np.linalg.svd(centred, compute_uv=False)
    if len(distinct) < 4 or not spread[1] > COLLINEAR_SPREAD * spread[0]:
        found.append(
            Violation(
                "degenerate_model",
                {
                    "distinct_points": len(distinct),
                    "spread": [float(v) for v in spread],
                    "focal": focal,
                    "num_inliers": len(X_in),
                },
            )
        )
    return found


def estimate_violations(
    R: np.ndarray,
    t: np.ndarray,
    focal: float,
    inlier_mask: np.ndarray,
    num_inliers: int,
    *,
    points2D: np.ndarray,
    points3D: np.ndarray,
    principal_point: Sequence[float],
    max_error: float,
    options: RansacOptions,
) -> list[Violation]:
    """What is wrong with the estimate ``(R, t, focal, inlier_mask, num_inliers)`` of the problem
    ``points2D``, ``points3D`` (cam_from_world, pixels); an empty list for a valid one."""
    R, t, mask = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), np.asarray(inlier_mask)
    x = np.asarray(points2D, dtype=np.float64) - np.asarray(principal_point, dtype=np.float64)
    X = np.asarray(points3D, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or mask.shape != (len(X),) or mask.dtype != bool:
        return [
            Violation(
                "bad_shape",
                {"R": R.shape, "t": t.shape, "mask": mask.shape, "dtype": str(mask.dtype), "points": len(X)},
            )
        ]
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(focal)):
        return [Violation("nan_output", {"R": R.tolist(), "t": t.tolist(), "focal": focal})]
    found = []
    if not (focal > 0 and options.min_focal <= focal <= options.max_focal):
        found.append(Violation("bad_focal", {"focal": focal, "bounds": [options.min_focal, options.max_focal]}))
    defect = float(rotation_defect(R))
    if not defect <= ROTATION_TOLERANCE:
        found.append(Violation("bad_rotation", {"defect": defect}))
    if int(mask.sum()) != num_inliers or num_inliers < options.min_num_inliers:
        found.append(
            Violation(
                "inlier_violation",
                {
                    "what": "count",
                    "num_inliers": num_inliers,
                    "mask_sum": int(mask.sum()),
                    "min_num_inliers": options.min_num_inliers,
                },
            )
        )
        return found
    return found + _inlier_set_violations(R, t, focal, x[mask], X[mask], max_error)


def assert_valid_estimate(
    estimate: PoseFocalEstimate, points2D: np.ndarray, points3D: np.ndarray, max_error: float, options: RansacOptions
) -> None:
    """Fails, listing the violations, unless ``estimate`` (of :func:`~p35p_sfm.estimate_pose_focal`) is valid."""
    pose = estimate.cam_from_world
    violations = estimate_violations(
        pose.rotation.matrix(),
        np.asarray(pose.translation),
        estimate.focal_length,
        estimate.inlier_mask,
        estimate.num_inliers,
        points2D=points2D,
        points3D=points3D,
        principal_point=estimate.principal_point,
        max_error=max_error,
        options=options,
    )
    assert not violations, violations
