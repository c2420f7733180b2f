"""Focal lengths committed on evidence: no planar initial pair for two unknown focal lengths while
another pair is left; a focal registered wrong is re-estimated and reset once the model has grown."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.geometry import relative_focal_sigma
from p35p_sfm.mapper import MapperConfig, MappingSession, run_mapper
from p35p_sfm.mapper.bundle import refine_globally
from p35p_sfm.mapper.initial_pair import InitOutcome, find_initial_pair, initialize_model, pair_fixes_focals
from p35p_sfm.mapper.registration import revisit_focals
from p35p_sfm.synthetic import synthesize_scene_database

pycolmap.logging.minloglevel = 2


def _session(database: Path, config: MapperConfig) -> MappingSession:
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
    session = MappingSession(cache, config)
    session.begin_model(pycolmap.Reconstruction())
    return session


@pytest.fixture(scope="module")
def planar_and_general(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, set[str]]:
    """One database: a planar lattice seen by 6 images (more points: the mapper's first choice)
    and a general scene seen by 6 other images; returns it and the planar images' names."""
    folder = tmp_path_factory.mktemp("planar_and_general")
    planar_db, general_db, merged = folder / "planar.db", folder / "general.db", folder / "merged.db"
    planar = synthesize_scene_database(planar_db, num_images=6, num_points3D=700, planar=True, seed=3)
    synthesize_scene_database(general_db, num_images=6, num_points3D=350, seed=5)
    with pycolmap.Database.open(general_db) as db:
        for image in db.read_all_images():
            image.name = "general_" + image.name
            db.update_image(image)
    with pycolmap.Database.open(planar_db) as first, pycolmap.Database.open(general_db) as second:
        with pycolmap.Database.open(merged) as target:
            pycolmap.Database.merge(first, second, target)
    return merged, {planar.images[i].name for i in planar.images}


def _image_ids(session: MappingSession, names: set[str]) -> set[int]:
    return {i for i, image in session.reconstruction.images.items() if image.name in names}


def test_a_planar_pair_is_not_chosen_to_calibrate_two_unknown_focals(planar_and_general) -> None:
    database, planar_names = planar_and_general
    session = _session(database, MapperConfig())
    planar_ids = _image_ids(session, planar_names)
    assert len(planar_ids) == 6 and len(session.reconstruction.images) == 12
    # The mapper's own first choice is a planar pair (the test is about something).
    stock = _session(database, MapperConfig())
    (first1, first2), _ = stock.mapper.find_initial_image_pair(stock.mapper_options, -1, -1)
    stock.end_model(discard=True)
    assert {first1, first2} <= planar_ids
    assert not pair_fixes_focals(session, first1, first2)

    image_id1, image_id2, _ = find_initial_pair(session)
    assert not {image_id1, image_id2} & planar_ids
    assert pair_fixes_focals(session, image_id1, image_id2)
    session.end_model(discard=True)
    # With the check off (as before it existed), the model starts on the plane.
    unchecked = _session(database, MapperConfig(init_max_homography_ratio=100.0))
    assert set(find_initial_pair(unchecked)[:2]) <= planar_ids
    unchecked.end_model(discard=True)


def test_a_planar_pair_is_the_last_resort(planar_and_general, tmp_path: Path) -> None:
    """With only planar pairs, one of them still starts the model."""
    planar_db = tmp_path / "planar.db"
    synthesize_scene_database(planar_db, num_images=5, num_points3D=500, planar=True, seed=3)
    session = _session(planar_db, MapperConfig(init_num_relaxations=1))
    found = find_initial_pair(session)
    assert found is not None
    assert not pair_fixes_focals(session, found[0], found[1])
    session.end_model(discard=True)


def test_a_pair_that_keeps_fewer_points_than_its_inliers_is_passed_over(tmp_path: Path) -> None:
    """The pair is found on its two-view inliers; its points are those at ``init_min_tri_angle``
    or more. Fewer points than the inliers asked for: thin structure, the next pair is tried,
    and the relaxed requirements still start a model."""
    database = tmp_path / "scene.db"
    synthesize_scene_database(database, num_images=6, num_points3D=350, seed=5)
    # The synthetic pairs see their points at wide angles: at 70° some of the first pair's
    # 350 inliers fall under the angle (294 points kept), none of them at the default 16°.
    strict = MapperConfig(init_min_tri_angle=70.0, init_min_num_inliers=300, init_num_relaxations=0)
    session = _session(database, strict)
    assert initialize_model(session) is InitOutcome.PAIR_FAILED
    assert 0 < session.reconstruction.num_points3D() < 300
    session.end_model(discard=True)
    session = _session(database, dataclasses.replace(strict, init_min_num_inliers=250))
    assert initialize_model(session) is InitOutcome.INITIALIZED
    session.end_model(discard=True)
    models = run_mapper(database, None, dataclasses.replace(strict, init_num_relaxations=1))
    assert len(models) == 1 and models[0].num_reg_images() == 6


def test_relative_focal_sigma_grows_for_a_narrow_far_view() -> None:
    """Same points, same pixel noise: a distant long-focal view pins its focal far less than a close wide one."""
    rng = np.random.default_rng(0)
    points3D = rng.uniform(-1, 1, size=(300, 3))
    sigmas = []
    for distance, focal in ((4.0, 1000.0), (40.0, 10000.0)):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.0, 0.0, distance]))
        cam = points3D + pose.translation
        points2D = focal * cam[:, :2] / cam[:, 2:3] + rng.normal(0, 0.5, size=(300, 2))
        sigmas.append(relative_focal_sigma(points2D, points3D, pose, focal))
    assert 0 < sigmas[0] < 0.01
    assert sigmas[1] > 5 * sigmas[0]
    assert math.isinf(relative_focal_sigma(np.zeros((3, 2)), np.ones((3, 3)), pose, 1000.0))


@pytest.fixture(scope="module")
def mapped_scene(tmp_path_factory: pytest.TempPathFactory):
    database = tmp_path_factory.mktemp("revisit") / "scene.db"
    truth = synthesize_scene_database(
        database, num_images=8, focal_factors=[1.0, 2.0, 0.7, 1.5, 0.8, 1.2, 2.5, 0.9], seed=11
    )
    config = MapperConfig(focal_revisit=False)
    models = run_mapper(database, None, config)
    return database, truth, models[0], config


def test_a_focal_registered_wrong_is_reset_once_the_model_has_grown(mapped_scene) -> None:
    database, truth, mapped, config = mapped_scene
    model = pycolmap.Reconstruction(mapped)
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
    session = MappingSession(cache, dataclasses.replace(config, focal_revisit=True))
    session.begin_model(model)
    # One image as a weak early registration would leave it: focal 25 % too long, its pose fitted
    # to that focal by the calibrated estimator.
    image_id = sorted(model.reg_image_ids())[3]
    image = model.images[image_id]
    camera = model.cameras[image.camera_id]
    true_focal = truth.cameras[truth.images[image_id].camera_id].focal_length
    camera.params = np.array([1.25 * true_focal, camera.width / 2, camera.height / 2, 0.0])
    observed = [(p.xy, model.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    points2D = np.array([o[0] for o in observed])
    points3D = np.array([o[1] for o in observed])
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = refinement.refine_extra_params = False
    answer = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, estimation, refinement)
    model.frames[image.frame_id].set_cam_from_world(image.camera_id, answer["cam_from_world"])
    session.focal_sigma_ratio = {i: 0.001 for i in model.reg_image_ids()}
    session.focal_sigma_ratio[image_id] = 0.2  # registered weak

    reset = revisit_focals(session)
    assert reset == [image_id]
    assert camera.focal_length == pytest.approx(true_focal, rel=0.02)
    assert session.focal_sigma_ratio[image_id] <= config.focal_weak_sigma_ratio  # released: no longer held
    refine_globally(session)
    assert model.cameras[image.camera_id].focal_length == pytest.approx(true_focal, rel=0.01)
    session.end_model()


def test_revisiting_a_right_model_changes_nothing(mapped_scene) -> None:
    database, truth, mapped, config = mapped_scene
    model = pycolmap.Reconstruction(mapped)
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
    session = MappingSession(cache, config)
    session.begin_model(model)
    session.focal_sigma_ratio = {i: 0.2 for i in model.reg_image_ids()}
    before = {i: model.cameras[model.images[i].camera_id].focal_length for i in model.reg_image_ids()}
    assert revisit_focals(session) == []
    assert before == {i: model.cameras[model.images[i].camera_id].focal_length for i in model.reg_image_ids()}
    session.end_model()


def test_an_image_is_re_estimated_again_only_on_new_evidence(mapped_scene, monkeypatch: pytest.MonkeyPatch) -> None:
    database, truth, mapped, config = mapped_scene
    from p35p_sfm.mapper import registration

    estimated: list[int] = []
    estimate = registration.estimate_pose_focal

    def counting(*args, **kwargs):
        estimated.append(len(args[0]))
        return estimate(*args, **kwargs)

    monkeypatch.setattr(registration, "estimate_pose_focal", counting)
    for ratio, repeats in ((1.1, 0), (1.0, 8)):
        model = pycolmap.Reconstruction(mapped)
        with pycolmap.Database.open(database) as db:
            cache = pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions())
        session = MappingSession(cache, dataclasses.replace(config, focal_revisit_evidence_ratio=ratio))
        session.begin_model(model)
        session.focal_sigma_ratio = {i: 0.2 for i in model.reg_image_ids()}
        estimated.clear()
        revisit_focals(session)
        assert len(estimated) == 8  # first time: every image
        # The same model again: no new evidence, so nothing is re-estimated (ratio 1: all again).
        revisit_focals(session)
        assert len(estimated) == 8 + repeats
        # One image's evidence grown by 10 % (as if new images saw its points): it alone again.
        image_id = sorted(model.reg_image_ids())[2]
        session.focal_evidence[image_id] = int(session.focal_evidence[image_id] / 1.1) - 1
        revisit_focals(session)
        assert len(estimated) == 8 + 2 * repeats + (1 if ratio > 1 else 0)
        session.end_model()
