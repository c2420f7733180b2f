"""The P3.5P solver through the Python API, on the paper's synthetic problems (Sec. 5.2)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from p35p_sfm import solve_p35p, solve_p35p_batch
from p35p_sfm.testing.problems import make_minimal_problems

RUNS = 4000


def best_focal_errors(problems, solutions) -> np.ndarray:
    """Per problem, the smallest relative focal error over its solutions (inf when none)."""
    delta = np.full(len(problems.focal), np.inf)
    rel = np.abs(solutions.focal - problems.focal[solutions.problem_index]) / problems.focal[solutions.problem_index]
    np.minimum.at(delta, solutions.problem_index, rel)
    return delta


def reprojection(R, t, focal, X):
    Xc = X @ R.T + t
    return focal * Xc[:, :2] / Xc[:, 2:3]


@pytest.mark.parametrize("coplanar", [False, True], ids=["general", "coplanar"])
@pytest.mark.parametrize("half", ["x", "y"])
def test_noise_free_accuracy_and_solution_counts(coplanar: bool, half: str) -> None:
    rng = np.random.default_rng(20150607 + coplanar)
    problems = make_minimal_problems(rng, RUNS, coplanar=coplanar)
    unfiltered = solve_p35p_batch(problems.points2D, problems.points3D, filter=False, half=half)
    filtered = solve_p35p_batch(problems.points2D, problems.points3D, half=half)

    success = np.mean(best_focal_errors(problems, filtered) < 1e-8)
    mean_unfiltered = len(unfiltered.focal) / RUNS
    mean_filtered = len(filtered.focal) / RUNS
    print(
        f"coplanar={coplanar} half={half}: success {success:.2%}, "
        f"solutions {mean_unfiltered:.3f} unfiltered / {mean_filtered:.3f} filtered"
    )
    assert success >= 0.995
    assert mean_unfiltered <= 10
    assert mean_filtered <= 1.3
    assert np.bincount(unfiltered.problem_index, minlength=RUNS).max() <= 10
    for out in (filtered, unfiltered):
        assert np.all(np.isfinite(out.R)) and np.all(np.isfinite(out.t)) and np.all(out.focal > 0)


@pytest.mark.parametrize("coplanar", [False, True], ids=["general", "coplanar"])
def test_outlier_coordinate_is_filtered(coplanar: bool) -> None:
    rng = np.random.default_rng(7 + coplanar)
    problems = make_minimal_problems(rng, RUNS, coplanar=coplanar)
    corrupted = problems.points2D.copy()
    which = rng.integers(0, 8, size=RUNS)
    corrupted.reshape(RUNS, 8)[np.arange(RUNS), which] += 100.0
    filtered = solve_p35p_batch(corrupted, problems.points3D)
    mean_filtered = len(filtered.focal) / RUNS
    print(f"coplanar={coplanar}: {mean_filtered:.3f} solutions with one coordinate off by 100 px")
    assert mean_filtered <= 0.2


def test_solutions_reproduce_the_seven_coordinates() -> None:
    rng = np.random.default_rng(3)
    problems = make_minimal_problems(rng, 300)
    for half, used in (("x", [0, 1, 2, 3, 4, 5, 6]), ("y", [0, 1, 2, 3, 4, 5, 7])):
        for k in range(300):
            for s in solve_p35p(problems.points2D[k], problems.points3D[k], half=half, filter=False):
                x = reprojection(s.R, s.t, s.focal, problems.points3D[k]).reshape(8)
                assert np.max(np.abs(x[used] - problems.points2D[k].reshape(8)[used])) < 1e-6
                assert np.allclose(s.R @ s.R.T, np.eye(3), atol=1e-9)


def test_single_solve_matches_truth_with_principal_point_and_pose_type() -> None:
    rng = np.random.default_rng(11)
    p = make_minimal_problems(rng, 1)
    pp = (960.0, 540.0)
    solutions = solve_p35p(p.points2D[0] + pp, p.points3D[0], pp)
    best = min(solutions, key=lambda s: abs(s.focal - p.focal[0]))
    assert abs(best.focal - p.focal[0]) / p.focal[0] < 1e-8
    assert np.allclose(best.R, p.R[0], atol=1e-6)
    pose = best.cam_from_world
    assert isinstance(pose, pycolmap.Rigid3d)
    assert np.allclose(pose.rotation.matrix(), best.R)
    assert np.allclose(pose.translation, best.t)
    assert abs(best.residual) < 1e-6


def test_degenerate_world_plane_solved_via_auxiliary_rotation() -> None:
    """The paper's own degenerate case (Sec. 4.4): all world points share one z.

    A camera of the form of Eq. 19 then fits the quadruple constraints, so rank(D) = 2 and
    the solver must rotate the world before solving. The views are tilted 20–60° from the
    plane's normal (a fronto-parallel view of a plane does not determine the focal at all).
    """
    rng = np.random.default_rng(5)
    hits, runs = 0, 300
    for _ in range(runs):
        X = np.column_stack([rng.uniform(-2, 2, (4, 2)), np.full(4, 1.5)])
        tilt, azimuth, roll = np.radians(rng.uniform(20, 60)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        axis = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        z = -axis  # optical axis points at the plane
        x_dir = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.999 else np.array([1.0, 0, 0])
        x_dir /= np.linalg.norm(x_dir)
        y_dir = np.cross(z, x_dir)
        c, s = np.cos(roll), np.sin(roll)
        R = np.stack([c * x_dir + s * y_dir, -s * x_dir + c * y_dir, z])
        t = -R @ (X.mean(axis=0) + 6.0 * axis)
        focal = rng.uniform(200, 2000)
        Xc = X @ R.T + t
        x = focal * Xc[:, :2] / Xc[:, 2:3]
        sols = solve_p35p(x, X)
        hits += any(abs(s.focal - focal) / focal < 1e-6 and np.allclose(s.R, R, atol=1e-5) for s in sols)
    assert hits >= 0.99 * runs


@pytest.mark.parametrize(
    "points3D",
    [
        np.array([[0, 0, 5], [1, 1, 6], [2, 2, 7], [3, 3, 8]], float),  # collinear
        np.array([[0, 0, 5], [0, 0, 5], [1, 0, 6], [0, 1, 7]], float),  # repeated point
        np.zeros((4, 3)),  # all identical
    ],
    ids=["collinear", "repeated", "identical"],
)
def test_degenerate_points_give_no_nan(points3D: np.ndarray) -> None:
    x = 500 * points3D[:, :2] / np.maximum(points3D[:, 2:3], 1)
    for filt in (True, False):
        for s in solve_p35p(x, points3D, filter=filt):
            assert np.all(np.isfinite(s.R)) and np.all(np.isfinite(s.t)) and np.isfinite(s.focal)


@pytest.mark.parametrize(
    "points2D, points3D, message",
    [
        (np.zeros((3, 2)), np.zeros((4, 3)), "points2D must have shape"),
        (np.zeros((4, 2)), np.zeros((4, 2)), "points3D must have shape"),
        (np.full((4, 2), np.nan), np.ones((4, 3)), "non-finite"),
        (np.ones((4, 2)), np.array([[np.inf, 0, 0]] * 4), "non-finite"),
        ([["a", "b"]] * 4, np.ones((4, 3)), "numeric"),
    ],
)
def test_bad_input_raises_value_error(points2D, points3D, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        solve_p35p(points2D, points3D)


def test_batch_bad_input() -> None:
    with pytest.raises(ValueError, match="N = 0"):
        solve_p35p_batch(np.zeros((0, 4, 2)), np.zeros((0, 4, 3)))
    with pytest.raises(ValueError, match="different numbers"):
        solve_p35p_batch(np.zeros((2, 4, 2)), np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match="half"):
        solve_p35p(np.zeros((4, 2)), np.ones((4, 3)), half="z")
    with pytest.raises(ValueError, match="epsilon"):
        solve_p35p(np.zeros((4, 2)), np.ones((4, 3)), epsilon=-1)


def test_float32_and_lists_are_converted() -> None:
    p = make_minimal_problems(np.random.default_rng(2), 1)
    a = solve_p35p(p.points2D[0].astype(np.float32).tolist(), p.points3D[0].tolist())
    assert a and min(abs(s.focal - p.focal[0]) / p.focal[0] for s in a) < 1e-3
