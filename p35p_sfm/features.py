"""Feature extraction: a folder of images → cameras, images and SIFT features in a COLMAP database.

The database is the hand-over to matching and mapping. Work already in it is kept: an image
that has features is neither re-read nor re-extracted, so an interrupted or extended run only
processes what is missing.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pycolmap

from .errors import PipelineError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeaturesConfig:
    """Settings of feature extraction (config section ``[features]``)."""

    max_image_size: int = 1600  # longest side SIFT sees; keypoints stay in full-size pixels
    max_num_features: int = 8192
    camera_mode: Literal["per_image", "single"] = "per_image"
    camera_model: str = "SIMPLE_RADIAL"  # any pycolmap.CameraModelId name
    use_exif_focal: bool = True  # False: every camera starts without a focal prior
    min_image_size: int = 64  # images with a shorter side are skipped as unusable
    num_threads: int = -1  # -1: all cores (the results do not depend on the count)

    def __post_init__(self) -> None:
        for name in ("max_image_size", "max_num_features", "min_image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or at least 1, got {self.num_threads}")
        if self.camera_model not in pycolmap.CameraModelId.__members__ or self.camera_model == "INVALID":
            raise ValueError(f"camera_model {self.camera_model!r} is not a COLMAP camera model")


_CAMERA_MODES = {"per_image": pycolmap.CameraMode.PER_IMAGE, "single": pycolmap.CameraMode.SINGLE}

Progress = Callable[[int, int], None]
"""Called as ``progress(done, total)`` while images are processed."""

Extractor = Callable[[Path, Path, "FeaturesConfig", list[str], "Progress | None"], None]
"""Fills the keypoints and descriptors of the named images, already imported into the database:
called as ``extractor(image_dir, database_path, config, names, progress)``. The default runs
pycolmap in this process; ``parallel`` fans the images out as tasks."""


def extract_features(
    image_dir: Path,
    database_path: Path,
    config: FeaturesConfig,
    image_names: Sequence[str] | None = None,
    *,
    progress: Progress | None = None,
    extractor: Extractor | None = None,
) -> list[str]:
    """Import images into the database at ``database_path`` and extract SIFT features on the CPU.

    ``image_names`` are paths relative to ``image_dir`` (default: every file below it, hidden
    ones excluded). Images already in the database with features are skipped. Unusable files
    (empty, corrupt, truncated, not an image, smaller than ``config.min_image_size``) are skipped
    with a warning. With ``config.use_exif_focal`` false, every camera in the database loses its
    focal prior (re-enabling it later needs a fresh database).

    ``extractor`` does the extraction of the imported images (default: :func:`extract_in_database`).

    Returns the sorted names of all images in the database that have features.
    Raises PipelineError when the folder is missing or no image in it yields features.
    """
    image_dir, database_path = Path(image_dir), Path(database_path)
    if not image_dir.is_dir():
        raise PipelineError(f"image folder not found: {image_dir}")
    candidates = sorted(image_names) if image_names is not None else list_images(image_dir, database_path)
    if not candidates:
        raise PipelineError(f"no images found in {image_dir}")

    counts = keypoint_counts(database_path) if database_path.exists() else {}
    todo = [name for name in candidates if counts.get(name, 0) == 0]
    usable = [name for name in todo if _usable(image_dir / name, config.min_image_size)]
    if not usable and not any(counts.get(name, 0) for name in candidates):
        raise PipelineError(f"no usable images in {image_dir} (see the warnings above for each file)")
    if len(todo) < len(candidates):
        logger.info("reusing features of %d images in %s", len(candidates) - len(todo), database_path)

    if usable:
        import_images(image_dir, database_path, config, usable)
        (extractor or extract_in_database)(image_dir, database_path, config, usable, progress)
    if not config.use_exif_focal:
        _drop_focal_priors(database_path)

    counts = keypoint_counts(database_path)
    for name in usable:
        if name not in counts:
            logger.warning("skipping %s: pycolmap could not import it (see its log)", name)
        elif counts[name] == 0:
            logger.warning("skipping %s: no SIFT features found in it", name)
    if not any(counts.get(name, 0) for name in candidates):
        raise PipelineError(f"no features found in any image of {image_dir}")
    return sorted(name for name, count in counts.items() if count > 0)


def import_images(image_dir: Path, database_path: Path, config: FeaturesConfig, names: list[str]) -> None:
    """Add the named images (and their cameras) to the database, creating it if needed; no features."""
    database_path.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.Database.open(database_path).close()  # import_images needs the file to exist
    pycolmap.import_images(
        database_path, image_dir, _CAMERA_MODES[config.camera_mode], names, _reader_options(database_path, config)
    )


def _reader_options(database_path: Path, config: FeaturesConfig) -> pycolmap.ImageReaderOptions:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    if config.camera_mode == "single":
        # Images added to an existing database must join its camera, not start a second one.
        with pycolmap.Database.open(database_path) as db:
            cameras = db.read_all_cameras()
        if cameras:
            reader.existing_camera_id = cameras[0].camera_id
    return reader


def extract_in_database(
    image_dir: Path,
    database_path: Path,
    config: FeaturesConfig,
    names: list[str],
    progress: Progress | None = None,
) -> None:
    """SIFT features of the named images (imported already) into the database, in this process."""
    camera_mode = _CAMERA_MODES[config.camera_mode]
    reader = _reader_options(database_path, config)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = config.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = config.max_num_features
    # Chunks of a few images per thread keep every core busy and give the progress callback
    # something to report; each call only costs a database open.
    chunk = 4 * (config.num_threads if config.num_threads > 0 else os.cpu_count() or 1)
    if progress is not None:
        progress(0, len(names))
    for start in range(0, len(names), chunk):
        pycolmap.extract_features(
            database_path,
            image_dir,
            names[start : start + chunk],
            camera_mode,
            reader,
            extraction,
            device=pycolmap.Device.cpu,
        )
        if progress is not None:
            progress(min(start + chunk, len(names)), len(names))


def list_images(image_dir: Path, database_path: Path) -> list[str]:
    """Relative POSIX paths of the non-hidden files below ``image_dir``, sorted: the candidate images.

    The database at ``database_path`` (and its SQLite side files) is left out if it lies there.
    """
    database_path = database_path.resolve()
    names = []
    for path in image_dir.rglob("*"):
        relative = path.relative_to(image_dir)
        if not path.is_file() or any(part.startswith(".") for part in relative.parts):
            continue
        # A database kept inside the image folder (and its SQLite side files) is not an image.
        resolved = path.resolve()
        if resolved == database_path or resolved.name.startswith(database_path.name + "-"):
            continue
        names.append(relative.as_posix())
    return sorted(names)


def _usable(path: Path, min_size: int) -> bool:
    """Whether ``path`` decodes as an image of at least ``min_size`` pixels a side; warns if not.

    pycolmap imports a truncated JPEG as a half-grey picture and a 16×16 image as a camera
    without features, so files are decoded once here first (about 30 ms for 3072×2048).
    """
    if not path.is_file():
        logger.warning("skipping %s: file not found", path)
        return False
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        logger.warning("skipping %s: empty file", path)
        return False
    try:
        # OpenCV 5 rejects truncated JPEG and PNG data instead of returning a partial picture.
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        image = None
    if image is None:
        logger.warning("skipping %s: not a readable image (corrupt, truncated or another format)", path)
        return False
    height, width = image.shape[:2]
    if min(width, height) < min_size:
        logger.warning("skipping %s: too small (%d×%d px, minimum side %d)", path, width, height, min_size)
        return False
    return True


def keypoint_counts(database_path: Path) -> dict[str, int]:
    """Image name → number of keypoints (0 when none were extracted yet) for every image in the database."""
    with pycolmap.Database.open(database_path) as db:
        return {
            image.name: db.num_keypoints_for_image(image.image_id) if db.exists_keypoints(image.image_id) else 0
            for image in db.read_all_images()
        }


def holds_keypoints_only(database_path: Path) -> bool:
    """Whether the database at ``database_path`` has keypoints but no descriptors for any image, as
    other tools write it (hloc imports no descriptors): it can be mapped, not extended or matched."""
    if not Path(database_path).is_file():
        return False
    with pycolmap.Database.open(database_path) as db:
        ids = [image.image_id for image in db.read_all_images()]
        has_keypoints = any(db.exists_keypoints(i) and db.num_keypoints_for_image(i) > 0 for i in ids)
        return has_keypoints and not any(db.exists_descriptors(i) and db.num_descriptors_for_image(i) > 0 for i in ids)


def _drop_focal_priors(database_path: Path) -> None:
    """Reset every camera with a focal prior to the default guess, marked as no prior."""
    factor = pycolmap.ImageReaderOptions().default_focal_length_factor
    with pycolmap.Database.open(database_path) as db:
        for camera in db.read_all_cameras():
            if camera.has_prior_focal_length:
                camera.focal_length = factor * max(camera.width, camera.height)
                camera.has_prior_focal_length = False
                db.update_camera(camera)
