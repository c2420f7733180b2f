"""Intrinsics priors and bounds in bundle adjustment, the observability rule for distortion, and σ_f."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyceres
import pycolmap
import pytest

from p35p_sfm.evaluate import evaluate_model
from p35p_sfm.events import ModelFinished
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.mapper.options import bundle_adjustment_options
from p35p_sfm.mapper.priors import add_intrinsics_priors, distortion_observable, intrinsics_prior
from p35p_sfm.synthetic import synthesize_scene_database

pycolmap.logging.minloglevel = 2


def _residuals_and_jacobian(cost, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prior's residuals and Jacobian at ``params``, as Ceres evaluates them."""
    block = np.array(params, dtype=float)
    problem = pyceres.Problem()
    problem.add_residual_block(cost, None, [block])
    residuals = np.array(problem.evaluate_residuals())
    crs = problem.evaluate_jacobian()
    jacobian = np.zeros((crs.num_rows, crs.num_cols))
    for row in range(crs.num_rows):
        for k in range(crs.rows[row], crs.rows[row + 1]):
            jacobian[row, crs.cols[k]] = crs.values[k]
    return residuals, jacobian


def _numeric_jacobian(cost, params: np.ndarray, step: float = 1e-6) -> np.ndarray:
    columns = []
    for k in range(len(params)):
        delta = np.zeros_like(params)
        delta[k] = step * max(1.0, abs(params[k]))
        plus, _ = _residuals_and_jacobian(cost, params + delta)
        minus, _ = _residuals_and_jacobian(cost, params - delta)
        columns.append((plus - minus) / (2 * delta[k]))
    return np.stack(columns, axis=1)


@pytest.mark.parametrize(
    "params, focal_idxs, extra_idxs",
    [
        (np.array([1234.5, 512.0, 384.0, -0.07]), [0], [3]),  # SIMPLE_RADIAL
        (np.array([900.0, 512.0, 384.0, 0.03, -0.01]), [0], [3, 4]),  # RADIAL
        (np.array([1100.0, 1180.0, 512.0, 384.0, 0.02, -0.01, 1e-3, -2e-3]), [0, 1], [4, 5, 6, 7]),  # OPENCV
    ],
)
@pytest.mark.parametrize("prior_focal", [None, 2469.0])
def test_prior_derivatives_match_numeric_ones(params, focal_idxs, extra_idxs, prior_focal) -> None:
    # Zero-mean distortion priors and, as σ_f's problem adds, a principal point prior off its value.
    pp_idxs = [len(focal_idxs), len(focal_idxs) + 1]
    linear = [(i, 0.0, 0.05) for i in extra_idxs] + [(i, params[i] + 3.0, 10.24) for i in pp_idxs]
    cost = intrinsics_prior(params, focal_idxs, prior_focal, 0.1, linear)
    residuals, jacobian = _residuals_and_jacobian(cost, params)
    np.testing.assert_allclose(jacobian, _numeric_jacobian(cost, params), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(residuals[pp_idxs], -3.0 / 10.24)
    np.testing.assert_allclose(residuals[extra_idxs], params[extra_idxs] / 0.05)
    for idx in focal_idxs:
        expected = 0.0 if prior_focal is None else (params[idx] - prior_focal) / (0.1 * prior_focal)
        assert residuals[idx] == pytest.approx(expected, abs=1e-9)
    # Moving the block off the prior moves the residuals by the prior's information, open entries not at all.
    moved, _ = _residuals_and_jacobian(cost, params + 1.0)
    assert np.all(np.abs(moved[extra_idxs] - residuals[extra_idxs] - 1 / 0.05) < 1e-6)
    if prior_focal is None:
        assert np.all(np.abs(moved[focal_idxs]) < 1e-9)


def _map(database: Path, config: MapperConfig) -> tuple[pycolmap.Reconstruction, dict[int, float]]:
    finished: list[ModelFinished] = []
    models = run_mapper(
        database, None, config, [lambda e: finished.append(e) if isinstance(e, ModelFinished) else None]
    )
    assert models
    return models[0], finished[0].focal_sigmas


def test_distortion_is_held_until_observable(tmp_path: Path) -> None:
    database = tmp_path / "scene.db"
    synthesize_scene_database(database, num_images=6, focal_range=(0.7, 1.5), seed=3)
    held, _ = _map(database, MapperConfig(ba_distortion_min_observations=10**6, focal_uncertainty=False))
    assert all(camera.params[3] == 0.0 for camera in held.cameras.values() if held.images)
    assert not any(
        distortion_observable(held, camera_id, MapperConfig(ba_distortion_min_observations=10**6))
        for camera_id in held.cameras
    )
    free, _ = _map(database, MapperConfig(ba_distortion_min_observations=0, focal_uncertainty=False))
    registered = {free.images[i].camera_id for i in free.reg_image_ids()}
    assert any(free.cameras[c].params[3] != 0.0 for c in registered)
    # Bounds hold whatever the data say.
    for camera_id in registered:
        assert abs(free.cameras[camera_id].params[3]) <= MapperConfig().max_extra_param


def test_focal_sigma_covers_the_truth(tmp_path: Path) -> None:
    """|f − f_gt| ≤ 3 σ_f for at least 90 % of the images over several synthetic scenes."""
    inside, total, ratios = 0, 0, []
    for seed in (11, 12, 13, 14):
        database = tmp_path / f"scene{seed}.db"
        truth = synthesize_scene_database(database, num_images=8, noise_px=1.0, outlier_ratio=0.1, seed=seed)
        model, sigmas = _map(database, MapperConfig(seed=seed))
        truth_by_name = {image.name: image for image in truth.images.values()}
        for image_id in model.reg_image_ids():
            image = model.images[image_id]
            focal = model.cameras[image.camera_id].mean_focal_length()
            focal_gt = truth.cameras[truth_by_name[image.name].camera_id].mean_focal_length()
            sigma = sigmas[image.camera_id]
            assert sigma > 0
            total += 1
            inside += abs(focal - focal_gt) <= 3 * sigma
            ratios.append(abs(focal - focal_gt) / sigma)
    print(f"coverage {inside}/{total}; |f - f_gt| / σ_f median {np.median(ratios):.2f}, max {np.max(ratios):.2f}")
    assert total >= 28
    assert inside >= 0.9 * total


def test_soft_exif_focal_off_by_two_still_ends_within_target(tmp_path: Path) -> None:
    database = tmp_path / "exif.db"
    truth = synthesize_scene_database(database, num_images=8, focal_range=(0.6, 2.0), seed=5)
    with pycolmap.Database.open(database) as db:
        for camera in db.read_all_cameras():
            params = np.array(truth.cameras[camera.camera_id].params)
            params[camera.focal_length_idxs()] *= 2.0  # a wrong EXIF focal: twice the truth
            camera.params = params
            camera.has_prior_focal_length = True
            db.update_camera(camera)
    config = MapperConfig(exif_focal="soft")
    model, sigmas = _map(database, config)
    stats = evaluate_model(model, truth).summary()
    print(stats)
    assert evaluate_model(model, truth).num_registered == 8
    assert stats["focal_error_max"] <= 0.03
    assert sigmas  # the prior is part of the covariance's problem
    # Without priors the same run ends no better.
    plain, _ = _map(database, dataclasses.replace(config, ba_priors=False, focal_uncertainty=False))
    assert evaluate_model(plain, truth).num_registered == 8


def test_bundle_adjustment_problems_hold_no_python_cost_function(tmp_path: Path) -> None:
    """pycolmap's solver and covariance keep the GIL while Ceres' worker threads evaluate: a
    Python-defined residual deadlocks a multi-threaded adjustment (a 100-image model hung so)."""
    database = tmp_path / "scene.db"
    truth = synthesize_scene_database(database, num_images=5, seed=4)
    rec = pycolmap.Reconstruction(truth)
    config = MapperConfig(exif_focal="soft")
    options = pycolmap.BundleAdjustmentOptions()
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        ba_config.add_image(image_id)
    ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, ba_config, rec)
    with pycolmap.Database.open(database) as db:
        for camera in db.read_all_cameras():
            camera.has_prior_focal_length = True
            db.update_camera(camera)
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions(load_all_images=True))
    report = add_intrinsics_priors(adjuster.problem, rec, config, options, cache)
    assert report.num_focal_priors == report.num_distortion_priors == len(rec.cameras) == 5
    assert all(type(cost) is pyceres.CostFunction for cost in report.costs)  # C++, not a Python subclass


def test_focal_bounds_hold_in_the_adjustment(tmp_path: Path) -> None:
    """A focal whose data lie beyond ``max_focal_ratio`` ends on the bound, not past it, with the
    adjustment options the mapper uses (no line search after each step: the step is projected)."""
    database = tmp_path / "scene.db"
    truth = synthesize_scene_database(database, num_images=6, focal_factors=[1.0, 2.0, 0.8, 1.0, 1.5, 0.9], seed=6)
    size = max(truth.cameras[1].width, truth.cameras[1].height)
    true_focals = {c: camera.focal_length for c, camera in truth.cameras.items()}
    longest = max(true_focals, key=true_focals.get)  # 2.4 × size
    upper = 1.5 * size

    def adjust(config: MapperConfig) -> pycolmap.Reconstruction:
        rec = pycolmap.Reconstruction(truth)
        options = bundle_adjustment_options(config, "global")
        ba_config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            ba_config.add_image(image_id)
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        for camera in rec.cameras.values():  # start inside the bounds, 5 % short
            camera.params = np.array([min(0.95 * camera.focal_length, upper), *camera.params[1:]])
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, ba_config, rec)
        report = add_intrinsics_priors(adjuster.problem, rec, config, options)
        assert adjuster.solve().is_solution_usable()
        del report  # its manifolds had to outlive the solve
        return rec

    config = MapperConfig(max_focal_ratio=upper / size, num_threads=1)
    assert (
        bundle_adjustment_options(config, "global").ceres.solver_options.max_num_line_search_step_size_iterations == 0
    )
    bounded = adjust(config)
    assert all(camera.focal_length <= upper for camera in bounded.cameras.values())
    assert bounded.cameras[longest].focal_length == pytest.approx(upper, rel=1e-9)  # the data push it there
    free = adjust(dataclasses.replace(config, ba_priors=False))  # no bounds: it goes where the data say
    assert free.cameras[longest].focal_length == pytest.approx(true_focals[longest], rel=0.01)


def test_tiled_focal_sigmas_match_the_whole_models(tmp_path: Path) -> None:
    """A model cut into covisibility tiles states each focal's σ_f as its whole problem does:
    never less (a tile holds less data), and within a few per cent when the tiles are large
    against the reach of the images' links (each strip image sees its 8 nearest)."""
    from p35p_sfm.mapper.uncertainty import focal_sigmas
    from p35p_sfm.synthetic import synthesize_strip_database

    database = tmp_path / "strip.db"
    synthesize_strip_database(database, num_images=96, seed=2)
    config = MapperConfig(focal_uncertainty=False, seed=2)
    model = run_mapper(database, None, config)[0]
    assert model.num_reg_images() >= 90
    whole = focal_sigmas(model, config)
    tiled = focal_sigmas(model, dataclasses.replace(config, focal_sigma_tile_images=48, focal_sigma_tile_overlap=20))
    assert whole.keys() == tiled.keys() == {model.images[i].camera_id for i in model.reg_image_ids()}
    ratios = np.array([tiled[c] / whole[c] for c in whole])
    print(f"tiled / whole σ_f: median {np.median(ratios):.4f}, min {ratios.min():.4f}, max {ratios.max():.4f}")
    assert ratios.min() >= 0.999
    assert np.median(ratios) <= 1.02 and ratios.max() <= 1.1
    # A model too small to tile is computed whole.
    untiled = focal_sigmas(model, dataclasses.replace(config, focal_sigma_tile_images=model.num_reg_images()))
    assert untiled == pytest.approx(whole, rel=1e-6)
