"""The shared estimate checks (p35p_sfm.testing.checks) catch what they must, and only that."""

from __future__ import annotations

import numpy as np
import pytest

from p35p_sfm import RansacOptions
from p35p_sfm.testing.checks import estimate_violations
from p35p_sfm.testing.problems import make_pose_focal_problem

OPTIONS = RansacOptions(min_num_inliers=6, min_focal=10.0, max_focal=1e5)


def truth_as_estimate(scale: float = 1.0) -> tuple[dict, dict]:
    """The true camera of a noise-free problem as an estimate (all points inliers); world scaled by ``scale``."""
    p = make_pose_focal_problem(np.random.default_rng(3), 30)
    estimate = dict(R=p.R, t=p.t * scale, focal=p.focal, inlier_mask=np.ones(30, bool), num_inliers=30)
    problem = dict(
        points2D=p.points2D,
        points3D=p.points3D * scale,
        principal_point=p.principal_point,
        max_error=1.0,
        options=OPTIONS,
    )
    return estimate, problem


def kinds(estimate: dict, problem: dict) -> list[str]:
    return [v.kind for v in estimate_violations(**estimate, **problem)]


@pytest.mark.parametrize("scale", [1.0, 1e-300, 3.5e306])  # the last overflows in R X + t unless scaled
def test_the_true_camera_is_valid_at_any_scale(scale: float) -> None:
    assert kinds(*truth_as_estimate(scale)) == []


@pytest.mark.parametrize(
    "change, kind",
    [
        (dict(inlier_mask=np.ones(29, bool)), "bad_shape"),
        (dict(inlier_mask=np.ones(30, np.uint8)), "bad_shape"),
        (dict(focal=np.nan), "nan_output"),
        (dict(focal=5.0), "bad_focal"),
        (dict(R=np.diag([1.0, 1.0, -1.0])), "bad_rotation"),
        (dict(num_inliers=29), "inlier_violation"),
        (dict(focal=1.01e5), "bad_focal"),
    ],
)
def test_a_broken_estimate_is_caught(change: dict, kind: str) -> None:
    estimate, problem = truth_as_estimate()
    assert kind in kinds({**estimate, **change}, problem)


def test_an_outlier_counted_as_inlier_is_caught() -> None:
    estimate, problem = truth_as_estimate()
    problem["points2D"] = problem["points2D"].copy()
    problem["points2D"][7] += 5.0
    assert kinds(estimate, problem) == ["inlier_violation"]


def test_too_few_distinct_inliers_are_caught() -> None:
    estimate, problem = truth_as_estimate()
    problem["points3D"] = problem["points3D"][np.arange(30) % 3]
    problem["points2D"] = problem["points2D"][np.arange(30) % 3]
    assert kinds(estimate, problem) == ["degenerate_model"]
