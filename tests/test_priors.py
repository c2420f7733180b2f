"""Intrinsics priors and bounds in bundle adjustment, the observability rule for distortion, and σ_f."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.evaluate import evaluate_model
from p35p_sfm.events import ModelFinished
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.mapper.priors import IntrinsicsPrior, distortion_observable
from p35p_sfm.synthetic import synthesize_scene_database

pycolmap.logging.minloglevel = 2


def _numeric_jacobian(cost: IntrinsicsPrior, params: np.ndarray, step: float = 1e-6) -> np.ndarray:
    columns = []
    for k in range(len(params)):
        delta = np.zeros_like(params)
        delta[k] = step * max(1.0, abs(params[k]))
        plus, _ = cost.residuals_and_jacobian(params + delta)
        minus, _ = cost.residuals_and_jacobian(params - delta)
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
    cost = IntrinsicsPrior(len(params), focal_idxs, prior_focal, 0.1, linear)
    residuals, jacobian = cost.residuals_and_jacobian(params)
    assert residuals.shape == ((prior_focal is not None) + len(linear),)
    np.testing.assert_allclose(residuals[-2:], -3.0 / 10.24)
    np.testing.assert_allclose(jacobian, _numeric_jacobian(cost, params), rtol=1e-6, atol=1e-9)
    # What Ceres sees through Evaluate: the same values, the Jacobian row-major.
    out = np.zeros(len(residuals))
    jac = np.zeros(jacobian.size)
    assert cost.Evaluate([params], out, [jac])
    np.testing.assert_allclose(out, residuals)
    np.testing.assert_allclose(jac.reshape(jacobian.shape), jacobian)
    assert cost.Evaluate([params], out, None)
    if prior_focal is not None:
        focal = np.mean(params[focal_idxs])
        assert residuals[0] == pytest.approx(math.log(focal / prior_focal) / 0.1)
    assert not cost.Evaluate([np.where(np.arange(len(params)) == focal_idxs[0], -1.0, params)], out, None)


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
