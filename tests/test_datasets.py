"""The cropped variant's image writer (no dataset needed: made-up pictures)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from p35p_sfm.datasets import crop_window, write_cropped_images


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
