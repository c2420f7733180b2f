"""Evaluation against ground truth, on the real scenes' ground truth (no reconstruction needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.cli import main
from p35p_sfm.errors import PipelineError
from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.io import load_model


@pytest.fixture(scope="module")
def fountain(fountain_dir: Path) -> pycolmap.Reconstruction:
    return load_ground_truth(fountain_dir / "gt_dense_cameras")


@pytest.fixture
def lund_truth(lund_door_dir: Path) -> pycolmap.Reconstruction:
    gt = lund_door_dir / "colmap_ground_truth"
    if not gt.is_dir():
        pytest.skip(f"lund-door ground truth not found: looked for {gt} (set P35P_DATA to the datasets folder)")
    return load_ground_truth(gt)


def test_strecha_cameras_are_read_as_written(fountain: pycolmap.Reconstruction, fountain_dir: Path) -> None:
    assert fountain.num_images() == 11
    image = fountain.find_image_with_name("0000.jpg")
    # Centre and K from 0000.jpg.camera.
    np.testing.assert_allclose(image.projection_center(), [-7.28137, -7.57667, 0.204446], atol=1e-5)
    assert image.camera.model == pycolmap.CameraModelId.PINHOLE
    np.testing.assert_allclose(image.camera.params, [2759.48, 2764.16, 1520.69, 1006.81])
    assert (image.camera.width, image.camera.height) == (3072, 2048)
    # The scene directory is accepted as well as gt_dense_cameras/ itself.
    assert load_ground_truth(fountain_dir).num_images() == 11


def test_ground_truth_against_itself_has_no_error(fountain: pycolmap.Reconstruction) -> None:
    evaluation = evaluate_model(fountain, fountain)
    assert (evaluation.num_registered, evaluation.num_ground_truth) == (11, 11)
    assert evaluation.pair_rotation_errors_deg.size == 55
    stats = evaluation.summary()
    assert stats["rotation_error_deg_max"] < 1e-5
    assert stats["center_error_max"] < 1e-9
    assert stats["focal_error_max"] == 0
    assert evaluation.sim3.scale == pytest.approx(1)


def test_errors_vanish_after_a_known_similarity(fountain: pycolmap.Reconstruction) -> None:
    model = pycolmap.Reconstruction(fountain)
    model_from_truth = pycolmap.Sim3d(0.25, pycolmap.Rotation3d(np.array([0.4, -0.2, 1.1])), np.array([3.0, -1, 9]))
    model.transform(model_from_truth)
    model.deregister_frame(model.find_image_with_name("0004.jpg").frame_id)
    camera = model.find_image_with_name("0007.jpg").camera
    camera.params = np.asarray(camera.params) * [1.02, 1.02, 1, 1]

    evaluation = evaluate_model(model, fountain)
    assert evaluation.num_registered == 10
    assert not next(row for row in evaluation.images if row.name == "0004.jpg").registered
    stats = evaluation.summary()
    assert stats["rotation_error_deg_max"] < 1e-5
    assert stats["center_error_max"] < 1e-9
    assert evaluation.sim3.scale == pytest.approx(4)
    np.testing.assert_allclose(evaluation.sim3.matrix(), model_from_truth.inverse().matrix(), atol=1e-9)
    focal_errors = {row.name: row.focal_error for row in evaluation.images if row.focal_error is not None}
    assert focal_errors.pop("0007.jpg") == pytest.approx(0.02)
    assert max(focal_errors.values()) < 1e-12


def test_one_misplaced_camera_does_not_spoil_the_fit(fountain: pycolmap.Reconstruction) -> None:
    model = pycolmap.Reconstruction(fountain)
    frame = model.frames[model.find_image_with_name("0005.jpg").frame_id]
    pose = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, np.asarray(pose.translation) + [2.0, 0, 0])

    rows = {row.name: row for row in evaluate_model(model, fountain).images}
    assert rows.pop("0005.jpg").center_error == pytest.approx(2.0, rel=1e-6)
    assert max(row.center_error for row in rows.values()) < 1e-9


def test_lund_door_text_model_loads_and_evaluates(lund_truth: pycolmap.Reconstruction) -> None:
    truth = lund_truth
    assert truth.num_images() == 12
    assert truth.cameras[1].model == pycolmap.CameraModelId.SIMPLE_RADIAL
    evaluation = evaluate_model(truth, truth)
    assert evaluation.num_registered == 12
    # Despite quaternions stored with 6 digits.
    assert evaluation.summary()["rotation_error_deg_max"] < 1e-5


def test_cli_prints_table_and_writes_json(
    fountain: pycolmap.Reconstruction, fountain_dir: Path, tmp_path: Path, capsys
) -> None:
    gt = fountain_dir / "gt_dense_cameras"
    model_dir = tmp_path / "sparse" / "0"
    model_dir.mkdir(parents=True)
    fountain.write(model_dir)
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(model_dir), "--ground-truth", str(gt), "--json", str(out)]) == 0
    assert "registered: 11/11" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["num_registered"] == 11 and len(report["images"]) == 11
    assert report["ground_truth_from_model"]["scale"] == pytest.approx(1)

    # The parent of several models is not a model: the message names them.
    assert main(["evaluate", str(model_dir.parent), "--ground-truth", str(gt)]) == 1
    assert "pass one of them" in capsys.readouterr().err


def test_missing_and_corrupt_ground_truth_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match="not found"):
        load_ground_truth(tmp_path / "nowhere")
    with pytest.raises(PipelineError, match="not a COLMAP model"):
        load_ground_truth(tmp_path)

    strecha = tmp_path / "strecha"
    strecha.mkdir()
    (strecha / "0000.jpg.camera").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(PipelineError, match="0000.jpg.camera.*26 numbers"):
        load_ground_truth(strecha)
    (strecha / "0000.jpg.camera").write_text("1 0 0 0 1 0 0 0 1  0 0 0  2 0 0 0 1 0 0 0 1  0 0 0  640 480")
    with pytest.raises(PipelineError, match="not a rotation"):
        load_ground_truth(strecha)

    text = tmp_path / "text"
    text.mkdir()
    (text / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 abc\n")
    (text / "images.txt").write_text("")
    (text / "points3D.txt").write_text("")
    with pytest.raises(PipelineError, match="cannot read"):
        load_model(text)


def test_truncated_binary_model_is_rejected(tmp_path: Path, lund_truth: pycolmap.Reconstruction) -> None:
    truth = lund_truth
    truth.write_binary(tmp_path)
    cameras = tmp_path / "cameras.bin"
    cameras.write_bytes(cameras.read_bytes()[:10])  # pycolmap reads this as a 1×1 camera of zeros
    with pytest.raises(PipelineError, match="corrupt"):
        load_model(tmp_path)
