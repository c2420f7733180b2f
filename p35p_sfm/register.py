"""Register new photos of unknown focal length into an existing model: ``p35p-sfm register``.

The model (ours or COLMAP's) is never modified: a copy is extended. Steps:

1. A working database is built from the model: its cameras, rigs, frames and registered
   images under their own ids, each image's keypoints exactly its 2D points (so the model's
   tracks index them). Descriptors come from the model's database when it holds the same
   keypoints; otherwise SIFT is run on the model images and each new keypoint lends its
   descriptor to the model 2D point it falls on (within ``association_max_error``).
2. The new images are imported with a camera of their own and get SIFT features.
3. Each new image is matched (with geometric verification) against candidate model images:
   all of them for small models, the most similar ones by retrieval for large ones
   (a ``pycolmap.VisualIndex`` trained on the model's own descriptors).
4. The mapper's registration step (:func:`p35p_sfm.mapper.register_image`) finds the 2D-3D
   correspondences through the model's tracks and estimates pose and focal with P3.5P
   LO-RANSAC; then new points are triangulated and an optional local bundle adjustment runs.

An image that does not belong (another scene, too few inliers) is reported as not registered
and never enters the model.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import cv2
import numpy as np
import pycolmap

from .errors import PipelineError
from .events import ModelFinished, Observer, notify
from .export import ExportConfig, write_model_set
from .features import FeaturesConfig, extract_features
from .io import atomic_outputs, atomic_path, json_text, load_model
from .mapper import (
    EXIF_FOCAL_MODES,
    MapperConfig,
    MappingSession,
    adjust_local_bundle,
    find_2d3d_correspondences,
    register_image,
)
from .matching import MatchingConfig

logger = logging.getLogger(__name__)

__all__ = [
    "RegisterConfig",
    "ImageResult",
    "RegisterResult",
    "register_images",
    "register_into",
    "write_outputs",
    "expand_images",
]


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of registration into an existing model (config section ``[register]``)."""

    # EXIF focal of the new images: "ignore" (P3.5P, the default: a crop or a digital zoom
    # keeps the EXIF focal in mm but changes it in pixels), "soft" (P3.5P with the EXIF
    # focal as prior) or "trust" (focal fixed, calibrated pose).
    exif_focal: Literal["ignore", "soft", "trust"] = "ignore"
    local_bundle_adjustment: bool = True  # refine each new image with its neighbours
    retrieval_min_images: int = 50  # models with more registered images use retrieval
    retrieval_num_images: int = 20  # model images each new image is matched with, by retrieval
    retrieval_num_visual_words: int = 1024  # vocabulary trained on the model (time grows with it)
    association_max_error: float = 1.5  # px at SIFT's resolution: fresh keypoint ↔ model 2D point

    def __post_init__(self) -> None:
        if self.exif_focal not in EXIF_FOCAL_MODES:
            raise ValueError(f"exif_focal must be one of {EXIF_FOCAL_MODES}, got {self.exif_focal!r}")
        for name in ("retrieval_min_images", "retrieval_num_images", "retrieval_num_visual_words"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.association_max_error > 0:
            raise ValueError(f"association_max_error must be positive, got {self.association_max_error}")


@dataclass
class ImageResult:
    """What happened to one new image."""

    name: str
    path: str
    registered: bool
    reason: str = ""  # why it is not registered; "" when it is
    image_id: int | None = None  # in the returned model (registered images) or the working database
    estimator: str = ""  # "p35p" (focal estimated) or "p3p" (EXIF focal trusted)
    num_matched_images: int = 0  # model images with verified matches
    num_correspondences: int = 0  # 2D-3D correspondences through the model's tracks
    num_inliers: int = 0
    focal_length: float | None = None  # pixels, after refinement
    mean_reprojection_error: float | None = None  # pixels, over the image's observations
    num_observations: int = 0  # 2D points of the image in the final model
    #: The 2D-3D correspondences the estimator saw, (N, 2) pixels and (N, 3) model coordinates
    #: (3D as they were before this image joined; for benchmarks, not written to JSON).
    points2D: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    def to_json(self) -> dict[str, Any]:
        return {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("points2D", "points3D")
        }


@dataclass
class RegisterResult:
    """The result of :func:`register_images`: per-image outcomes and the extended model."""

    reconstruction: pycolmap.Reconstruction  # a new model: the input one plus the registered images
    images: list[ImageResult]  # in the order the images were given
    num_model_images: int  # registered images of the input model
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def num_registered(self) -> int:
        return sum(image.registered for image in self.images)

    def to_json(self) -> dict[str, Any]:
        rec = self.reconstruction
        return {
            "num_images": len(self.images),
            "num_registered": self.num_registered,
            "model": {
                "num_images_before": self.num_model_images,
                "num_images_after": rec.num_reg_images(),
                "num_points3D": rec.num_points3D(),
                "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
            },
            "images": [image.to_json() for image in self.images],
            "timings": self.timings,
        }

    def format_table(self) -> str:
        """One line per image and a summary, for a terminal."""
        width = max([len("image")] + [len(image.name) for image in self.images])
        lines = [f"{'image':<{width}}  reg    inliers     focal  reproj px  reason"]
        for image in self.images:
            inliers = f"{image.num_inliers}/{image.num_correspondences}" if image.num_correspondences else "-"
            focal = f"{image.focal_length:9.1f}" if image.registered and image.focal_length else f"{'-':>9}"
            error = f"{image.mean_reprojection_error:9.2f}" if image.mean_reprojection_error is not None else f"{'-':>9}"
            lines.append(
                f"{image.name:<{width}}  {'yes' if image.registered else ' no'}  {inliers:>9}  {focal}  {error}"
                f"  {image.reason}"
            )
        rec = self.reconstruction
        lines.append(
            f"registered {self.num_registered} of {len(self.images)} images; model: "
            f"{self.num_model_images} → {rec.num_reg_images()} images, {rec.num_points3D()} points"
        )
        lines.append("time: " + ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in self.timings.items()))
        return "\n".join(lines)


# --------------------------------------------------------------------------- working database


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


def _model_xy(image: pycolmap.Image) -> np.ndarray:
    return np.array([p.xy for p in image.points2D], dtype=np.float64).reshape(-1, 2)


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
        logger.warning("%d model images not found in %s (e.g. %s): they cannot serve as candidates",
                       len(missing), image_dir, missing[0])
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
                _model_xy(image),
                db.read_keypoints(stored_id),
                db.read_descriptors(stored_id).data,
                config.association_max_error * scale,
            )
            result[image_id] = (keypoints, descriptors)
            logger.info(
                "%s: %d of %d model 2D points (%d of %d with 3D points) got a descriptor",
                image.name, int(descriptors.any(axis=1).sum()), len(descriptors),
                int(descriptors[image.get_observation_point2D_idxs()].any(axis=1).sum()), image.num_points3D,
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


def _build_working_database(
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
                stored = _features_from_database(source, ids.get(image.name), _model_xy(image))
                if stored is not None:
                    found[image_id] = stored
                    model_from_source[ids[image.name]] = image_id
            logger.info("features of %d of %d model images from %s", len(found), len(image_ids), database_path)
        missing = [i for i in image_ids if i not in found]
        if missing and model_image_dir is not None:
            scratch = working.with_name("model_features.db")
            found.update(_extract_model_features(rec, missing, model_image_dir, features, config, scratch))
        elif missing:
            hint = "" if source is None else f" (the database {database_path} does not hold their 2D points)"
            logger.warning(
                "%d model images have no features%s; pass the model's image folder to extract them",
                len(missing), hint,
            )
        if not found:
            absent = [rec.images[i].name for i in missing if model_image_dir is not None
                      and not (Path(model_image_dir) / rec.images[i].name).is_file()]
            if source is None and model_image_dir is None:
                reason = "give the model's database or its image folder"
            elif absent:
                reason = (f"{len(absent)} of the model's {len(image_ids)} images are not in {model_image_dir} "
                          f"(e.g. {absent[0]})")
            else:
                reason = "neither the database nor the image folder provided them"
            raise PipelineError(f"no features for any model image: {reason}")
        with pycolmap.Database.open(working) as db:
            _write_model_entities(db, rec, image_ids)
            for image_id in image_ids:
                if image_id in found:
                    keypoints, descriptors = found[image_id]
                else:  # zero descriptors: the image keeps its 2D points but never matches
                    keypoints = np.zeros((rec.images[image_id].num_points2D(), 6), dtype=np.float32)
                    keypoints[:, :2] = _model_xy(rec.images[image_id])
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


def _import_new_images(
    paths: Sequence[Path], working: Path, features: FeaturesConfig
) -> dict[str, int]:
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


# --------------------------------------------------------------------------- candidates and matching


def _retrieve_candidates(
    working: Path,
    model_ids: Sequence[int],
    new_ids: Sequence[int],
    config: RegisterConfig,
    num_threads: int,
    scratch_dir: Path,
) -> dict[int, list[int]]:
    """The most similar model images of each new image, by a visual index trained on the model."""
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(working) as db:
        per_image = [db.read_descriptors(i).data for i in model_ids]
    training = np.concatenate([d[d.any(axis=1)] for d in per_image]).astype(np.float32)
    # About 50 training descriptors per word: enough for k-means, whose time grows with both.
    num_words = max(16, min(config.retrieval_num_visual_words, len(training) // 50))
    if len(training) > 50 * num_words:
        training = training[rng.choice(len(training), 50 * num_words, replace=False)]
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = num_words
    build.num_iterations = 10
    build.num_rounds = 1
    build.num_threads = num_threads
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, training))
    index_path = scratch_dir / "visual_index.bin"
    index.write(index_path)
    logger.info("visual index of %d words trained on %d model descriptors", index.num_visual_words(), len(training))

    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = index_path
    # The database also holds the other new images: ask for enough to keep the wanted number.
    options.num_images = config.retrieval_num_images + len(new_ids)
    options.num_threads = num_threads
    model = set(model_ids)
    candidates: dict[int, list[int]] = {i: [] for i in new_ids}
    with pycolmap.Database.open(working) as db:
        generator = pycolmap.VocabTreePairGenerator(options, db, list(new_ids))
        for id1, id2 in generator.all_pairs():
            for query, other in ((id1, id2), (id2, id1)):
                if query in candidates and other in model and len(candidates[query]) < config.retrieval_num_images:
                    if other not in candidates[query]:
                        candidates[query].append(other)
    for query, found in candidates.items():
        logger.info("image %d: %d candidates by retrieval (ids %s)", query, len(found), found)
    return candidates


def _match_pairs(working: Path, pairs: Sequence[tuple[str, str]], matching: MatchingConfig, scratch_dir: Path) -> None:
    """Match and verify the given image pairs (by name) on the CPU."""
    # pycolmap reads the pair list as whitespace-separated names: images whose names hold
    # whitespace are renamed in the working database while it matches, then named back.
    spaced = {name for pair in pairs for name in pair if any(c.isspace() for c in name)}
    images: dict[str, pycolmap.Image] = {}
    aliases: dict[str, str] = {}
    if spaced:
        with pycolmap.Database.open(working) as db:
            images = {image.name: image for image in db.read_all_images()}
            aliases = {name: f"p35p-alias-{images[name].image_id}" for name in spaced}
            _rename_images(db, images, aliases)
    pairs_path = scratch_dir / "pairs.txt"
    pairs_path.write_text("".join(f"{aliases.get(a, a)} {aliases.get(b, b)}\n" for a, b in pairs))
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = matching.num_threads
    options.use_gpu = False
    try:
        pycolmap.match_image_pairs(
            working,
            options,
            pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
            pycolmap.TwoViewGeometryOptions(),
            device=pycolmap.Device.cpu,
        )
    finally:
        if aliases:
            with pycolmap.Database.open(working) as db:
                _rename_images(db, {alias: images[name] for name, alias in aliases.items()},
                               {alias: name for name, alias in aliases.items()})


def _rename_images(db: pycolmap.Database, images: dict[str, pycolmap.Image], new_names: dict[str, str]) -> None:
    """Give the database images ``images[old]`` the names ``new_names[old]``."""
    for old, new in new_names.items():
        image = images[old]
        image.name = new
        db.update_image(image)


# --------------------------------------------------------------------------- registration


def _mean_reprojection_error(rec: pycolmap.Reconstruction, image_id: int) -> float | None:
    image = rec.images[image_id]
    idxs = image.get_observation_point2D_idxs()
    if not idxs:
        return None
    camera = rec.cameras[image.camera_id]
    pose = image.cam_from_world()
    points2D = image.points2D
    xy = np.array([points2D[i].xy for i in idxs])
    xyz = np.array([rec.points3D[points2D[i].point3D_id].xyz for i in idxs])
    projected = camera.img_from_cam(xyz @ pose.rotation.matrix().T + pose.translation)
    return float(np.mean(np.linalg.norm(projected - xy, axis=1)))


def _register_one(
    session: MappingSession, image_id: int, config: RegisterConfig, result: ImageResult
) -> None:
    """Register one new image (the mapper also triangulates it and tells the observers), adjust it; fills ``result``."""
    rec = session.reconstruction
    mapper = session.config
    point2D_idxs, point3D_ids = find_2d3d_correspondences(session, image_id)
    result.points2D = session.keypoints(image_id)[point2D_idxs]
    result.points3D = np.array([rec.points3D[int(i)].xyz for i in point3D_ids]).reshape(-1, 3)
    outcome = register_image(session, image_id)
    result.estimator = outcome.estimator
    result.num_correspondences = outcome.num_correspondences
    result.num_inliers = outcome.num_inliers
    if not outcome.registered:
        result.reason = outcome.reason
        return
    if config.local_bundle_adjustment:
        adjust_local_bundle(session, image_id)
    image = rec.images[image_id]
    camera = rec.cameras[image.camera_id]
    # Bundle adjustment may pull a weakly constrained camera somewhere implausible: such an
    # image leaves again rather than stay with a wrong pose.
    if camera.has_bogus_params(mapper.min_focal_ratio, mapper.max_focal_ratio, mapper.max_extra_param):
        session.observation_manager.deregister_frame(image.frame_id)
        result.reason = f"implausible camera after bundle adjustment ({camera.params_to_string()})"
        return
    result.registered = True
    result.reason = ""


def register_images(
    reconstruction: pycolmap.Reconstruction,
    database_path: Path | None,
    image_paths: Sequence[Path],
    *,
    model_image_dir: Path | None = None,
    config: RegisterConfig | None = None,
    features: FeaturesConfig | None = None,
    matching: MatchingConfig | None = None,
    mapper: MapperConfig | None = None,
    database_out: Path | None = None,
    observers: Sequence[Observer] = (),
) -> RegisterResult:
    """Register new images (of unknown focal length) into a copy of ``reconstruction``.

    Args:
        reconstruction: the model; it is not modified.
        database_path: the model's feature/match database, or None. Only read: its features
            are reused for the model images whose keypoints are exactly their 2D points,
            and its verified matches between those images.
        image_paths: the new images; each is known by its file name.
        model_image_dir: the model's images, for features the database does not provide.
        config, features, matching, mapper: settings of the steps (defaults when None).
            ``config.exif_focal`` replaces ``mapper.exif_focal`` for the new images.
        database_out: keep the working database (model images and new ones, with their
            matches) here, written atomically; it matches the returned model's ids.
        observers: receive :class:`~p35p_sfm.events.ImageRegistered` for each registered
            image, the local bundle adjustments, and :class:`~p35p_sfm.events.ModelFinished`.

    Returns:
        Per-image results in the order given, and the new model (the input one plus the
        registered images with their own cameras and the points triangulated from them).

    Raises:
        PipelineError: no images, duplicate names, a model without registered images, a
            missing database, or no features for any model image.
    """
    config = config or RegisterConfig()
    features = features or FeaturesConfig()
    matching = matching or MatchingConfig()
    mapper = dataclasses.replace(mapper or MapperConfig(), exif_focal=config.exif_focal)
    paths = [Path(p) for p in image_paths]
    if not paths:
        raise PipelineError("no images to register")
    names = [p.name for p in paths]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise PipelineError(f"several new images are named {', '.join(duplicates)}: names must be unique")
    if reconstruction.num_reg_images() == 0 or reconstruction.num_points3D() == 0:
        raise PipelineError("the model has no registered images or no 3D points")
    if database_path is not None and not Path(database_path).is_file():
        raise PipelineError(f"database not found: {database_path}")
    if database_out is not None and database_path is not None and Path(database_out).resolve() == Path(database_path).resolve():
        raise PipelineError(f"the working database would overwrite the input database {database_path}")
    if model_image_dir is not None and not Path(model_image_dir).is_dir():
        raise PipelineError(f"model image folder not found: {model_image_dir}")

    pycolmap.set_random_seed(mapper.seed)
    timings: dict[str, float] = {}
    results = [ImageResult(name=p.name, path=str(p), registered=False) for p in paths]
    rec = pycolmap.Reconstruction(reconstruction)
    # Unregistered images of the model play no part (and the output holds only registered ones).
    rec.tear_down()
    model_names = {image.name for image in rec.images.values()}
    todo = []
    for path, result in zip(paths, results):
        if result.name in model_names:
            result.reason = "already in the model"
        elif not path.is_file():
            result.reason = "file not found"
        else:
            todo.append(result)

    if not todo:
        notify(observers, ModelFinished(rec, 0))
        return RegisterResult(rec, results, reconstruction.num_reg_images(), timings)
    with tempfile.TemporaryDirectory(prefix="p35p-register-") as scratch_name:
        scratch = Path(scratch_name)
        working = scratch / "database.db"
        start = time.perf_counter()
        model_ids = _build_working_database(rec, database_path, model_image_dir, working, features, config)
        timings["model_features"] = time.perf_counter() - start

        start = time.perf_counter()
        new_ids = _import_new_images([Path(result.path) for result in todo], working, features)
        for result in todo:
            result.image_id = new_ids.get(result.name)
            if result.image_id is None:
                result.reason = "no features (unreadable, too small or blank image)"
        todo = [result for result in todo if result.image_id is not None]
        timings["features"] = time.perf_counter() - start

        if todo:
            start = time.perf_counter()
            query_ids = [result.image_id for result in todo]
            if len(model_ids) > config.retrieval_min_images:
                candidates = _retrieve_candidates(
                    working, sorted(model_ids), query_ids, config, matching.num_threads, scratch
                )
                timings["retrieval"] = time.perf_counter() - start
            else:
                candidates = {i: sorted(model_ids) for i in query_ids}
            start = time.perf_counter()
            name_of = {i: rec.images[i].name for i in model_ids} | {r.image_id: r.name for r in todo}
            pairs = [(name_of[q], name_of[c]) for q in query_ids for c in candidates[q]]
            _match_pairs(working, pairs, matching, scratch)
            timings["matching"] = time.perf_counter() - start

            start = time.perf_counter()
            _register_all(rec, working, todo, model_ids, config, mapper, observers)
            timings["registration"] = time.perf_counter() - start
        else:
            notify(observers, ModelFinished(rec, 0))

        if database_out is not None:
            with atomic_path(Path(database_out)) as tmp:
                shutil.copyfile(working, tmp)
    return RegisterResult(rec, results, reconstruction.num_reg_images(), timings)


def _register_all(
    rec: pycolmap.Reconstruction,
    working: Path,
    todo: list[ImageResult],
    model_ids: set[int],
    config: RegisterConfig,
    mapper: MapperConfig,
    observers: Sequence[Observer],
) -> None:
    """Register the matched new images into ``rec``, retrying failed ones while others join."""
    names = {rec.images[i].name for i in rec.reg_image_ids()} | {result.name for result in todo}
    with pycolmap.Database.open(working) as db:
        cache = pycolmap.DatabaseCache.create(
            db, pycolmap.DatabaseCacheOptions(min_num_matches=mapper.min_num_matches, image_names=names, load_all_images=True)
        )
    session = MappingSession(cache, mapper, observers)
    session.begin_model(rec)
    graph = session.correspondence_graph
    for result in todo:
        result.num_matched_images = sum(
            graph.num_matches_between_images(result.image_id, other) > 0 for other in model_ids
        )
        if result.num_matched_images == 0:
            result.reason = "no verified matches with the model's images"
    pending = [result for result in todo if result.num_matched_images > 0]
    # Images that fail may succeed once others have added their points: retry while any joins.
    while pending:
        for result in pending:
            _register_one(session, result.image_id, config, result)
        still = [result for result in pending if not result.registered]
        if len(still) == len(pending):
            break
        pending = still
    session.end_model(discard=False)
    for result in todo:
        if not result.registered:
            continue
        image = rec.images[result.image_id]
        camera = rec.cameras[image.camera_id]
        result.focal_length = float(camera.mean_focal_length())
        result.mean_reprojection_error = _mean_reprojection_error(rec, result.image_id)
        result.num_observations = image.num_points3D
        if mapper.extract_colors:
            rec.extract_colors_for_image(result.image_id, str(Path(result.path).parent))
    notify(observers, ModelFinished(rec, 0))


# --------------------------------------------------------------------------- outputs


def write_outputs(result: RegisterResult, output_dir: Path, export: ExportConfig | None = None) -> None:
    """Write ``output_dir/sparse/0`` (the new model, binary, with its points.ply) and
    ``output_dir/register.json``, atomically and together."""
    output_dir = Path(output_dir)
    with atomic_outputs() as outputs:  # the model and its report appear together
        write_model_set([result.reconstruction], outputs.path(output_dir / "sparse", directory=True), export or ExportConfig())
        outputs.path(output_dir / "register.json").write_text(json_text(result.to_json()))


def expand_images(paths: Sequence[Path]) -> list[Path]:
    """The files given, with a folder standing for its (non-hidden) files."""
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files.extend(sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")))
        else:
            files.append(path)
    return files


def register_into(
    model_dir: Path,
    image_paths: Sequence[Path],
    output_dir: Path,
    *,
    database_path: Path | None = None,
    model_image_dir: Path | None = None,
    config: RegisterConfig | None = None,
    features: FeaturesConfig | None = None,
    matching: MatchingConfig | None = None,
    mapper: MapperConfig | None = None,
    export: ExportConfig | None = None,
    observers: Sequence[Observer] = (),
) -> RegisterResult:
    """``p35p-sfm register``: read the model in ``model_dir``, register ``image_paths`` (a folder
    stands for its files) into a copy of it, and write ``output_dir/sparse/0``,
    ``output_dir/register.json`` and ``output_dir/database.db``.

    The input model and database are only read. Raises PipelineError before any work when the
    output would overwrite the input model, or would replace a reconstruction's models (an
    ``output_dir`` holding ``summary.json``); see :func:`register_images` for the rest.
    """
    output_dir, model_dir = Path(output_dir), Path(model_dir)
    # The output replaces OUT/sparse as a whole: it must not hold the input model (or lie in it),
    # nor belong to a reconstruction (summary.json) whose other models it would drop.
    sparse, model = (output_dir / "sparse").resolve(), model_dir.resolve()
    if sparse == model or sparse in model.parents or model in sparse.parents:
        raise PipelineError(f"the output {output_dir / 'sparse'} would overwrite the input model {model_dir}")
    if (output_dir / "summary.json").exists():
        raise PipelineError(
            f"{output_dir} holds a reconstruction (summary.json) whose models the output would replace; "
            "choose another --output"
        )
    result = register_images(
        load_model(model_dir),
        database_path,
        expand_images(image_paths),
        model_image_dir=model_image_dir,
        config=config,
        features=features,
        matching=matching,
        mapper=mapper,
        database_out=output_dir / "database.db",
        observers=observers,
    )
    write_outputs(result, output_dir, export)
    return result
