"""Joining models (mapper.merge): a split strip joined into one, unrelated models left apart, and
two halves of one model cut apart given back whole."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.evaluate import evaluate_model
from p35p_sfm.events import ModelsJoined
from p35p_sfm.io import json_text
from p35p_sfm.mapper import MapperConfig, join_models, run_mapper
from p35p_sfm.mapper.merge import estimate_model_alignment, find_model_correspondences
from p35p_sfm.pipeline import ReconstructionSummary, RegistrationLog
from p35p_sfm.synthetic import synthesize_scene_database, synthesize_strip_database

pycolmap.logging.minloglevel = 2

CONFIG = MapperConfig(extract_colors=False)
NUM_IMAGES = 40


def _cache(database: Path, config: MapperConfig = CONFIG) -> pycolmap.DatabaseCache:
    with pycolmap.Database.open(database) as db:
        return pycolmap.DatabaseCache.create(db, pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches))


def _map(database: Path, config: MapperConfig = CONFIG) -> tuple[list[pycolmap.Reconstruction], list[ModelsJoined]]:
    joins: list[ModelsJoined] = []
    models = run_mapper(database, None, config, [lambda e: joins.append(e) if isinstance(e, ModelsJoined) else None])
    return models, joins


@pytest.fixture(scope="module")
def unsplit(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pycolmap.Reconstruction]:
    database = tmp_path_factory.mktemp("unsplit") / "database.db"
    return database, synthesize_strip_database(database, num_images=NUM_IMAGES, seed=0)


def test_split_strip_is_joined_as_accurate_as_unsplit(tmp_path: Path, unsplit) -> None:
    database = tmp_path / "database.db"
    truth = synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, seed=0)
    # Without joining the weak cut splits the strip.
    apart, _ = _map(database, MapperConfig(extract_colors=False, join_models=False))
    assert len(apart) == 2 and sum(m.num_reg_images() for m in apart) == NUM_IMAGES

    models, joins = _map(database)
    assert [m.num_reg_images() for m in models] == [NUM_IMAGES]
    assert len(joins) == 1 and joins[0].report["joined"] and joins[0].reconstruction is models[0]
    report = joins[0].report
    assert report["num_inliers"] >= CONFIG.join_min_inliers and report["num_image_pairs"] >= 1
    assert report["sim3_residual"] < 0.05
    assert report["joint_reprojection_error"] <= 1.1 * max(report["reprojection_errors"])

    joined = evaluate_model(models[0], truth).summary()
    whole_models, _ = _map(unsplit[0])
    assert [m.num_reg_images() for m in whole_models] == [NUM_IMAGES]
    whole = evaluate_model(whole_models[0], unsplit[1]).summary()
    for key in ("rotation_error_deg_median", "center_error_median"):
        assert joined[key] <= 1.1 * whole[key], (key, joined[key], whole[key])


def test_models_without_verified_matches_stay_apart(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    synthesize_scene_database(database, num_images=12, num_groups=2, seed=3)
    models, joins = _map(database)
    assert sorted(m.num_reg_images() for m in models) == [6, 6]
    assert joins == []  # nothing links them: no attempt
    result = join_models(models[0], models[1], _cache(database), CONFIG)
    assert result.model is None and not result.report.joined
    assert result.report.num_image_pairs == 0 and result.report.num_correspondences == 0


def test_models_whose_sim3_does_not_hold_stay_apart(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    synthesize_scene_database(database, num_images=12, num_groups=2, seed=3)
    # Verified matches between the groups that are wrong: random keypoints paired.
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(database) as db:
        for image_id1, image_id2 in ((1, 7), (2, 8), (3, 9)):
            n = min(db.read_keypoints(image_id1).shape[0], db.read_keypoints(image_id2).shape[0])
            matches = np.stack([rng.permutation(n)[:60], rng.permutation(n)[:60]], axis=1).astype(np.uint32)
            db.write_matches(image_id1, image_id2, matches)
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            geometry.inlier_matches = matches
            db.write_two_view_geometry(image_id1, image_id2, geometry)
    models, joins = _map(database)
    assert sorted(m.num_reg_images() for m in models) == [6, 6]
    assert len(joins) == 1 and joins[0].reconstruction is None
    report = joins[0].report
    assert not report["joined"] and report["num_correspondences"] > 0
    # A few chance inliers among the wrong matches, too few or too small a share of them.
    assert "Sim(3)" in report["reason"], report["reason"]


def _part(model: pycolmap.Reconstruction, keep: set[int]) -> pycolmap.Reconstruction:
    part = pycolmap.Reconstruction(model)
    for image_id in model.reg_image_ids():
        if image_id not in keep:
            part.deregister_frame(model.images[image_id].frame_id)
    return part


@pytest.mark.parametrize("shared", [0, 2])
def test_halves_of_one_model_join_back_whole(unsplit, shared: int) -> None:
    database, truth = unsplit
    (whole,), _ = _map(database)
    order = sorted(whole.reg_image_ids(), key=lambda i: whole.images[i].projection_center()[0])
    half = len(order) // 2
    model_a = _part(whole, set(order[: half + shared]))
    model_b = _part(whole, set(order[half:]))
    # The second half in a frame and scale of its own.
    model_b.transform(pycolmap.Sim3d(3.0, pycolmap.Rotation3d(np.array([0.3, -0.2, 0.9])), np.array([5.0, -1.0, 2.0])))

    correspondences = find_model_correspondences(model_a, model_b, _cache(database).correspondence_graph)
    assert correspondences.num_shared_images == shared
    alignment = estimate_model_alignment(correspondences)
    a_from_b, inliers = alignment.a_from_b, alignment.inliers
    # Wrong matches give a distinct point pair each, a true point pair is found by many image
    # pairs once: many outliers among the distinct pairs.
    assert inliers.sum() > 50 and a_from_b.scale == pytest.approx(1 / 3, rel=0.01)
    # Cross matches one half triangulated and the other did not: seen, where the Sim(3) puts them.
    assert len(correspondences.observations) > 20 and alignment.observation_inliers.mean() > 0.8

    result = join_models(model_a, model_b, _cache(database), CONFIG)
    assert result.report.joined, result.report.reason
    joined = result.model
    assert joined.num_reg_images() == NUM_IMAGES
    # The whole model again: the same poses (in A's frame, which is the whole's) ...
    against_whole = evaluate_model(joined, whole).summary()
    extent = np.ptp([whole.images[i].projection_center() for i in order], axis=0).max()
    assert against_whole["rotation_error_deg_max"] < 0.2
    assert against_whole["center_error_max"] < 0.01 * extent
    # ... and the same accuracy.
    before, after = evaluate_model(whole, truth).summary(), evaluate_model(joined, truth).summary()
    for key in ("rotation_error_deg_median", "center_error_median", "focal_error_median"):
        assert after[key] <= 1.1 * before[key] + 1e-3, (key, after[key], before[key])


def _halves_sharing_a_weak_image(
    database: Path,
) -> tuple[pycolmap.Reconstruction, pycolmap.Reconstruction, pycolmap.Reconstruction, int]:
    """The whole model of the strip, its halves A and B sharing 4 images, and one of them
    (``weak``) of which A saw half the points: B sees it better."""
    (whole,), _ = _map(database)
    order = sorted(whole.reg_image_ids(), key=lambda i: whole.images[i].projection_center()[0])
    half = len(order) // 2
    model_a = _part(whole, set(order[: half + 4]))
    model_b = _part(whole, set(order[half:]))
    weak = order[half + 1]
    observed = [k for k, point in enumerate(model_a.images[weak].points2D) if point.has_point3D()]
    for k in observed[: len(observed) // 2]:
        model_a.delete_observation(weak, k)
    return whole, model_a, model_b, weak


@pytest.mark.parametrize("adjust", ["all", "seam"])
def test_an_image_in_both_keeps_its_better_supported_focal_and_the_gap_is_reported(unsplit, adjust: str) -> None:
    database, _ = unsplit
    whole, model_a, model_b, weak = _halves_sharing_a_weak_image(database)
    # A also got its focal 10 % too long.
    camera_id = model_a.images[weak].camera_id
    focal = whole.cameras[camera_id].focal_length
    model_a.cameras[camera_id].focal_length = 1.1 * focal

    result = join_models(model_a, model_b, _cache(database), CONFIG, adjust=adjust)
    assert result.report.joined, result.report.reason
    (entry,) = result.report.focal_disagreements
    assert entry["image"] == whole.images[weak].name and entry["kept_from"] == "b"
    assert entry["focal_kept"] == pytest.approx(focal) and entry["relative"] == pytest.approx(0.1)
    joined = result.model
    assert joined.cameras[camera_id].focal_length == pytest.approx(focal, rel=0.01)
    # Only the seam adjusted or all of it: the whole model again.
    against_whole = evaluate_model(joined, whole).summary()
    assert joined.num_reg_images() == NUM_IMAGES
    assert against_whole["rotation_error_deg_max"] < 0.2
    assert against_whole["focal_error_max"] < 0.01


def test_join_attempts_go_into_the_summary(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, seed=0)
    log = RegistrationLog()
    models = run_mapper(database, None, CONFIG, [log])
    summary = ReconstructionSummary(image_dir="", output_dir="", num_images=NUM_IMAGES, joined=log.joins)
    (joined,) = json.loads(json_text(summary.to_json()))["joined"]
    assert joined["models"] == [0, 1] and joined["joined"] and joined["num_registered"] == NUM_IMAGES
    assert joined["num_inliers"] >= CONFIG.join_min_inliers and joined["sim3_residual"] < 0.05
    # The joined model's σ_f replace those of the two models.
    assert set(log.focal_sigma) == {models[0].images[i].name for i in models[0].reg_image_ids()}


def test_a_continued_model_with_held_frames_stays_first_and_in_place(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, seed=0)
    apart, _ = _map(database, MapperConfig(extract_colors=False, join_models=False))
    existing = min(apart, key=lambda m: m.num_reg_images())  # either half: it cannot grow across the cut
    joins: list[ModelsJoined] = []
    models = run_mapper(
        database,
        None,
        CONFIG,
        [lambda e: joins.append(e) if isinstance(e, ModelsJoined) else None],
        existing_model=existing,
        fix_existing_frames=True,
    )
    assert [m.num_reg_images() for m in models] == [NUM_IMAGES]
    assert len(joins) == 1 and joins[0].model_indices == (0, 1)
    for image_id in existing.reg_image_ids():
        held, now = existing.images[image_id].cam_from_world(), models[0].images[image_id].cam_from_world()
        assert np.allclose(held.matrix(), now.matrix(), atol=1e-9)


def test_weakest_link_is_joined_through_2d3d_correspondences(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    # 15 matches across the cut (the fewest a pair keeps): 4 of its 6 3D-3D correspondences fit,
    # too few alone; the cross matches triangulated on one side only make up the rest.
    synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, cut_matches=15, seed=2)
    models, joins = _map(database)
    assert [m.num_reg_images() for m in models] == [NUM_IMAGES]
    (join,) = joins
    report = join.report
    assert report["joined"], report["reason"]
    assert report["num_inliers"] < CONFIG.join_min_inliers <= report["num_inliers"] + report["num_2d3d_inliers"]


def _cut_pair(truth: pycolmap.Reconstruction, left: int) -> tuple[int, int]:
    """The image ids at places ``left`` and ``left + 1`` along the strip."""
    order = sorted(truth.images, key=lambda i: truth.images[i].projection_center()[0])
    return order[left], order[left + 1]


def test_strip_linked_by_wrong_matches_stays_apart(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    truth = synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, seed=0)
    image_id1, image_id2 = sorted(_cut_pair(truth, NUM_IMAGES // 2 - 1))
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(database) as db:
        geometry = db.read_two_view_geometry(image_id1, image_id2)
        n = min(db.read_keypoints(image_id1).shape[0], db.read_keypoints(image_id2).shape[0])
        geometry.inlier_matches = np.stack([rng.permutation(n)[:40], rng.permutation(n)[:40]], axis=1).astype(np.uint32)
        db.update_two_view_geometry(image_id1, image_id2, geometry)
    models, joins = _map(database)
    assert sorted(m.num_reg_images() for m in models) == [NUM_IMAGES // 2] * 2
    (join,) = joins
    report = join.report
    assert not report["joined"] and "Sim(3)" in report["reason"], report["reason"]
    assert report["num_2d3d_correspondences"] > 0 and report["num_2d3d_inliers"] <= 1


def _bridged_strip(database: Path, keep: int = 22) -> str:
    """A split strip (cut after 20 images, pairs up to two places across it matched) whose 21st
    image matches each side only through ``keep`` of its keypoints: too few to register into
    either part, enough for both together. Its name."""
    truth = synthesize_strip_database(database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, cut_span=2, seed=0)
    order = sorted(truth.images, key=lambda i: truth.images[i].projection_center()[0])
    bridge, left = order[NUM_IMAGES // 2], set(order[: NUM_IMAGES // 2])
    with pycolmap.Database.open(database) as db:
        pairs = {}
        for pair_id, geometry in zip(*db.read_two_view_geometries()):
            ids = pycolmap.pair_id_to_image_pair(pair_id)
            if bridge in ids:
                other = ids[1] if ids[0] == bridge else ids[0]
                pairs[other] = (ids, geometry, geometry.inlier_matches[:, ids.index(bridge)])
        kept_left = pairs[order[NUM_IMAGES // 2 - 1]][2][:keep]
        right = pairs[order[NUM_IMAGES // 2 + 1]][2]
        kept_right = right[~np.isin(right, kept_left)][:keep]
        for other, (ids, geometry, keypoints) in pairs.items():
            geometry.inlier_matches = geometry.inlier_matches[
                np.isin(keypoints, kept_left if other in left else kept_right)
            ]
            db.update_two_view_geometry(*ids, geometry)
    return truth.images[bridge].name


def test_images_no_model_held_are_retried_against_the_joined_model(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    bridge = _bridged_strip(database)
    log = RegistrationLog()
    models = run_mapper(database, None, CONFIG, [log])
    assert [m.num_reg_images() for m in models] == [NUM_IMAGES]
    assert len(log.joins) == 1 and log.joins[0]["num_registered"] == NUM_IMAGES - 1
    summary = ReconstructionSummary(image_dir="", output_dir="", num_images=NUM_IMAGES, retried=log.retried)
    (retried,) = json.loads(json_text(summary.to_json()))["retried"]
    assert retried == {"model": log.joins[0]["models"][0], "tried": [bridge], "registered": [bridge]}
    assert bridge in log.by_name and bridge in log.focal_sigma


def test_link_without_three_3d3d_correspondences_is_joined_by_registering_an_image(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    # 10 matches across the cut (pairs of 8 kept): one 3D-3D correspondence, too few to sample a
    # Sim(3) from; the image next to the cut registers into the other half by its 2D-3D ones.
    config = MapperConfig(extract_colors=False, min_num_matches=8)
    synthesize_strip_database(
        database, num_images=NUM_IMAGES, cut=NUM_IMAGES // 2, cut_matches=10, min_num_matches=8, seed=1
    )
    models, joins = _map(database, config)
    assert [m.num_reg_images() for m in models] == [NUM_IMAGES]
    (join,) = joins
    report = join.report
    assert report["joined"], report["reason"]
    assert report["num_correspondences"] < 3 and report["num_2d3d_inliers"] >= config.join_min_inliers


def test_an_image_posed_from_b_among_a_points_is_posed_again_from_them(unsplit) -> None:
    """A shared image B sees better takes B's pose, but its observations are A's points: where
    B's pose of it is off (here turned by 143°: a wrong registration in B; over a long overlap,
    the Sim(3)'s misfit), it is posed again from those points before the seam's adjustment,
    keeps its observations, and the join holds. Before, it kept none and the join was refused."""
    database, _ = unsplit
    whole, model_a, model_b, wrong = _halves_sharing_a_weak_image(database)
    frame_id = model_b.images[wrong].frame_id
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 2.5, 0.0])), np.zeros(3))
    model_b.frames[frame_id].rig_from_world = turn * model_b.frames[frame_id].rig_from_world

    result = join_models(model_a, model_b, _cache(database), CONFIG, adjust="seam")
    assert result.report.joined, result.report.reason
    joined = result.model
    assert joined.num_reg_images() == NUM_IMAGES
    assert joined.images[wrong].num_points3D >= 0.9 * model_a.images[wrong].num_points3D
    against_whole = evaluate_model(joined, whole).summary()
    assert against_whole["rotation_error_deg_max"] < 0.2
