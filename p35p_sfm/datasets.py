"""The public scenes the tests and benchmarks run on, and the cropped variant made from one.

The scenes are not part of the project: they are looked for in the datasets folder,
``$P35P_DATA`` if set, else ``../shared/datasets`` beside the source checkout (see
:func:`data_root`). Two are used:

- ``fountain-P11`` (:data:`FOUNTAIN`): ``images/`` without EXIF and the Strecha ground truth
  in ``gt_dense_cameras/`` (metres; read by :func:`p35p_sfm.evaluate.load_ground_truth`).
- ``lund-door`` (:data:`LUND_DOOR`): ``images/`` with EXIF focal lengths and a reference COLMAP
  text model in ``colmap_ground_truth/`` (a reconstruction, of arbitrary scale).

The *cropped variant* of fountain-P11 (:func:`write_cropped_images`, :func:`crop_ground_truth`)
has its odd-numbered images centre-cropped to half size: their focal length in pixels is
unchanged, so the default focal guess 1.2·max(w, h) is 0.67× the truth for the crops and 1.34×
for the full images, off by 2× between the two.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable, Sequence

import cv2
import pycolmap

from .io import atomic_path

DATA_ENV = "P35P_DATA"
"""Environment variable naming the datasets folder."""

FOUNTAIN = "fountain-P11"
LUND_DOOR = "lund-door"

def data_root(checkout: Path) -> Path:
    """The datasets folder: ``$P35P_DATA`` if set, else ``../shared/datasets`` beside ``checkout``.

    ``checkout`` is the source checkout the caller (a test or benchmark) lives in; it cannot be
    derived from this module, which is usually installed elsewhere. The folder is not checked
    to exist.
    """
    return Path(os.environ.get(DATA_ENV, Path(checkout).resolve().parent / "shared" / "datasets"))


def find_scene(name: str, root: Path, *, require: Sequence[str] = ("images",)) -> Path | None:
    """The folder of scene ``name`` in the datasets folder ``root``, or None when absent.

    Args:
        name: the scene's folder name, e.g. :data:`FOUNTAIN`.
        require: entries of the scene folder that must be directories for it to count as found
            (by default ``images``; empty: the scene folder itself must be one).
        root: the datasets folder.
    """
    folder = Path(root) / name
    if not folder.is_dir() or not all((folder / entry).is_dir() for entry in require):
        return None
    return folder


# --------------------------------------------------------------------------- cropped variant


def is_cropped(name: str) -> bool:
    """The images of the cropped variant that are cropped: the odd-numbered ones (0001, 0003, ...)."""
    return int(Path(name).stem) % 2 == 1


def crop_window(width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the centred half-size crop of a ``width``×``height`` image."""
    return width // 4, height // 4, width // 2, height // 2


#: File endings :func:`write_cropped_images` takes for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def write_cropped_images(source: Path, target: Path, crop: Callable[[str], bool] = is_cropped) -> list[str]:
    """Copy the images in ``source`` to ``target``, centre-cropping those ``crop`` selects.

    Images are the files ending in .jpg, .jpeg or .png in any letter case. Crops keep their
    name and so their format (JPEG at quality 95); the other images are copied byte for
    byte. Each file is written atomically (:mod:`p35p_sfm.io`), replacing one of the same
    name. Returns the names of the cropped images.
    """
    target.mkdir(parents=True, exist_ok=True)
    cropped = []
    images = (path for path in source.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)
    for path in sorted(images):
        with atomic_path(target / path.name) as tmp:
            if not crop(path.name):
                shutil.copyfile(path, tmp)
                continue
            picture = cv2.imread(str(path))
            x0, y0, w, h = crop_window(picture.shape[1], picture.shape[0])
            if not cv2.imwrite(str(tmp), picture[y0 : y0 + h, x0 : x0 + w], [cv2.IMWRITE_JPEG_QUALITY, 95]):
                raise RuntimeError(f"cannot write {target / path.name}")
        cropped.append(path.name)
    return cropped


def crop_ground_truth(truth: pycolmap.Reconstruction, names: Sequence[str]) -> pycolmap.Reconstruction:
    """Ground truth of the cropped variant: same poses and focal, half the size, principal point shifted.

    ``truth`` is left as it is; images ``names`` (those :func:`write_cropped_images` cropped)
    get the crop's size and principal point in the copy returned.
    """
    truth = pycolmap.Reconstruction(truth)
    for name in names:
        camera = truth.cameras[truth.find_image_with_name(name).camera_id]
        x0, y0, w, h = crop_window(camera.width, camera.height)
        fx, fy, cx, cy = camera.params  # PINHOLE, as load_ground_truth makes Strecha cameras
        camera.width, camera.height = w, h
        camera.params = [fx, fy, cx - x0, cy - y0]
    return truth
