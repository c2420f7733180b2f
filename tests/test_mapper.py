"""The incremental mapper on synthetic databases: every image of unknown focal registered by P3.5P."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.evaluate import evaluate_model
from p35p_sfm.events import BundleAdjusted, ImageRegistered, ModelFinished, PointsFiltered
from p35p_sfm.mapper import (
    MapperConfig,
    MappingSession,
    adjust_local_bundle,
    calibrate_initial_pair,
    register_image,
    run_mapper,
)
from p35p_sfm.mapper.initial_pair import essential_focal
from p35p_sfm.mapper.observations import observations, point3D_id_lookup
from p35p_sfm.synthetic import synthesize_scene_database

pycolmap.logging.minloglevel = 2

# Focal lengths from 0.5x to 3x the default guess 1.2 * max(w, h), in a shuffled order.
FOCAL_FACTORS = [1.0, 3.0, 0.5, 2.2, 0.7, 1.4, 2.7, 0.6, 1.8, 1.1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pycolmap.Reconstruction]:
    database = tmp_path_factory.mktemp("scene") / "scene.db"
    truth = synthesize_scene_database(
        database, num_images=10, focal_factors=FOCAL_FACTORS, noise_px=0.5, outlier_ratio=0.15, seed=7
    )
    return database, truth


@pytest.fixture(scope="module")
def mapped(scene) -> tuple[list[pycolmap.Reconstruction], list]:
    database, _ = scene
    events: list = []
    models = run_mapper(database, None, MapperConfig(), [events.append])
    return models, events


def test_every_image_registers_with_accurate_focal_and_rotation(scene, mapped) -> None:
    _, truth = scene
    models, _ = mapped
    assert len(models) == 1
    evaluation = evaluate_model(models[0], truth)
    print(evaluation.format_table())
    assert evaluation.num_registered == 10
    stats = evaluation.summary()
    assert stats["focal_error_median"] < 0.005
    assert stats["focal_error_max"] < 0.02
    assert stats["rotation_error_deg_max"] < 0.1
    # Principal points stay at the image centres.
    for camera in models[0].cameras.values():
        assert camera.principal_point_x == pytest.approx(camera.width / 2)
        assert camera.principal_point_y == pytest.approx(camera.height / 2)


def test_observers_hear_the_whole_story(mapped) -> None:
    models, events = mapped
    kinds = Counter(type(event).__name__ for event in events)
    registered = [e for e in events if isinstance(e, ImageRegistered)]
    assert Counter(e.estimator for e in registered) == {"initial-pair": 2, "p35p": 8}
    assert {e.image_id for e in registered} == set(models[0].reg_image_ids())
    for event in registered:
        assert event.points2D.shape == (len(event.inlier_mask), 2)
        assert event.inlier_mask.dtype == bool and event.inlier_mask.sum() >= 30
        assert event.focal_length > 0
    scopes = Counter(e.scope for e in events if isinstance(e, BundleAdjusted))
    # A local adjustment after every registration; small models grow by more than 10 % per
    # image, so a global refinement follows each one once the model outgrows the local bundle
    # (6 images: until then the local adjustment spans the whole model).
    assert scopes["local"] >= 8
    assert scopes["global"] >= 4
    assert kinds["PointsFiltered"] >= 1  # the wrong matches leave outlier observations
    assert all(e.num_filtered > 0 for e in events if isinstance(e, PointsFiltered))
    finished = [e for e in events if isinstance(e, ModelFinished)]
    assert [e.model_index for e in finished] == [0]
    assert finished[0].reconstruction is models[0]
    assert isinstance(events[-1], ModelFinished)


def test_a_scene_that_splits_gives_several_models(tmp_path: Path) -> None:
    database = tmp_path / "split.db"
    truth = synthesize_scene_database(database, num_images=10, num_groups=2, outlier_ratio=0.1, seed=2)
    models = run_mapper(database, None, MapperConfig())
    assert len(models) == 2
    names = [{m.images[i].name for i in m.reg_image_ids()} for m in models]
    assert names[0].isdisjoint(names[1])
    assert names[0] | names[1] == {image.name for image in truth.images.values()}
    for model in models:
        evaluation = evaluate_model(model, truth)
        assert evaluation.summary()["focal_error_median"] < 0.01

    only_one = run_mapper(database, None, MapperConfig(multiple_models=False))
    assert len(only_one) == 1


def test_trusted_exif_focal_uses_the_calibrated_estimator(tmp_path: Path) -> None:
    database = tmp_path / "exif.db"
    truth = synthesize_scene_database(database, num_images=6, focal_range=(0.6, 2.0), seed=4)
    with pycolmap.Database.open(database) as db:
        for camera in db.read_all_cameras():
            camera.params = truth.cameras[camera.camera_id].params
            camera.has_prior_focal_length = True
            db.update_camera(camera)
    events: list = []
    models = run_mapper(database, None, MapperConfig(exif_focal="trust"), [events.append])
    estimators = Counter(e.estimator for e in events if isinstance(e, ImageRegistered))
    assert estimators == {"initial-pair": 2, "p3p": 4}
    assert evaluate_model(models[0], truth).num_registered == 6

    for mode in ("soft", "ignore"):
        events.clear()
        models = run_mapper(database, None, MapperConfig(exif_focal=mode), [events.append])
        estimators = Counter(e.estimator for e in events if isinstance(e, ImageRegistered))
        assert estimators == {"initial-pair": 2, "p35p": 4}
        assert evaluate_model(models[0], truth).summary()["focal_error_max"] < 0.01


def test_global_adjustments_stop_early_only_while_the_model_grows(scene, monkeypatch: pytest.MonkeyPatch) -> None:
    from p35p_sfm.mapper import bundle

    database, _ = scene
    calls: list[tuple[int, float]] = []
    adjust = bundle.adjust_global_bundle

    def recording(session, **kwargs):
        calls.append((session.reconstruction.num_reg_images(), kwargs.get("function_tolerance", 0.0)))
        return adjust(session, **kwargs)

    monkeypatch.setattr(bundle, "adjust_global_bundle", recording)
    config = MapperConfig(ba_global_growth_function_tolerance=1e-4)
    models = run_mapper(database, None, config)
    assert models[0].num_reg_images() == 10
    growing = [n for n, tolerance in calls if tolerance == 1e-4]
    assert growing and min(growing) < 10  # while the model grew
    assert calls[-1] == (10, 0.0)  # the last one, once no image is left to register, converges
    assert {tolerance for _, tolerance in calls} == {0.0, 1e-4}


def test_bulk_observation_reads_equal_point_by_point_reads(mapped) -> None:
    """``mapper.observations`` pairs pycolmap's two observation accessors by position: they must
    list the same 2D points in the same order as reading the points one by one does."""
    model = mapped[0][0]
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        points2D = image.points2D
        idxs, point3D_ids, xy = observations(image)
        expected = [i for i in range(len(points2D)) if points2D[i].has_point3D()]
        assert idxs.tolist() == expected
        assert point3D_ids.tolist() == [points2D[i].point3D_id for i in expected]
        assert np.array_equal(xy, np.array([points2D[i].xy for i in expected]).reshape(-1, 2))
        lookup = point3D_id_lookup(image)
        assert lookup.tolist() == [points2D[i].point3D_id for i in range(len(points2D))]


def test_initial_pair_focal_lengths_come_from_a_third_view(scene) -> None:
    """Two views leave the focal lengths open; the search along the F-family, judged by more views, finds them."""
    database, truth = scene
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
    session = MappingSession(cache, MapperConfig())
    session.begin_model(pycolmap.Reconstruction())
    (image_id1, image_id2), _ = session.mapper.find_initial_image_pair(session.mapper_options, -1, -1)
    focal1, focal2, cam2_from_cam1 = calibrate_initial_pair(session, image_id1, image_id2)
    for image_id, focal in ((image_id1, focal1), (image_id2, focal2)):
        assert focal == pytest.approx(truth.cameras[truth.images[image_id].camera_id].focal_length, rel=0.05)
    true_relative = truth.images[image_id2].cam_from_world() * truth.images[image_id1].cam_from_world().inverse()
    angle = np.degrees((cam2_from_cam1.rotation * true_relative.rotation.inverse()).angle())
    assert angle < 1.0
    session.end_model(discard=True)


def test_essential_focal_is_exact_on_a_noise_free_pair() -> None:
    """For a known focal of image 1, the closed form gives image 2's focal; outside the range, its nearer end."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        f1, f2 = rng.uniform(300, 5000, size=2)
        rotation = pycolmap.Rotation3d(rng.normal(size=3) * 0.3).matrix()
        t = rng.normal(size=3)
        cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        # Principal-point-centred pixels: F = K2^-T [t]x R K1^-1.
        F = np.diag([1 / f2, 1 / f2, 1.0]) @ cross @ rotation @ np.diag([1 / f1, 1 / f1, 1.0])
        F *= rng.uniform(0.1, 10)  # F's scale is arbitrary
        assert essential_focal(F, f1, 100.0, 10000.0) == pytest.approx(f2, rel=1e-6)
        assert essential_focal(F, f1, 2 * f2, 3 * f2) == pytest.approx(2 * f2)
        assert essential_focal(F, f1, f2 / 3, f2 / 2) == pytest.approx(f2 / 2)


def test_register_and_adjust_an_image_into_an_existing_model(scene, mapped) -> None:
    """The steps the `register` feature reuses: a frame taken out of a model comes back in place."""
    database, truth = scene
    model = pycolmap.Reconstruction(mapped[0][0])
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
    session = MappingSession(cache, MapperConfig())
    session.begin_model(model)
    image_id = next(i for i in model.reg_image_ids() if FOCAL_FACTORS[i - 1] == 3.0)
    before = model.images[image_id].cam_from_world()
    session.observation_manager.deregister_frame(model.images[image_id].frame_id)
    assert not model.images[image_id].has_pose

    result = register_image(session, image_id)
    assert result.registered, result.reason
    assert result.estimator == "p35p"
    assert result.num_inliers >= 0.8 * result.num_correspondences
    report = adjust_local_bundle(session, image_id)
    assert report.num_adjusted > 0
    after = model.images[image_id].cam_from_world()
    angle = np.degrees((after.rotation * before.rotation.inverse()).angle())
    assert angle < 0.05
    true_focal = truth.cameras[truth.images[image_id].camera_id].focal_length
    assert model.cameras[model.images[image_id].camera_id].focal_length == pytest.approx(true_focal, rel=0.01)

    again = register_image(session, image_id)
    assert not again.registered and again.reason == "already registered"
    session.end_model()


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="exif_focal"):
        MapperConfig(exif_focal="maybe")
    with pytest.raises(ValueError, match="min_focal_ratio"):
        MapperConfig(min_focal_ratio=2.0, max_focal_ratio=1.0)
    with pytest.raises(ValueError, match="num_threads"):
        MapperConfig(num_threads=0)
    with pytest.raises(FileNotFoundError):
        run_mapper(Path("/nonexistent/database.db"), None, MapperConfig())


def test_config_is_frozen() -> None:
    config = MapperConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seed = 1  # type: ignore[misc]
    assert dataclasses.replace(config, seed=1).seed == 1 and config.seed == 0
