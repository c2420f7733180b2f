"""P3.5P on planes seen nearly head-on: accuracy by tilt, and the unobservable case."""

from __future__ import annotations

import numpy as np
import pytest

from p35p_sfm import P35PStatus, estimate_pose_focal, p35p_status, solve_p35p, solve_p35p_batch
from p35p_sfm.testing.problems import make_pose_focal_problem, make_tilted_plane_problems

RUNS = 4000


def best_focal_errors(problems, solutions) -> np.ndarray:
    """Per problem, the smallest relative focal error over its solutions (inf when none)."""
    delta = np.full(len(problems.focal), np.inf)
    index = solutions.problem_index
    np.minimum.at(delta, index, np.abs(solutions.focal - problems.focal[index]) / problems.focal[index])
    return delta


# (tilt bucket in degrees, least share of problems whose best focal is within 1e-8).
# Measured on these seeds (docs/benchmarks.md, 2026-12-18): 1-2° 99.9 %, from 2° 100 %.
BUCKETS = [((1, 2), 0.995), ((2, 5), 0.999), ((5, 10), 0.999), ((10, 20), 0.999), ((20, 40), 0.999), ((40, 60), 0.999)]


@pytest.mark.parametrize(("tilt", "least_success"), BUCKETS, ids=[f"{lo}-{hi}deg" for (lo, hi), _ in BUCKETS])
def test_tilted_plane_accuracy(tilt: tuple[float, float], least_success: float) -> None:
    problems = make_tilted_plane_problems(np.random.default_rng(15 + tilt[0]), RUNS, tilt)
    solutions = solve_p35p_batch(problems.points2D, problems.points3D)
    delta = best_focal_errors(problems, solutions)
    success = np.mean(delta < 1e-8)
    print(f"tilt {tilt}: success {success:.2%}, {len(solutions.focal) / RUNS:.3f} filtered solutions")
    assert success >= least_success
    assert np.all(np.isfinite(solutions.focal)) and np.all(solutions.focal > 0)


def test_tilt_generator_makes_the_asked_tilt() -> None:
    problems = make_tilted_plane_problems(np.random.default_rng(1), 200, (10.0, 20.0))
    # The plane's normal in the camera frame, against the optical axis.
    X_cam = np.einsum("nij,nkj->nki", problems.R, problems.points3D) + problems.t[:, None, :]
    normal = np.cross(X_cam[:, 1] - X_cam[:, 0], X_cam[:, 2] - X_cam[:, 0])
    tilt = np.degrees(np.arccos(np.abs(normal[:, 2]) / np.linalg.norm(normal, axis=1)))
    assert np.all((tilt >= 10.0 - 1e-6) & (tilt <= 20.0 + 1e-6))
    with pytest.raises(ValueError, match="tilt_deg"):
        make_tilted_plane_problems(np.random.default_rng(1), 1, (5.0, 95.0))


def test_head_on_plane_reports_unobservable_focal() -> None:
    problems = make_tilted_plane_problems(np.random.default_rng(2), 50, (0.0, 0.0))
    for x, X in zip(problems.points2D, problems.points3D):
        assert p35p_status(x, X) == P35PStatus.focal_unobservable
        assert solve_p35p(x, X, filter=False) == []


def test_tilted_plane_is_observable() -> None:
    problems = make_tilted_plane_problems(np.random.default_rng(3), 50, (5.0, 60.0))
    for x, X, focal in zip(problems.points2D, problems.points3D, problems.focal):
        assert p35p_status(x, X) == P35PStatus.ok
        solutions = solve_p35p(x, X)
        assert min(abs(s.focal - focal) / focal for s in solutions) < 1e-8


def test_estimator_gives_no_model_for_a_head_on_plane() -> None:
    problem = make_pose_focal_problem(np.random.default_rng(4), 200, scene="planar", tilt_deg=(0.0, 0.0))
    assert estimate_pose_focal(problem.points2D, problem.points3D, problem.principal_point) is None
    tilted = make_pose_focal_problem(np.random.default_rng(4), 200, scene="planar", tilt_deg=(30.0, 40.0))
    estimate = estimate_pose_focal(tilted.points2D, tilted.points3D, tilted.principal_point)
    assert estimate is not None
    assert abs(estimate.focal_length - tilted.focal) / tilted.focal < 1e-6
