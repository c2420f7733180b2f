"""The working database of a registration: the model's cameras, frames and images under their own
ids, each image's keypoints exactly its 2D points, descriptors from the model's database or
associated from fresh SIFT features, and the new images beside them."""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import PipelineError
from ..features import FeaturesConfig, extract_features, holds_keypoints_only
from ..mapper.observations import points2D_xy
from .options import RegisterConfig

logger = logging.getLogger(__name__)


def _write_model_entities(db: pycolmap.Database, rec: pycolmap.Reconstruction, image_ids: Sequence[int]) -> None:
    """Cameras, rigs, frames and the given images of ``rec`` into ``db``, under the model's ids."""
    frame_ids = {rec.images[i].frame_id for i in image_ids}
    rig_ids = {rec.frames[f].rig_id for f in frame_ids}
    camera_ids = {s.id for r in rig_ids for s in rec.rigs[r].sensor_ids() if s.type == pycolmap.SensorType.CAMERA}
    camera_ids |= {rec.images[i].camera_id for i in image_ids}
    for camera_id in sorted(camera_ids):
        db.write_camera(rec.cameras[camera_id], use_camera_id=True)
    for rig_id in sorted(rig_ids):
        db.write_rig(rec.rigs[rig_id], use_rig_id=True)
    for frame_id in sorted(frame_ids):
        db.write_frame(rec.frames[frame_id], use_frame_id=True)
    for image_id in image_ids:
        db.write_image(rec.images[image_id], use_image_id=True)


def _image_ids_by_name(db: pycolmap.Database) -> dict[str, int]:
    return {image.name: image.image_id for image in db.read_all_images()}


def _features_from_database(
    source: pycolmap.Database, source_id: int | None, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Keypoints and descriptors of image ``source_id`` in ``source``, if they are exactly ``xy``."""
    if source_id is None or not (source.exists_keypoints(source_id) and source.exists_descriptors(source_id)):
        return None
    keypoints = source.read_keypoints(source_id)
    if len(keypoints) != len(xy) or (len(xy) and np.max(np.abs(keypoints[:, :2] - xy)) > 1e-3):
        return None
    return keypoints, source.read_descriptors(source_id).data


def _associate(
    xy: np.ndarray, fresh_keypoints: np.ndarray, fresh_descriptors: np.ndarray, max_error: float
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint rows and descriptors for the model 2D points ``xy`` from freshly extracted features.

    Each fresh keypoint lends its descriptor to the nearest model 2D point within
    ``max_error`` pixels, one to one (SIFT puts several orientations at one spot, and models
    keep a 2D point for each). Model points nobody lands on get a zero descriptor, which
    never passes the matcher's distance test.
    """
    keypoints = np.zeros((len(xy), 6), dtype=np.float32)
    keypoints[:, :2] = xy
    keypoints[:, 2] = keypoints[:, 5] = 1.0  # identity affine shape
    descriptors = np.zeros((len(xy), fresh_descriptors.shape[1]), dtype=np.uint8)
    if len(xy) == 0 or len(fresh_keypoints) == 0:
        return keypoints, descriptors
    # A few nearest model points per fresh keypoint, then a greedy one-to-one assignment.
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(fresh_keypoints[:, :2].astype(np.float32), xy.astype(np.float32), k=min(4, len(xy)))
    candidates = sorted(
        (m.distance, m.queryIdx, m.trainIdx) for matches in knn for m in matches if m.distance <= max_error
    )
    used_fresh: set[int] = set()
    for _, fresh, model in candidates:
        if fresh in used_fresh or descriptors[model].any():
            continue
        used_fresh.add(fresh)
        keypoints[model, 2:] = fresh_keypoints[fresh, 2:6]
        descriptors[model] = fresh_descriptors[fresh]
    return keypoints, descriptors


def _extract_model_features(
    rec: pycolmap.Reconstruction,
    image_ids: Sequence[int],
    image_dir: Path,
    features: FeaturesConfig,
    config: RegisterConfig,
    scratch: Path,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """SIFT on the model images, associated to each image's 2D points (see :func:`_associate`)."""
    names = [rec.images[i].name for i in image_ids]
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        logger.warning(
            "%d model images not found in %s (e.g. %s): they cannot serve as candidates",
            len(missing),
            image_dir,
            missing[0],
        )
    present = [i for i in image_ids if rec.images[i].name not in missing]
    if not present:
        return {}
    extract_features(image_dir, scratch, features, [rec.images[i].name for i in present])
    result = {}
    with pycolmap.Database.open(scratch) as db:
        ids = _image_ids_by_name(db)
        for image_id in present:
            image = rec.images[image_id]
            stored_id = ids.get(image.name)
            if stored_id is None or not db.exists_keypoints(stored_id):
                continue
            camera = rec.cameras[image.camera_id]
            # The tolerance is in pixels SIFT saw; keypoints are stored in full-size pixels.
            scale = max(1.0, max(camera.width, camera.height) / features.max_image_size)
            keypoints, descriptors = _associate(
                points2D_xy(image),
                db.read_keypoints(stored_id),
                db.read_descriptors(stored_id).data,
                config.association_max_error * scale,
            )
            result[image_id] = (keypoints, descriptors)
            logger.info(
                "%s: %d of %d model 2D points (%d of %d with 3D points) got a descriptor",
                image.name,
                int(descriptors.any(axis=1).sum()),
                len(descriptors),
                int(descriptors[image.get_observation_point2D_idxs()].any(axis=1).sum()),
                image.num_points3D,
            )
    return result


def _copy_model_geometries(source: pycolmap.Database, db: pycolmap.Database, model_from_source: dict[int, int]) -> int:
    """Verified matches between model images from the model's database (they help track completion).

    ``model_from_source`` maps source image ids to model ids, for the images whose
    keypoints in ``source`` are their 2D points (so the match indices hold in the model).
    """
    pair_ids, geometries = source.read_two_view_geometries()
    count = 0
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        if id1 in model_from_source and id2 in model_from_source and len(geometry.inlier_matches):
            db.write_two_view_geometry(model_from_source[id1], model_from_source[id2], geometry)
            count += 1
    return count


_FOREIGN_FEATURES = (
    "the database holds another tool's keypoints without descriptors, which our SIFT cannot be matched to: "
    "register with the features that tool made, or give the model's images (--model-images) so that "
    "descriptors are computed at the model's 2D points"
)


def _no_features_reason(
    rec: pycolmap.Reconstruction,
    missing: list[int],
    has_database: bool,
    model_image_dir: Path | None,
    foreign: bool,
) -> str:
    """Why none of the model images got features (``missing``: all of them), for the error."""
    absent = [
        rec.images[i].name
        for i in missing
        if model_image_dir is not None and not (Path(model_image_dir) / rec.images[i].name).is_file()
    ]
    if not has_database and model_image_dir is None:
        return "give the model's database or its image folder"
    if absent:
        return f"{len(absent)} of the model's {len(missing)} images are not in {model_image_dir} (e.g. {absent[0]})"
    if foreign:
        return _FOREIGN_FEATURES
    return "neither the database nor the image folder provided them"


def build_working_database(
    rec: pycolmap.Reconstruction,
    database_path: Path | None,
    model_image_dir: Path | None,
    working: Path,
    features: FeaturesConfig,
    config: RegisterConfig,
) -> set[int]:
    """Write the model's registered images with features into the new database ``working``.

    Returns the ids of the model images that have descriptors (the possible candidates).
    """
    image_ids = sorted(rec.reg_image_ids())
    found: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    source = None
    if database_path is not None:
        # pycolmap writes to a database file whenever it opens it (even just to read), so the
        # user's file is only ever copied, with its write-ahead log if one is pending.
        copy = working.with_name("model.db")
        shutil.copyfile(database_path, copy)
        wal = Path(f"{database_path}-wal")
        if wal.is_file():
            shutil.copyfile(wal, Path(f"{copy}-wal"))
        source = pycolmap.Database.open(copy)
    model_from_source: dict[int, int] = {}
    try:
        if source is not None:
            ids = _image_ids_by_name(source)
            for image_id in image_ids:
                image = rec.images[image_id]
                stored = _features_from_database(source, ids.get(image.name), points2D_xy(image))
                if stored is not None:
                    found[image_id] = stored
                    model_from_source[ids[image.name]] = image_id
            logger.info("features of %d of %d model images from %s", len(found), len(image_ids), database_path)
        missing = [i for i in image_ids if i not in found]
        foreign = source is not None and holds_keypoints_only(copy)
        if missing and model_image_dir is not None:
            scratch = working.with_name("model_features.db")
            found.update(_extract_model_features(rec, missing, model_image_dir, features, config, scratch))
        elif missing:
            if foreign:
                advice = _FOREIGN_FEATURES
            else:
                held = "" if source is None else f"the database {database_path} does not hold their 2D points; "
                advice = f"{held}pass the model's image folder to extract them"
            logger.warning("%d model images have no features: %s", len(missing), advice)
        if not found:
            reason = _no_features_reason(rec, missing, source is not None, model_image_dir, foreign)
            raise PipelineError(f"no features for any model image: {reason}")
        with pycolmap.Database.open(working) as db:
            _write_model_entities(db, rec, image_ids)
            for image_id in image_ids:
                if image_id in found:
                    keypoints, descriptors = found[image_id]
                else:  # zero descriptors: the image keeps its 2D points but never matches
                    keypoints = np.zeros((rec.images[image_id].num_points2D(), 6), dtype=np.float32)
                    keypoints[:, :2] = points2D_xy(rec.images[image_id])
                    descriptors = np.zeros((len(keypoints), 128), dtype=np.uint8)
                db.write_keypoints(image_id, np.asarray(keypoints, dtype=np.float32))
                db.write_descriptors(
                    image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, descriptors)
                )
            if source is not None:
                count = _copy_model_geometries(source, db, model_from_source)
                logger.info("copied the verified matches of %d model image pairs", count)
    finally:
        if source is not None:
            source.close()
    return set(found)


def import_new_images(paths: Sequence[Path], working: Path, features: FeaturesConfig) -> dict[str, int]:
    """Import and extract the new images (one camera each); name → image id of those with features."""
    by_dir: dict[Path, list[str]] = {}
    for path in paths:
        by_dir.setdefault(path.parent, []).append(path.name)
    per_image = dataclasses.replace(features, camera_mode="per_image")
    for directory, names in by_dir.items():
        try:
            extract_features(directory, working, per_image, names)
        except PipelineError as error:  # none of these had features: reported per image below
            logger.warning("%s", error)
    with pycolmap.Database.open(working) as db:
        return {
            image.name: image.image_id
            for image in db.read_all_images()
            if db.exists_keypoints(image.image_id) and db.num_keypoints_for_image(image.image_id) > 0
        }
