"""The public scenes the tests and benchmarks run on, and the cropped and zoomed variants made from them.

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
for the full images, off by 2× between the two. The *zoomed variant* of lund-door
(``zoom=True``) has every image's centre window resampled to the full size, as a digital zoom
with the EXIF stripped: at a fraction of 0.3 the guess is 0.29× the truth for every image.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import pycolmap

from ..io import atomic_path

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


# --------------------------------------------------------------------------- cropped and zoomed variants


def is_cropped(name: str) -> bool:
    """The images of the cropped variant that are cropped: the odd-numbered ones (0001, 0003, ...)."""
    return int(Path(name).stem) % 2 == 1


def crop_window(width: int, height: int, fraction: float = 0.5) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the centred crop of ``fraction`` of each side of a ``width``×``height`` image."""
    w, h = int(width * fraction), int(height * fraction)
    if not (0 < fraction <= 1 and w > 0 and h > 0):
        raise ValueError(f"crop fraction must be in (0, 1] and leave a pixel of {width}×{height}, got {fraction}")
    return int(width * (1 - fraction) / 2), int(height * (1 - fraction) / 2), w, h


#: File endings :func:`write_cropped_images` takes for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def write_cropped_images(
    source: Path,
    target: Path,
    crop: Callable[[str], bool] = is_cropped,
    *,
    fraction: float = 0.5,
    zoom: bool = False,
) -> list[str]:
    """Copy the images in ``source`` to ``target``, centre-cropping those ``crop`` selects.

    A crop keeps ``fraction`` of each side (:func:`crop_window`); with ``zoom`` it is resampled
    (bicubic) back to the image's size, as a camera's digital zoom by ``1 / fraction`` would
    make it. Images are the files ending in .jpg, .jpeg or .png in any letter case. Crops
    keep their name and so their format (JPEG at quality 95) but no EXIF; the other images
    are copied byte for byte. Each file is written atomically (:mod:`p35p_sfm.io`), replacing
    one of the same name. Returns the names of the cropped images.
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
            if picture is None:
                raise RuntimeError(f"cannot read {path}")
            height, width = picture.shape[:2]
            x0, y0, w, h = crop_window(width, height, fraction)
            picture = picture[y0 : y0 + h, x0 : x0 + w]
            if zoom:
                picture = cv2.resize(picture, (width, height), interpolation=cv2.INTER_CUBIC)
            quality = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
            if not cv2.imwrite(str(tmp), picture, quality):
                raise RuntimeError(f"cannot write {target / path.name}")
        cropped.append(path.name)
    return cropped


def crop_ground_truth(
    truth: pycolmap.Reconstruction, names: Sequence[str], *, fraction: float = 0.5, zoom: bool = False
) -> pycolmap.Reconstruction:
    """Ground truth of images that :func:`write_cropped_images` cropped, as a copy of ``truth``.

    Poses stay. A crop has the window's size, the same focal length and the principal point
    moved with the window; a zoomed crop keeps the image's size, and its focal length and
    principal point (in the window) scale by the resampling, ``width / w`` across and
    ``height / h`` down (a single focal length by their mean; distortion, in normalised
    coordinates, is unchanged). ``truth`` is left as it is.
    """
    truth = pycolmap.Reconstruction(truth)
    images = [truth.find_image_with_name(name) for name in names]
    if None in images:
        raise ValueError(f"not in the ground truth: {[n for n, i in zip(names, images) if i is None]}")
    camera_ids = {image.camera_id for image in images}
    cropped = set(names)
    shared = [i.name for i in truth.images.values() if i.camera_id in camera_ids and i.name not in cropped]
    if shared:
        raise ValueError(f"images {shared} share a camera with cropped ones: give them the same crop")
    for camera_id in camera_ids:  # a camera shared by several cropped images changes once
        camera = truth.cameras[camera_id]
        x0, y0, w, h = crop_window(camera.width, camera.height, fraction)
        scale_x, scale_y = (camera.width / w, camera.height / h) if zoom else (1.0, 1.0)
        params = np.array(camera.params, dtype=np.float64)
        focal_idxs = list(camera.focal_length_idxs())
        params[focal_idxs] *= (scale_x, scale_y) if len(focal_idxs) == 2 else (scale_x + scale_y) / 2
        cx, cy = camera.principal_point_idxs()
        params[cx], params[cy] = (params[cx] - x0) * scale_x, (params[cy] - y0) * scale_y
        if not zoom:
            camera.width, camera.height = w, h
        camera.params = params
    return truth
