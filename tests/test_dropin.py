"""The drop-in for ``pycolmap.incremental_mapping`` on databases written as other tools write them."""

from __future__ import annotations

import hashlib
import logging
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm import incremental_mapping
from p35p_sfm.cli import main
from p35p_sfm.dropin import FIELDS, fields_table, flatten_options, mapper_config_from_options, options_from_colmap_flags
from p35p_sfm.errors import PipelineError
from p35p_sfm.mapper import MapperConfig
from p35p_sfm.synthetic import render_scene_images
from p35p_sfm.testing.foreign_database import hloc_style_database
from p35p_sfm.testing.registration import model_without

MODEL_FILES = ["cameras.bin", "frames.bin", "images.bin", "points3D.bin", "rigs.bin"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pycolmap.Reconstruction]:
    root = tmp_path_factory.mktemp("dropin")
    truth = render_scene_images(root / "images", num_images=8, width=800, height=600, num_points3D=400, seed=0)
    return root, truth


@pytest.fixture(scope="module")
def hloc_database(scene) -> Path:
    root, _ = scene
    database = root / "hloc.db"
    hloc_style_database(database, root / "images", max_keypoints=4000)
    return database


def _focal_errors(model: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> list[float]:
    by_name = {image.name: image for image in truth.images.values()}
    errors = []
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        expected = truth.cameras[by_name[image.name].camera_id].mean_focal_length()
        errors.append(abs(model.cameras[image.camera_id].mean_focal_length() / expected - 1))
    return errors


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_hloc_database_maps_like_pycolmap_with_the_same_files(scene, hloc_database, tmp_path):
    root, truth = scene
    with pycolmap.Database.open(hloc_database) as database:
        image = database.read_all_images()[0]
        assert database.num_keypoints_for_image(image.image_id) > 0
        assert not database.exists_descriptors(image.image_id)  # hloc imports none
    calls = {"initial": 0, "next": 0}
    models = incremental_mapping(
        hloc_database,
        root / "images",
        tmp_path / "ours",
        {"num_threads": 2},
        initial_image_pair_callback=lambda: calls.__setitem__("initial", calls["initial"] + 1),
        next_image_callback=lambda: calls.__setitem__("next", calls["next"] + 1),
    )
    assert list(models) == [0] and models[0].num_reg_images() == 8
    # One call per initial pair registered: a start set aside or discarded (our false-start
    # rules, as stock's min_model_size) calls it too, as pycolmap's does.
    assert calls["initial"] >= 1 and calls["next"] == 6
    assert max(_focal_errors(models[0], truth)) < 0.05
    stock = pycolmap.incremental_mapping(hloc_database, root / "images", tmp_path / "stock", {"num_threads": 2})
    for k in models:
        assert sorted(p.name for p in (tmp_path / "ours" / str(k)).iterdir()) == MODEL_FILES
        back = pycolmap.Reconstruction(tmp_path / "ours" / str(k))
        assert back.num_reg_images() == models[k].num_reg_images()
    for k in stock:
        assert sorted(p.name for p in (tmp_path / "stock" / str(k)).iterdir()) == MODEL_FILES


def test_unverified_inlier_matches_are_mapped(scene, tmp_path):
    """hloc's ``skip_geometric_verification`` writes UNDEFINED geometries, which pycolmap 4.2 skips."""
    root, truth = scene
    database = tmp_path / "skip.db"
    hloc_style_database(database, root / "images", max_keypoints=4000, skip_geometric_verification=True)
    before = database.read_bytes()
    models = incremental_mapping(database, root / "images", tmp_path / "out")
    assert models[0].num_reg_images() == 8
    assert max(_focal_errors(models[0], truth)) < 0.05
    with pycolmap.Database.open(database) as db:  # the database's geometries were not rewritten
        _, geometries = db.read_two_view_geometries()
        assert {g.config for g in geometries} == {pycolmap.TwoViewGeometryConfiguration.UNDEFINED}
    assert len(database.read_bytes()) == len(before)


@pytest.fixture(scope="module")
def one_camera_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pycolmap.Reconstruction]:
    """Eight images of one camera (one focal length), as one camera per folder or collection assumes."""
    root = tmp_path_factory.mktemp("one_camera")
    truth = render_scene_images(
        root / "images", num_images=8, width=800, height=600, num_points3D=400, focal_factors=[1.5], seed=1
    )
    return root, truth


@pytest.mark.parametrize(
    "camera_mode", [pycolmap.CameraMode.SINGLE, pycolmap.CameraMode.PER_FOLDER, pycolmap.CameraMode.PER_IMAGE]
)
def test_every_camera_mode_of_import_images(one_camera_scene, tmp_path, camera_mode):
    root, truth = one_camera_scene
    database = tmp_path / "database.db"
    hloc_style_database(database, root / "images", max_keypoints=4000, camera_mode=camera_mode)
    models = incremental_mapping(database, root / "images", tmp_path / "out")
    assert models and models[0].num_reg_images() == 8
    assert len(models[0].cameras) == (8 if camera_mode == pycolmap.CameraMode.PER_IMAGE else 1)  # one folder here
    assert max(_focal_errors(models[0], truth)) < 0.05


def test_options_as_dict_and_object():
    run = mapper_config_from_options(
        {
            "min_model_size": 4,
            "num_threads": 1,
            "mapper": {"abs_pose_max_error": 6.0},
            "triangulation": {"min_angle": 2.0},
        }
    )
    assert (run.config.min_model_size, run.config.num_threads) == (4, 1)
    assert (run.config.abs_pose_max_error, run.config.tri_min_angle) == (6.0, 2.0)
    # Untouched fields keep our defaults, not pycolmap's (abs_pose_max_error 12, min_model_size 10).
    assert mapper_config_from_options({}).config == MapperConfig()
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_principal_point = True
    options.mapper.init_min_num_inliers = 60
    options.random_seed = 7
    options.constant_cameras = {1, 2}
    options.fix_existing_frames = True
    run = mapper_config_from_options(options, MapperConfig(abs_pose_max_error=5.0))
    assert run.config.ba_refine_principal_point and run.config.init_min_num_inliers == 60 and run.config.seed == 7
    assert run.config.abs_pose_max_error == 5.0
    assert run.constant_camera_ids == {1, 2} and run.fix_existing_frames


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"no_such_field": 1}, "no_such_field"),
        ({"mapper": {"no_such_field": 1}}, "mapper.no_such_field"),
        ({"ba_use_gpu": True}, "ba_use_gpu"),
        ({"init_image_id1": 3}, "init_image_id1"),
        ({"mapper": {"num_threads": 3}}, "mapper.num_threads"),
        ({"mapper": {"abs_pose_min_num_inliers": 2}}, "abs_pose_min_num_inliers"),
        ({"num_threads": "two"}, "IncrementalPipelineOptions"),
    ],
)
def test_refused_or_unknown_options_are_named(options, named):
    with pytest.raises(ValueError, match=named):
        mapper_config_from_options(options)


def test_every_pycolmap_field_is_honoured_or_refused_and_documented():
    fields = set(flatten_options(pycolmap.IncrementalPipelineOptions().todict()))
    assert fields == set(FIELDS), "IncrementalPipelineOptions changed: classify the fields in dropin.FIELDS"
    page = (Path(__file__).parents[1] / "docs" / "pycolmap-and-hloc.md").read_text()
    assert fields_table() in page, "docs/pycolmap-and-hloc.md: paste p35p_sfm.dropin.fields_table() again"


def test_colmap_flags():
    options = options_from_colmap_flags(
        {"ba_refine_principal_point": "1", "tri_min_angle": "2", "abs_pose_max_error": "6", "multiple_models": "false"}
    )
    assert options == {
        "ba_refine_principal_point": True,
        "triangulation": {"min_angle": 2.0},
        "mapper": {"abs_pose_max_error": 6.0},
        "multiple_models": False,
    }
    for flags, message in (({"bogus": "1"}, "--Mapper.bogus"), ({"ba_refine_focal_length": "yes"}, "bool")):
        with pytest.raises(ValueError, match=message):
            options_from_colmap_flags(flags)


def test_continuing_a_model_keeps_its_poses_and_its_folder(scene, hloc_database, tmp_path):
    root, _ = scene
    full = incremental_mapping(hloc_database, root / "images", tmp_path / "full")[0]
    names = sorted(full.images[i].name for i in full.reg_image_ids())
    given = tmp_path / "given"
    given.mkdir()
    model_without(full, names[0], names[-1]).write(given)
    before = _digest(given)
    models = incremental_mapping(
        hloc_database, root / "images", tmp_path / "out", {"fix_existing_frames": True}, input_path=given
    )
    continued, original = models[0], pycolmap.Reconstruction(given)
    assert continued.num_reg_images() == 8
    for image_id in original.reg_image_ids():
        change = (
            continued.images[image_id].cam_from_world().matrix() - original.images[image_id].cam_from_world().matrix()
        )
        assert np.abs(change).max() < 1e-9
    assert _digest(given) == before
    with pytest.raises(PipelineError, match="input model"):
        incremental_mapping(hloc_database, root / "images", given, input_path=given)


def test_a_model_of_another_database_is_refused(scene, hloc_database, tmp_path):
    root, _ = scene
    other = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0, 800, 600)
    other.add_camera_with_trivial_rig(camera)
    image = pycolmap.Image(name="elsewhere.png", camera_id=1, image_id=1)
    other.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    given = tmp_path / "other"
    given.mkdir()
    other.write(given)
    with pytest.raises(PipelineError, match="elsewhere.png"):
        incremental_mapping(hloc_database, root / "images", tmp_path / "out", input_path=given)


def test_interrupted_run_writes_nothing(scene, hloc_database, tmp_path):
    root, _ = scene

    def interrupt() -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        incremental_mapping(hloc_database, root / "images", tmp_path / "out", next_image_callback=interrupt)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_databases_the_mapper_cannot_use(scene, tmp_path):
    root, _ = scene
    empty = tmp_path / "empty.db"
    pycolmap.Database.open(empty).close()
    with pytest.raises(PipelineError, match="no images"):
        incremental_mapping(empty, root / "images", tmp_path / "out")
    unverified = tmp_path / "unverified.db"
    hloc_style_database(unverified, root / "images", max_keypoints=500)
    with pycolmap.Database.open(unverified) as database:
        database.clear_two_view_geometries()
    with pytest.raises(PipelineError, match="no two-view geometries"):
        incremental_mapping(unverified, root / "images", tmp_path / "out")
    with pytest.raises(PipelineError, match="database not found"):
        incremental_mapping(tmp_path / "missing.db", root / "images", tmp_path / "out")


def test_reconstruct_maps_a_keypoints_only_database_as_it_is(scene, hloc_database, tmp_path, capsys, caplog):
    root, _ = scene
    database = tmp_path / "copy.db"
    shutil.copyfile(hloc_database, database)
    (tmp_path / "images").mkdir()
    names = sorted(p.name for p in (root / "images").iterdir())
    for name in names:
        shutil.copyfile(root / "images" / name, tmp_path / "images" / name)
    shutil.copyfile(root / "images" / names[0], tmp_path / "images" / "not_in_database.png")
    caplog.set_level(logging.INFO)
    assert main(["reconstruct", str(tmp_path / "images"), str(tmp_path / "out"), "--database", str(database)]) == 0
    assert "without extracting or matching" in caplog.text
    assert "registered 8 of 8 images" in capsys.readouterr().out
    with pycolmap.Database.open(database) as db:
        assert db.num_images() == 8  # nothing was added to another tool's database


def test_colmap_style_command_line(scene, hloc_database, tmp_path, capsys):
    root, _ = scene
    base = ["mapper", "--database_path", str(hloc_database), "--image_path", str(root / "images")]
    base += ["--output_path", str(tmp_path / "out")]
    flags = ["--Mapper.ba_refine_principal_point", "0", "--Mapper.tri_min_angle", "1.5", "--Mapper.num_threads", "2"]
    assert main([*base, *flags]) == 0
    assert "model 0: 8 images" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out" / "0").iterdir()) == MODEL_FILES
    for flag, message in (("--Mapper.ba_use_gpu", "ba_use_gpu"), ("--Mapper.bogus", "--Mapper.bogus")):
        assert main([*base, flag, "1"]) == 1
        assert message in capsys.readouterr().err


def test_register_into_a_model_of_another_tools_database(scene, hloc_database, tmp_path, capsys):
    root, _ = scene
    full = incremental_mapping(hloc_database, root / "images", tmp_path / "full")[0]
    names = sorted(full.images[i].name for i in full.reg_image_ids())
    model = tmp_path / "model"
    model.mkdir()
    model_without(full, names[-1]).write(model)
    new_image = str(root / "images" / names[-1])
    base = ["register", str(model), new_image, "--database", str(hloc_database)]
    assert main([*base, "-o", str(tmp_path / "without_images")]) == 1
    assert "without descriptors" in capsys.readouterr().err
    assert main([*base, "-o", str(tmp_path / "out"), "--model-images", str(root / "images")]) == 0
    assert pycolmap.Reconstruction(tmp_path / "out" / "sparse" / "0").num_reg_images() == 8
