"""The cropped variant's image writer (no dataset needed: made-up pictures)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from p35p_sfm.testing.datasets import crop_ground_truth, crop_window, write_cropped_images


def test_crops_selected_images_of_any_suffix_case_and_copies_the_rest(tmp_path: Path) -> None:
    source, target = tmp_path / "source", tmp_path / "target"
    source.mkdir()
    rng = np.random.default_rng(0)
    picture = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    for name in ("0000.JPG", "0001.jpeg", "0002.png", "0003.PNG"):
        assert cv2.imwrite(str(source / name), picture)
    (source / "notes.txt").write_text("not an image")

    cropped = write_cropped_images(source, target, crop=lambda name: int(Path(name).stem) % 2 == 1)

    assert cropped == ["0001.jpeg", "0003.PNG"]
    assert sorted(p.name for p in target.iterdir()) == ["0000.JPG", "0001.jpeg", "0002.png", "0003.PNG"]
    for name in ("0000.JPG", "0002.png"):
        assert (target / name).read_bytes() == (source / name).read_bytes()
    x0, y0, w, h = crop_window(96, 64)
    for name in cropped:
        crop = cv2.imread(str(target / name))
        assert crop.shape == (h, w, 3)
    # The PNG crop is lossless: exactly the window of the source.
    assert np.array_equal(cv2.imread(str(target / "0003.PNG")), picture[y0 : y0 + h, x0 : x0 + w])


def test_zoomed_crop_maps_pixels_as_its_ground_truth_says(tmp_path: Path) -> None:
    """A digital zoom: a blob at (u, v) lands where the zoomed camera's principal point and focal put it."""
    width, height, fraction = 300, 200, 0.3
    u, v = 160.3, 95.7  # pixel coordinates, (0, 0) at the top-left corner as in COLMAP
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 2.0**2))
    source, target = tmp_path / "source", tmp_path / "target"
    source.mkdir()
    assert cv2.imwrite(str(source / "a.png"), np.round(255 * blob).astype(np.uint8))

    assert write_cropped_images(source, target, crop=lambda _: True, fraction=fraction, zoom=True) == ["a.png"]

    zoomed = cv2.imread(str(target / "a.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    assert zoomed.shape == (height, width)
    weights = np.clip(zoomed - 20, 0, None)
    centroid = (np.sum(weights * xs) / weights.sum(), np.sum(weights * ys) / weights.sum())
    x0, y0, w, h = crop_window(width, height, fraction)
    expected = ((u - x0) * width / w, (v - y0) * height / h)
    assert np.allclose(centroid, expected, atol=0.3)

    truth = pycolmap.Reconstruction()
    # Principal point on the blob: it must stay on it.
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=width, height=height, params=[500.0, 510.0, u, v])
    truth.add_camera_with_trivial_rig(camera)
    truth.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    zoomed_camera = crop_ground_truth(truth, ["a.png"], fraction=fraction, zoom=True).cameras[1]
    assert (zoomed_camera.width, zoomed_camera.height) == (width, height)
    assert np.allclose(zoomed_camera.params, [500 * width / w, 510 * height / h, *expected])
