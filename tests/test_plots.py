"""The evaluation picture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from p35p_sfm.plots import plot_evaluation


@pytest.fixture(scope="module")
def ground_truth(tmp_path_factory: pytest.TempPathFactory) -> pycolmap.Reconstruction:
    pycolmap.logging.minloglevel = 2
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 10  # one camera per image: a focal length per image
    options.num_frames_per_rig = 1
    options.num_points3D = 50
    database = pycolmap.Database.open(tmp_path_factory.mktemp("db") / "database.db")
    rec = pycolmap.synthesize_dataset(options, database)
    database.close()
    return rec


def estimated_model(
    ground_truth: pycolmap.Reconstruction,
) -> tuple[pycolmap.Reconstruction, pycolmap.Sim3d]:
    """The truth seen through a similarity, with pose noise, focal errors and one image lost."""
    rng = np.random.default_rng(1)
    model_from_gt = pycolmap.Sim3d(
        0.5,
        pycolmap.Rotation3d(np.array([0.0, 0.0, np.sin(0.3), np.cos(0.3)])),
        np.array([1.0, 2.0, 3.0]),
    )
    model = pycolmap.Reconstruction(ground_truth)
    model.transform(model_from_gt)
    for k, image_id in enumerate(sorted(model.images)):
        image = model.images[image_id]
        pose = image.cam_from_world()
        image.frame.set_cam_from_world(
            image.camera_id,
            pycolmap.Rigid3d(pose.rotation, pose.translation + rng.normal(0, 0.05, 3)),
        )
        camera = model.cameras[image.camera_id]
        params = np.array(camera.params)
        params[camera.focal_length_idxs()] *= 1.0 + 0.01 * (k - 4)
        camera.params = params
    lost = sorted(model.images)[-1]
    model.deregister_frame(model.images[lost].frame_id)
    return model, model_from_gt.inverse()


def test_plot_is_a_non_blank_png(ground_truth: pycolmap.Reconstruction, tmp_path: Path) -> None:
    model, gt_from_model = estimated_model(ground_truth)
    path = plot_evaluation(model, ground_truth, gt_from_model, tmp_path / "eval" / "evaluation.png")
    assert path == tmp_path / "eval" / "evaluation.png"
    assert list(path.parent.iterdir()) == [path]  # no temporary left behind
    picture = cv2.imread(str(path))
    assert picture is not None
    height, width = picture.shape[:2]
    assert 600 <= height <= 2000 and 1000 <= width <= 3000
    ink = picture.min(axis=2) < 200
    assert 0.01 < ink.mean() < 0.5
    # Both halves are drawn on: the top view and the bar chart.
    assert ink[:, : width // 2].mean() > 0.005 and ink[:, width // 2 :].mean() > 0.005
    # The model's orange centres (BGR ~ (0, 140, 255)) are there.
    orange = (picture[..., 2] > 200) & (picture[..., 0] < 60) & (picture[..., 1] > 100)
    assert orange[:, : width // 2].sum() > 100


def test_plot_of_an_empty_model(ground_truth: pycolmap.Reconstruction, tmp_path: Path) -> None:
    empty = pycolmap.Reconstruction()
    path = plot_evaluation(empty, ground_truth, pycolmap.Sim3d(), tmp_path / "e.png")
    assert cv2.imread(str(path)) is not None
