"""The LO-RANSAC pose + focal estimator through the Python API, on synthetic scenes."""

from __future__ import annotations

import inspect
from dataclasses import fields

import numpy as np
import pycolmap
import pytest

from p35p_sfm import RansacOptions, _core, camera_from_estimate, estimate_pose_focal, focal_bounds_from_field_of_view
from p35p_sfm.geometry import rotation_angle_deg
from p35p_sfm.testing.checks import assert_valid_estimate
from p35p_sfm.testing.problems import PoseFocalProblem, make_pose_focal_problem

TRIALS = 60


def succeeded(estimate, problem: PoseFocalProblem) -> bool:
    """Focal within 1 % and rotation within 0.5°: what counts as a success here."""
    return (
        estimate is not None
        and abs(estimate.focal_length - problem.focal) / problem.focal < 0.01
        and rotation_angle_deg(estimate.cam_from_world.rotation.matrix(), problem.R) < 0.5
    )


def oracle_succeeded(problem: PoseFocalProblem) -> bool:
    """What the data allow: pycolmap's refinement from the true camera on the true inliers."""
    width, height = (int(2 * c) for c in problem.principal_point)
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", problem.focal, width, height)
    options = pycolmap.AbsolutePoseRefinementOptions()
    options.refine_focal_length = True
    result = pycolmap.refine_absolute_pose(
        pycolmap.Rigid3d(pycolmap.Rotation3d(problem.R), problem.t),
        problem.points2D,
        problem.points3D,
        problem.is_inlier,
        camera,
        options,
    )
    return (
        result is not None
        and abs(camera.mean_focal_length() - problem.focal) / problem.focal < 0.01
        and rotation_angle_deg(result["cam_from_world"].rotation.matrix(), problem.R) < 0.5
    )


@pytest.mark.parametrize("scene", ["general", "planar", "near-planar"])
@pytest.mark.parametrize("num_points", [50, 200])
@pytest.mark.parametrize("outliers, noise", [(0.0, 0.0), (0.3, 1.0), (0.5, 1.0), (0.6, 0.5)])
def test_accuracy_and_inlier_mask(scene: str, num_points: int, outliers: float, noise: float) -> None:
    rng = np.random.default_rng([num_points, int(100 * outliers), int(10 * noise), len(scene)])
    ours = oracle = 0
    precision, recall = [], []
    for k in range(TRIALS):
        problem = make_pose_focal_problem(rng, num_points, outlier_ratio=outliers, noise_px=noise, scene=scene)
        estimate = estimate_pose_focal(
            problem.points2D, problem.points3D, problem.principal_point, options=RansacOptions(seed=k)
        )
        ours += succeeded(estimate, problem)
        oracle += oracle_succeeded(problem)
        if estimate is not None:
            found = estimate.inlier_mask
            assert found.dtype == bool and found.shape == (num_points,)
            assert estimate.num_inliers == found.sum()
            true_positive = np.sum(found & problem.is_inlier)
            precision.append(true_positive / max(found.sum(), 1))
            recall.append(true_positive / problem.is_inlier.sum())
    print(
        f"{scene} N={num_points} outliers={outliers} σ={noise}: ours {ours}/{TRIALS}, oracle {oracle}/{TRIALS}, "
        f"precision {np.mean(precision):.3f}, recall {np.mean(recall):.3f}"
    )
    if scene == "general" or num_points == 200 or noise == 0:
        assert ours >= 0.99 * TRIALS
    # Few noisy points on a plane do not always pin the focal to 1 %, for anyone: there
    # the bar is the refinement from the truth.
    assert ours >= oracle - 0.03 * TRIALS
    assert np.mean(precision) >= 0.95 and np.mean(recall) >= 0.95


@pytest.mark.parametrize("tilt_deg", [(15.0, 40.0), (0.0, 40.0)])
def test_triangulated_plane_at_half_outliers_follows_the_oracle(tilt_deg: tuple[float, float]) -> None:
    """A facade's triangulated points (3D error 1e-3 of the extent, 1 px, 50 % outliers): true
    inliers fall beyond max_error, and the final refinement must still use them. With the
    refinement on the max_error inliers only (refinement_error_factor = 1, the estimator
    before 2026-12-18) ours was 52/200 against the oracle's 91/200 at 15°–40° and 54/200
    against 72/200 at 0°–40°."""
    trials, max_error = 200, 4.0
    rng = np.random.default_rng([15, int(tilt_deg[0])])
    ours = oracle = 0
    for k in range(trials):
        problem = make_pose_focal_problem(
            rng, 100, outlier_ratio=0.5, noise_px=1.0, scene="triangulated-planar", plane_noise=1e-3, tilt_deg=tilt_deg
        )
        options = RansacOptions(seed=k)
        estimate = estimate_pose_focal(
            problem.points2D, problem.points3D, problem.principal_point, max_error=max_error, options=options
        )
        if estimate is not None:
            # The inlier mask keeps its meaning: every inlier within max_error.
            assert_valid_estimate(estimate, problem.points2D, problem.points3D, max_error, options)
        ours += succeeded(estimate, problem)
        oracle += oracle_succeeded(problem)
    print(f"triangulated plane, tilt {tilt_deg}: ours {ours}/{trials}, oracle {oracle}/{trials}")
    assert ours >= oracle - 0.03 * trials


def _narrow_view(seed: int, noise_px: float) -> tuple[np.ndarray, np.ndarray]:
    """48 matches of a distant view (focal 17 000 px at 3072 × 2048, a field of 10°), 40 true
    ones with ``noise_px`` of noise and 8 wrong: a narrow crop of a photo resampled to full
    size, as fountain-far's distant views in a thin database (docs/log/foreign-databases.md)."""
    rng = np.random.default_rng(seed)
    width, height, focal = 3072, 2048, 17000.0
    pixels = rng.uniform([0, 0], [width, height], size=(48, 2))
    depth = 10.0 + rng.uniform(-1.0, 1.0, size=48)
    points3D = np.column_stack(
        [(pixels[:, 0] - width / 2) / focal * depth, (pixels[:, 1] - height / 2) / focal * depth, depth]
    )
    points2D = pixels + rng.normal(scale=noise_px, size=pixels.shape)
    points2D[rng.choice(48, 8, replace=False)] = rng.uniform([0, 0], [width, height], size=(8, 2))
    return points2D, points3D


def test_local_optimisation_is_not_gated_on_the_acceptance_threshold() -> None:
    # At 4 px of noise and an 8 px threshold the true pose has ~35 of the 40 true matches
    # within it, but a 4-point sample of a 10° field is ill-conditioned: its model counts
    # fewer. With the local optimisation run only once a sample reached min_num_inliers (30),
    # 23 of these 40 views found a pose; with a best model short of it optimised when the
    # search ends, 39.
    trials, found = 40, 0
    for seed in range(trials):
        points2D, points3D = _narrow_view(seed, noise_px=4.0)
        options = RansacOptions(min_num_inliers=30, seed=seed, min_focal=307.2, max_focal=30720.0)
        estimate = estimate_pose_focal(points2D, points3D, (1536.0, 1024.0), max_error=8.0, options=options)
        found += estimate is not None and estimate.num_inliers >= 30
    assert found >= 32, f"{found} of {trials} narrow views found a pose with 30 inliers"


def test_seed_makes_runs_reproducible() -> None:
    problem = make_pose_focal_problem(np.random.default_rng(1), 150, outlier_ratio=0.5, noise_px=1.0)
    runs = [
        estimate_pose_focal(problem.points2D, problem.points3D, problem.principal_point, options=RansacOptions(seed=s))
        for s in (3, 3, 4)
    ]
    assert runs[0].focal_length == runs[1].focal_length
    assert np.array_equal(runs[0].inlier_mask, runs[1].inlier_mask)
    assert runs[0].num_iterations == runs[1].num_iterations
    assert np.allclose(runs[0].cam_from_world.matrix(), runs[1].cam_from_world.matrix(), rtol=0, atol=0)
    assert abs(runs[2].focal_length - runs[0].focal_length) / runs[0].focal_length < 0.01


def test_result_types_and_camera_helper() -> None:
    problem = make_pose_focal_problem(np.random.default_rng(2), 100, outlier_ratio=0.2, noise_px=0.5)
    estimate = estimate_pose_focal(problem.points2D, problem.points3D, problem.principal_point)
    assert isinstance(estimate.cam_from_world, pycolmap.Rigid3d)
    assert estimate.num_iterations >= 1 and estimate.num_hypotheses >= 1
    camera = camera_from_estimate(estimate, 1920, 1080)
    assert isinstance(camera, pycolmap.Camera) and camera.model.name == "SIMPLE_RADIAL"
    assert camera.mean_focal_length() == pytest.approx(estimate.focal_length)
    assert (camera.principal_point_x, camera.principal_point_y) == problem.principal_point
    pinhole = camera_from_estimate(estimate, 1920, 1080, model="SIMPLE_PINHOLE")
    xyz = problem.points3D[problem.is_inlier]
    projected = pinhole.img_from_cam(
        (xyz @ estimate.cam_from_world.rotation.matrix().T) + estimate.cam_from_world.translation
    )
    assert np.median(np.linalg.norm(projected - problem.points2D[problem.is_inlier], axis=1)) < 1.5
    with pytest.raises(ValueError, match="model"):
        camera_from_estimate(estimate, 1920, 1080, model="OPENCV")


def test_focal_bounds_reject_and_prior() -> None:
    problem = make_pose_focal_problem(np.random.default_rng(3), 100, noise_px=0.5)
    lo, hi = problem.focal * 1.5, problem.focal * 3
    # Bounds that exclude the truth: no model, or one inside the bounds, never the truth.
    bounded = estimate_pose_focal(
        problem.points2D, problem.points3D, problem.principal_point, options=RansacOptions(min_focal=lo, max_focal=hi)
    )
    assert bounded is None or lo <= bounded.focal_length <= hi
    fov_lo, fov_hi = focal_bounds_from_field_of_view(1920, 30, 90)
    assert fov_lo < problem.focal < fov_hi
    est = estimate_pose_focal(
        problem.points2D,
        problem.points3D,
        problem.principal_point,
        options=RansacOptions(min_focal=fov_lo, max_focal=fov_hi, focal_prior=problem.focal, focal_prior_sigma=0.01),
    )
    assert abs(est.focal_length - problem.focal) / problem.focal < 0.005


@pytest.mark.parametrize(
    "points2D, points3D, message",
    [
        (np.zeros((3, 2)), np.zeros((3, 3)), "at least 4"),
        (np.zeros((10, 3)), np.zeros((10, 3)), "points2D must have shape"),
        (np.zeros((10, 2)), np.zeros((9, 3)), "differ in length"),
        (np.full((10, 2), np.nan), np.ones((10, 3)), "non-finite"),
        (np.ones((10, 2)), np.full((10, 3), np.inf), "non-finite"),
    ],
)
def test_malformed_input_raises(points2D, points3D, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        estimate_pose_focal(points2D, points3D, (960, 540))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(min_focal=2000, max_focal=1000),
        dict(confidence=1.5),
        dict(min_num_inliers=2),
        dict(focal_prior=-1),
        dict(refinement_error_factor=0.5),
        dict(refinement_error_factor=float("inf")),
    ],
)
def test_invalid_options_raise(kwargs) -> None:
    with pytest.raises(ValueError):
        RansacOptions(**kwargs)


def test_ransac_options_are_the_native_ones() -> None:
    """One definition: the native struct's fields (but ``max_error``, an argument of
    estimate_pose_focal) with its defaults, so that C++ and Python cannot disagree."""
    native = _core.RansacOptions()
    native_fields = {name for name in dir(native) if not name.startswith("_") and not callable(getattr(native, name))}
    python = {f.name: f.default for f in fields(RansacOptions)}
    assert set(python) == native_fields - {"max_error"}
    assert python == {name: getattr(native, name) for name in python}
    assert inspect.signature(estimate_pose_focal).parameters["max_error"].default == native.max_error


@pytest.mark.parametrize(
    "option, value",
    [("seed", -1), ("min_iterations", 2**40), ("max_iterations", float("nan")), ("confidence", "high")],
)
def test_options_the_native_struct_cannot_hold_raise_naming_them(option: str, value) -> None:
    with pytest.raises(ValueError, match=option):
        RansacOptions(**{option: value})


def test_invalid_threshold_and_principal_point() -> None:
    problem = make_pose_focal_problem(np.random.default_rng(4), 20)
    with pytest.raises(ValueError, match="max_error"):
        estimate_pose_focal(problem.points2D, problem.points3D, problem.principal_point, max_error=0)
    with pytest.raises(ValueError, match="principal_point"):
        estimate_pose_focal(problem.points2D, problem.points3D, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="principal_point"):
        estimate_pose_focal(problem.points2D, problem.points3D, (np.nan, 0.0))


def test_degenerate_scenes_give_none_not_nan() -> None:
    rng = np.random.default_rng(5)
    line = np.outer(rng.uniform(1, 5, 30), [1.0, 2.0, 3.0]) + [0, 0, 5]
    cases = {
        "identical": (np.full((30, 2), 500.0), np.tile([0.0, 0.0, 5.0], (30, 1))),
        "collinear": (rng.uniform(0, 1000, (30, 2)), line),
        "random": (rng.uniform(0, 1000, (30, 2)), rng.uniform(-1, 1, (30, 3))),
    }
    for name, (x, X) in cases.items():
        estimate = estimate_pose_focal(x, X, (500, 500))
        if estimate is not None:
            assert name == "random", f"{name} points gave a model"
            assert np.isfinite(estimate.focal_length) and np.all(np.isfinite(estimate.cam_from_world.matrix()))
    # All points behind the camera: no model with them in front.
    problem = make_pose_focal_problem(rng, 60)
    Xc = problem.points3D @ problem.R.T + problem.t
    behind = (-Xc - problem.t) @ problem.R  # mirror through the camera centre
    estimate = estimate_pose_focal(problem.points2D, behind, problem.principal_point)
    if estimate is not None:
        depth = (
            behind[estimate.inlier_mask] @ estimate.cam_from_world.rotation.matrix().T
            + estimate.cam_from_world.translation
        )
        assert np.all(depth[:, 2] > 0)
