"""The re-registration protocol's machinery (:mod:`p35p_sfm.testing.reregistration`), on a small rendered scene.

A full model of 8 rendered images of different focal lengths, a quarter of them taken out and
registered back by ``register`` and by pycolmap's mapper: the reduced model is a valid model
without them, they come back, the figures are finite and small, and a registration made wrong
on purpose shows in them. The benchmark itself is ``scripts/bench_register.py --protocol reregister``.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest

from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.synthetic import render_scene_images
from p35p_sfm.testing.reregistration import (
    METHODS,
    check_model,
    distinct_draws,
    draw_removed,
    measure_draw,
    reduced_model,
    reregister,
    summarize_draws,
)

pycolmap.logging.minloglevel = 2

FEATURES = FeaturesConfig(max_image_size=800, num_threads=2)
MATCHING = MatchingConfig(num_threads=2)
MAPPER = MapperConfig(num_threads=2)


@pytest.fixture(scope="module")
def protocol(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """The full model of a rendered scene and one draw (seed 0) registered back."""
    work = tmp_path_factory.mktemp("reregister")
    image_dir = work / "images"
    render_scene_images(image_dir, num_images=8, width=800, height=600, num_points3D=500, seed=0)
    database = work / "database.db"
    extract_features(image_dir, database, FEATURES)
    match_features(database, MATCHING)
    models = run_mapper(database, None, MAPPER)
    assert models and models[0].num_reg_images() == 8
    full = models[0]
    removed = draw_removed(full, 0.25, seed=0)
    draw = reregister(
        full, database, image_dir, removed, work / "draw", features=FEATURES, matching=MATCHING, mapper=MAPPER
    )
    return SimpleNamespace(full=full, removed=removed, draw=draw, rows=measure_draw(draw, full, MAPPER))


def test_draws_are_seeded_and_sized() -> None:
    model = pycolmap.Reconstruction()
    for index in range(1, 13):
        model.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(index, "SIMPLE_PINHOLE", 100, 64, 48))
        image = pycolmap.Image(name=f"{index:02d}.png", camera_id=index, image_id=index)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    first = draw_removed(model, 0.25, seed=0)
    assert len(first) == 3 and first == sorted(first)
    assert draw_removed(model, 0.25, seed=0) == first
    assert any(draw_removed(model, 0.25, seed=s) != first for s in range(1, 5))
    # Distinct draws: on 5 images one out there are only 5, and seeds that repeat are passed over.
    small = pycolmap.Reconstruction()
    for index in range(1, 6):
        small.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(index, "SIMPLE_PINHOLE", 100, 64, 48))
        small.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{index}.png", camera_id=index, image_id=index), pycolmap.Rigid3d()
        )
    draws = distinct_draws(small, 0.2, 8)
    assert len(draws) == 5 and len({tuple(names) for _, names in draws}) == 5
    assert all(draw_removed(small, 0.2, seed) == names for seed, names in draws)
    assert [seed for seed, _ in distinct_draws(model, 0.25, 3)][0] == 0
    assert len(draw_removed(model, 0.01, seed=0)) == 1
    assert len(draw_removed(model, 0.99, seed=0)) == 9  # three always stay
    with pytest.raises(ValueError, match="fraction"):
        draw_removed(model, 1.0, seed=0)


def test_the_reduced_model_is_valid_and_without_the_removed_images(protocol) -> None:
    full, removed = protocol.full, protocol.removed
    assert len(removed) == 2
    reduced = reduced_model(full, removed)
    names = {image.name for image in reduced.images.values()}
    assert names == {image.name for image in full.images.values()} - set(removed)
    assert all(image.has_pose for image in reduced.images.values())
    assert min(len(point.track.elements) for point in reduced.points3D.values()) >= 2
    # The removed images' cameras are gone with them: nothing of their full-model focal remains.
    kept_cameras = {image.camera_id for image in reduced.images.values()}
    assert set(reduced.cameras) == kept_cameras
    assert set(protocol.draw.kept) == names
    for name in names:  # the kept images are untouched
        before, after = full.find_image_with_name(name), reduced.find_image_with_name(name)
        assert np.allclose(before.cam_from_world().matrix(), after.cam_from_world().matrix())
    check_model(reduced)


def test_a_broken_model_is_refused(protocol) -> None:
    broken = pycolmap.Reconstruction(reduced_model(protocol.full, protocol.removed))
    image = next(iter(broken.images.values()))
    lonely = next(i for i, p in enumerate(image.points2D) if not p.has_point3D())
    track = pycolmap.Track()
    track.add_element(image.image_id, lonely)
    broken.add_point3D(np.zeros(3), track)
    with pytest.raises(ValueError, match="1 observation"):
        check_model(broken)
    with pytest.raises(ValueError, match="not in the model"):
        reduced_model(protocol.full, ["nowhere.png"])


def test_the_removed_images_come_back_with_finite_small_errors(protocol) -> None:
    rows = protocol.rows
    assert [row["name"] for row in rows] == protocol.removed
    for row in rows:
        for method in METHODS:
            cell = row[method]
            print(row["name"], method, cell)
            assert cell["success"], (row["name"], method, cell)
            for key in ("rotation_error_deg", "centre_error", "focal_error"):
                assert math.isfinite(cell[key])
        for method in ("register", "mapper"):
            assert row[method]["rotation_error_deg"] < 0.5
            assert row[method]["focal_error"] < 0.02
    summary = summarize_draws(rows)
    assert summary["register"]["registered"] == summary["register"]["attempts"] == 2
    assert summary["register"]["rate"] == 1.0


def test_a_wrong_registration_shows_in_the_figures(protocol) -> None:
    """The first removed image is given a pose turned by 3° and a focal 20 % long in both models."""
    name = protocol.removed[0]
    turn = pycolmap.Rotation3d(np.array([0.0, math.radians(3.0), 0.0]))
    models = [
        pycolmap.Reconstruction(protocol.draw.result.reconstruction),
        pycolmap.Reconstruction(protocol.draw.mapper_model),
    ]
    for rec in models:
        image = rec.find_image_with_name(name)
        pose = image.cam_from_world()
        rec.frames[image.frame_id].set_cam_from_world(
            image.camera_id, pycolmap.Rigid3d(turn * pose.rotation, turn * pose.translation)
        )
        rec.cameras[image.camera_id].focal_length *= 1.2
    images = [
        dataclasses.replace(r, focal=dataclasses.replace(r.focal, focal_length=1.2 * r.focal.focal_length))
        if r.name == name
        else r
        for r in protocol.draw.result.images
    ]
    result = dataclasses.replace(protocol.draw.result, reconstruction=models[0], images=images)
    wrong_draw = dataclasses.replace(protocol.draw, result=result, mapper_model=models[1])
    rows = {row["name"]: row for row in measure_draw(wrong_draw, protocol.full, MAPPER)}
    for method in ("register", "mapper"):
        wrong = rows[name][method]
        assert wrong["rotation_error_deg"] > 2.5
        assert wrong["focal_error"] > 0.15
        other = rows[protocol.removed[1]][method]  # the alignment on the kept images is not disturbed
        assert other["rotation_error_deg"] < 0.5 and other["focal_error"] < 0.02
