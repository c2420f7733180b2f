"""Property tests of the solver and estimator API: any input gives ValueError or valid output.

"Valid" means finite everything, R orthonormal with det +1, focal > 0, and (for the
estimator) inliers that really are inliers. Examples are derandomised so every run
sees the same inputs; hypothesis prints the falsifying example on failure.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from p35p_sfm import RansacOptions, estimate_pose_focal, solve_p35p, solve_p35p_batch
from p35p_sfm.testing.checks import assert_valid_estimate
from p35p_sfm.testing.problems import make_minimal_problems, make_pose_focal_problem

SETTINGS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    # A deeper search on demand: P35P_PROPERTY_EXAMPLES=5000 pytest tests/test_geometry_properties.py
    max_examples=int(os.environ.get("P35P_PROPERTY_EXAMPLES", "60")),
    suppress_health_check=[HealthCheck.too_slow],
)
# Garbage input often makes RANSAC run to max_iterations; keep that bounded.
FAST_RANSAC = dict(max_iterations=300, min_iterations=20)

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
FINITE = st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False)
DTYPES = st.sampled_from(
    [np.float64, np.float32, np.float16, np.int64, np.int32, np.uint8, np.bool_, np.complex128, ">f8"]
)


def arrays_like(shape: tuple[int, ...]) -> st.SearchStrategy:
    """Arrays of the right shape (half the draws) or another one, any dtype or layout, lists."""
    shapes = st.one_of(st.just(shape), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6))
    elements = st.one_of(FINITE, ANY_FLOAT)
    float_arrays = shapes.flatmap(lambda s: hnp.arrays(np.float64, s, elements=elements))
    other_dtypes = st.tuples(DTYPES, shapes).flatmap(lambda ds: hnp.arrays(ds[0], ds[1]))
    transposed = shapes.flatmap(lambda s: hnp.arrays(np.float64, s[::-1], elements=elements)).map(lambda a: a.T)
    return st.one_of(
        float_arrays,
        float_arrays,
        other_dtypes,
        transposed,  # non-contiguous
        float_arrays.map(lambda a: a.tolist()),
        st.lists(st.lists(ANY_FLOAT, max_size=4), max_size=5),  # ragged
        st.sampled_from([None, "abc", {}, 3.0]),
    )


PRINCIPAL_POINTS = st.one_of(
    st.just((0.0, 0.0)),
    st.tuples(FINITE, FINITE),
    st.lists(ANY_FLOAT, min_size=0, max_size=3),
)


def call(fn, *args, **kwargs):
    """fn(...) or None when it raises ValueError (the documented rejection); ComplexWarning is noise."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Casting complex values to real")
        try:
            return fn(*args, **kwargs)
        except ValueError as error:
            assert str(error), "ValueError without a message"
            event("ValueError")
            return None


def assert_valid_camera(R: np.ndarray, t: np.ndarray, focal: float) -> None:
    assert R.shape == (3, 3) and t.shape == (3,)
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(t)), (R, t)
    assert math.isfinite(focal) and focal > 0, focal
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) > 0


def reprojection(R: np.ndarray, t: np.ndarray, focal: float, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections (N, 2) without principal point, and depths (N,)."""
    Xc = X @ R.T + t
    return focal * Xc[:, :2] / Xc[:, 2:3], Xc[:, 2]


# --- minimal solver -------------------------------------------------------------------


@SETTINGS
@given(
    points2D=arrays_like((4, 2)),
    points3D=arrays_like((4, 3)),
    principal_point=PRINCIPAL_POINTS,
    filter=st.booleans(),
    half=st.sampled_from(["x", "y"]),
)
def test_solve_p35p_any_input_is_rejected_or_valid(points2D, points3D, principal_point, filter, half) -> None:
    solutions = call(solve_p35p, points2D, points3D, principal_point, filter=filter, half=half)
    if solutions is not None:
        event("solutions" if solutions else "no solutions")
    for s in solutions or []:
        assert_valid_camera(s.R, s.t, s.focal)
        assert math.isfinite(s.residual) and s.residual >= 0
    assert solutions is None or len(solutions) <= 10


@SETTINGS
@given(
    points2D=st.one_of(arrays_like((3, 4, 2)), hnp.arrays(np.float64, (5, 4, 2), elements=FINITE)),
    points3D=st.one_of(arrays_like((3, 4, 3)), hnp.arrays(np.float64, (5, 4, 3), elements=FINITE)),
    filter=st.booleans(),
)
def test_solve_p35p_batch_any_input_is_rejected_or_valid(points2D, points3D, filter) -> None:
    out = call(solve_p35p_batch, points2D, points3D, filter=filter)
    if out is None:
        return
    n = np.asarray(points2D).shape[0]
    assert np.all(np.diff(out.problem_index) >= 0) and np.all((out.problem_index >= 0) & (out.problem_index < n))
    assert np.bincount(out.problem_index, minlength=n).max(initial=0) <= 10
    assert np.all(np.isfinite(out.residual)) and np.all(out.residual >= 0)
    for R, t, focal in zip(out.R, out.t, out.focal):
        assert_valid_camera(R, t, focal)


@pytest.mark.parametrize(
    "bad",
    [
        dict(half="z"),
        dict(epsilon=0.0),
        dict(epsilon=-1.0),
        dict(epsilon=math.nan),
        dict(epsilon=math.inf),
        dict(principal_point=(0.0, math.nan)),
    ],
)
def test_solve_p35p_rejects_bad_options(bad: dict) -> None:
    p = make_minimal_problems(np.random.default_rng(0), 1)
    with pytest.raises(ValueError):
        solve_p35p(p.points2D[0], p.points3D[0], **bad)
    with pytest.raises(ValueError):
        solve_p35p_batch(p.points2D, p.points3D, **bad)


def test_solve_p35p_batch_rejects_empty_and_mismatched_batches() -> None:
    p = make_minimal_problems(np.random.default_rng(0), 3)
    with pytest.raises(ValueError):
        solve_p35p_batch(np.zeros((0, 4, 2)), np.zeros((0, 4, 3)))
    with pytest.raises(ValueError):
        solve_p35p_batch(p.points2D, p.points3D[:2])


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    coplanar=st.booleans(),
    half=st.sampled_from(["x", "y"]),
    world_exponent=st.integers(-12, 12),
    image_exponent=st.integers(-6, 6),
    principal_point=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
)
def test_noise_free_solutions_reproduce_the_seven_coordinates(
    seed, coplanar, half, world_exponent, image_exponent, principal_point
) -> None:
    """Scale- and offset-invariant: with the world scaled by 10^a and the image (focal,
    principal point) by 10^b, filtered solutions reproduce the 7 used coordinates and the
    truth is found."""
    print(f"seed={seed}")
    rng = np.random.default_rng(seed)
    problems = make_minimal_problems(rng, 8, coplanar=coplanar)
    X = problems.points3D * 10.0**world_exponent
    x = problems.points2D * 10.0**image_exponent
    focal = problems.focal * 10.0**image_exponent
    principal_point = np.array(principal_point) * 10.0**image_exponent
    used = [0, 1, 2, 3, 4, 5, 6] if half == "x" else [0, 1, 2, 3, 4, 5, 7]
    found = 0
    for k in range(len(x)):
        scale = np.abs(x[k]).mean()
        for s in solve_p35p(x[k] + principal_point, X[k], principal_point, half=half):
            assert_valid_camera(s.R, s.t, s.focal)
            projected, depth = reprojection(s.R, s.t, s.focal, X[k])
            error = np.abs(projected - x[k]).reshape(8)[used].max()
            assert error < 1e-6 * scale, f"problem {k}: used-coordinate error {error:.3g} px"
            assert np.all(depth > 0)
        unfiltered = solve_p35p(x[k] + principal_point, X[k], principal_point, half=half, filter=False)
        for s in unfiltered:
            assert_valid_camera(s.R, s.t, s.focal)
        found += any(abs(s.focal / focal[k] - 1) < 1e-6 for s in unfiltered)
    # Single misses happen (about 2 in 10^4 problems, near-degenerate draws).
    assert found >= len(x) - 1


@pytest.mark.parametrize("half", ["x", "y"])
def test_degenerate_minimal_problems_give_no_solutions(half: str) -> None:
    rng = np.random.default_rng(5)
    x = rng.uniform(-500, 500, size=(4, 2))
    direction = rng.normal(size=3)
    collinear = np.array([1.0, 2.0, 3.0]) + np.outer([0.0, 1.0, 2.5, -4.0], direction)
    identical = np.tile([1.0, 2.0, 3.0], (4, 1))
    for X in (collinear, identical):
        assert solve_p35p(x, X, half=half) == []
        assert solve_p35p(x, X, half=half, filter=False) == []
    assert solve_p35p(np.zeros((4, 2)), rng.normal(size=(4, 3)), half=half) == []


# --- robust estimator -----------------------------------------------------------------


@st.composite
def ransac_options(draw) -> RansacOptions:
    lo = draw(st.sampled_from([0.0, 1e-3, 10.0, 500.0]))
    hi = draw(st.sampled_from([math.inf, 1e4, 2e3, 1e9]))
    return RansacOptions(
        **FAST_RANSAC,
        min_num_inliers=draw(st.integers(4, 12)),
        seed=draw(st.integers(0, 2**64 - 1)),
        local_optimization=draw(st.booleans()),
        final_refinement=draw(st.booleans()),
        min_focal=lo,
        max_focal=hi,
        focal_prior=draw(st.sampled_from([0.0, 1.0, 1500.0, 1e8])),
    )


@SETTINGS
@given(
    n=st.integers(0, 40),
    extra=st.sampled_from([0, 0, 0, 1, -1]),
    values2D=st.sampled_from(["any", "finite", "image"]),
    values3D=st.sampled_from(["any", "finite", "unit"]),
    data=st.data(),
    principal_point=PRINCIPAL_POINTS,
    max_error=st.sampled_from([4.0, 0.5, 1e3]),
    options=ransac_options(),
)
def test_estimate_pose_focal_any_input_is_rejected_or_valid(
    n, extra, values2D, values3D, data, principal_point, max_error, options
) -> None:
    elements = {
        "any": st.one_of(FINITE, ANY_FLOAT),
        "finite": FINITE,
        "image": st.floats(0, 2000),
        "unit": st.floats(-1, 1),
    }
    points2D = data.draw(hnp.arrays(np.float64, (n, 2), elements=elements[values2D]), "points2D")
    points3D = data.draw(hnp.arrays(np.float64, (max(n + extra, 0), 3), elements=elements[values3D]), "points3D")
    estimate = call(estimate_pose_focal, points2D, points3D, principal_point, max_error=max_error, options=options)
    event("estimate" if estimate is not None else "no estimate or ValueError")
    if estimate is not None:
        assert_valid_estimate(estimate, points2D, points3D, max_error, options)


@SETTINGS
@given(points2D=arrays_like((6, 2)), points3D=arrays_like((6, 3)))
def test_estimate_pose_focal_any_array_is_rejected_or_valid(points2D, points3D) -> None:
    options = RansacOptions(**FAST_RANSAC, min_num_inliers=4)
    estimate = call(estimate_pose_focal, points2D, points3D, (0.0, 0.0), options=options)
    if estimate is not None:
        assert_valid_estimate(estimate, points2D, points3D, 4.0, options)


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_estimate_pose_focal_needs_four_points(n: int) -> None:
    with pytest.raises(ValueError, match="at least 4"):
        estimate_pose_focal(np.zeros((n, 2)), np.zeros((n, 3)), (0.0, 0.0))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["points2D", "points3D"])
def test_estimate_pose_focal_rejects_non_finite(value: float, where: str) -> None:
    p = make_pose_focal_problem(np.random.default_rng(1), 50)
    arrays = {"points2D": p.points2D.copy(), "points3D": p.points3D.copy()}
    arrays[where][17, 1] = value
    with pytest.raises(ValueError, match="non-finite"):
        estimate_pose_focal(arrays["points2D"], arrays["points3D"], p.principal_point)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(4, 200),
    case=st.sampled_from(["collinear", "identical", "identical-pairs-on-a-line"]),
    offset_exponent=st.integers(-6, 12),
)
def test_estimate_pose_focal_collinear_or_identical_points_give_none(seed, n, case, offset_exponent) -> None:
    """Collinear or identical world points leave the pose unobservable: no estimate."""
    print(f"seed={seed}")
    rng = np.random.default_rng(seed)
    origin = rng.normal(size=3) * 10.0**offset_exponent
    s = rng.uniform(-1, 1, size=n)
    if case == "identical":
        s[:] = 0.0
    elif case == "identical-pairs-on-a-line":
        s[1::2] = s[::2][: n // 2]
    X = origin + np.outer(s, rng.normal(size=3))
    x = rng.uniform(0, 1000, size=(n, 2))
    # The image of a line is a line: also try image points consistent with one.
    x_line = np.outer(s, [300.0, 100.0]) + 500.0
    for points2D in (x, x_line):
        options = RansacOptions(**FAST_RANSAC, min_num_inliers=4)
        assert call(estimate_pose_focal, points2D, X, (500.0, 500.0), options=options) is None


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(6, 120), distinct=st.sampled_from([1, 2, 3]))
def test_estimate_pose_focal_fewer_than_four_distinct_points_give_none(seed, n, distinct) -> None:
    """Matches that are copies of 1-3 correspondences of a real camera (e.g. duplicated
    tracks) fit a whole family of cameras: 3 points fix 6 of the 7 unknowns. No estimate."""
    print(f"seed={seed}")
    p = make_pose_focal_problem(np.random.default_rng(seed), n, noise_px=0.5)
    pick = np.arange(n) % distinct
    options = RansacOptions(**FAST_RANSAC)
    assert call(estimate_pose_focal, p.points2D[pick], p.points3D[pick], p.principal_point, options=options) is None


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(20, 150), noise=st.sampled_from([0.0, 0.5]))
def test_estimate_pose_focal_all_points_behind_the_camera(seed, n, noise) -> None:
    """Mirroring a general scene through the camera centre keeps the projections but puts
    every point behind: no proper camera explains the scene. A different camera may fit a
    handful of points by chance (a valid estimate), never most of them."""
    print(f"seed={seed}")
    p = make_pose_focal_problem(np.random.default_rng(seed), n, noise_px=noise)
    centre = -p.R.T @ p.t
    behind = 2 * centre - p.points3D
    # Projections through the mirrored points: x - c = f * (R X' + t)_xy / (R X' + t)_z.
    Xc = behind @ p.R.T + p.t
    assert np.all(Xc[:, 2] < 0)
    options = RansacOptions(**FAST_RANSAC)
    estimate = call(estimate_pose_focal, p.points2D, behind, p.principal_point, options=options)
    event("estimate" if estimate is not None else "no estimate")
    if estimate is not None:
        assert_valid_estimate(estimate, p.points2D, behind, 4.0, options)
        assert estimate.num_inliers < n // 2


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(4, 300),
    scene=st.sampled_from(["general", "planar", "near-planar"]),
    outlier_ratio=st.sampled_from([0.0, 0.3, 0.7]),
    world_exponent=st.integers(-9, 9),
    options=ransac_options(),
)
def test_estimate_pose_focal_on_random_problems_is_valid(
    seed, n, scene, outlier_ratio, world_exponent, options
) -> None:
    print(f"seed={seed}")
    p = make_pose_focal_problem(np.random.default_rng(seed), n, scene=scene, outlier_ratio=outlier_ratio, noise_px=1.0)
    X = p.points3D * 10.0**world_exponent
    estimate = call(estimate_pose_focal, p.points2D, X, p.principal_point, max_error=4.0, options=options)
    event("estimate" if estimate is not None else "no estimate")
    if estimate is not None:
        assert_valid_estimate(estimate, p.points2D, X, 4.0, options)


@pytest.mark.parametrize(
    "bad",
    [
        dict(min_focal=2000.0, max_focal=1000.0),
        dict(min_focal=1000.0, max_focal=1000.0),
        dict(min_focal=-1.0),
        dict(min_focal=math.nan),
        dict(max_focal=math.nan),
        dict(confidence=1.0),
        dict(min_iterations=100, max_iterations=10),
        dict(min_num_inliers=3),
        dict(filter_epsilon=0.0),
        dict(focal_prior=math.inf),
        dict(focal_prior_sigma=0.0),
        dict(seed=-1),
    ],
)
def test_ransac_options_reject_invalid_values(bad: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):  # the message names the bad option
        RansacOptions(**bad)


@pytest.mark.parametrize("max_error", [0.0, -1.0, math.nan, math.inf])
def test_estimate_pose_focal_rejects_bad_threshold(max_error: float) -> None:
    p = make_pose_focal_problem(np.random.default_rng(2), 30)
    with pytest.raises(ValueError, match="max_error"):
        estimate_pose_focal(p.points2D, p.points3D, p.principal_point, max_error=max_error)
