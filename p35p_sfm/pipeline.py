"""The main job: a folder of images in, COLMAP models out.

Steps: features → matching → mapper → outputs. Output layout of ``OUT_DIR``::

    database.db              features, matches, two-view geometries (reused by later runs)
    sparse/<k>/              COLMAP binary model k (largest first) and its points.ply
    clusters/<name>-<key>/   partitioned mapping (``mapper.partition``): each cluster's models,
                             kept so that a rerun maps only the clusters missing
    summary.json             images registered, per-image focal and inliers, timings per stage

Every model, point cloud and report is written under a temporary name, and ``sparse/``
and ``summary.json`` are renamed into place together, so an interrupted run leaves the
previous output intact (and a later run tidies up after one that was killed). The database
is SQLite, safe to kill; the next run with it goes on from the work it holds.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import pycolmap

from .config import Config
from .errors import PipelineError
from .events import Event, ImageRegistered, ModelFinished, ModelsJoined, Observer, UnregisteredRetried
from .export import write_model_set
from .features import Progress, holds_keypoints_only, keypoint_counts, list_images
from .io import atomic_outputs, json_text, recover_interrupted
from .mapper import FocalReport, run_mapper
from .parallel import (
    extract_features_parallel,
    map_partitioned,
    match_features_parallel,
    partition_wanted,
    ray_session,
)

logger = logging.getLogger(__name__)


@dataclass
class RegistrationStats:
    """What registration reported for one image."""

    estimator: str
    num_matches: int
    num_inliers: int
    focal_at_registration: float


class RegistrationLog:
    """Observer keeping the last registration report of each image, the σ of its focal
    length in the finished model, by name, and the attempts to join models."""

    def __init__(self) -> None:
        self.by_name: dict[str, RegistrationStats] = {}
        self.focal_sigma: dict[str, float] = {}
        self.joins: list[dict[str, Any]] = []
        self.retried: list[dict[str, Any]] = []

    def __call__(self, event: Event) -> None:
        if isinstance(event, ModelFinished):
            rec = event.reconstruction
            for image_id in rec.reg_image_ids():
                image = rec.images[image_id]
                if image.camera_id in event.focal_sigmas:
                    self.focal_sigma[image.name] = event.focal_sigmas[image.camera_id]
        elif isinstance(event, ModelsJoined):
            self.joins.append({"models": list(event.model_indices), **event.report})
        elif isinstance(event, UnregisteredRetried):
            self.retried.append(
                {"model": event.model_index, "tried": list(event.tried), "registered": list(event.registered)}
            )
        elif isinstance(event, ImageRegistered):
            name = event.reconstruction.images[event.image_id].name
            self.by_name[name] = RegistrationStats(
                event.estimator, int(len(event.inlier_mask)), int(event.inlier_mask.sum()), float(event.focal_length)
            )


@dataclass
class ReconstructionSummary:
    """The result of :func:`reconstruct`, as written to ``summary.json``."""

    image_dir: str
    output_dir: str
    num_images: int
    models: list[dict[str, Any]] = field(default_factory=list)
    unregistered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # files in the folder without features (see the log)
    #: Attempts to join two models (build indices, joined or why not, correspondences, Sim(3)).
    joined: list[dict[str, Any]] = field(default_factory=list)
    #: The images no model held, tried once more against a joined model (its index, which, which registered).
    retried: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    partition: dict[str, Any] | None = None  # partitioned mapping's clusters and merge (PartitionReport)

    @property
    def num_registered(self) -> int:
        return sum(m["num_registered"] for m in self.models)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "num_registered": self.num_registered}


def _model_report(model: pycolmap.Reconstruction, log: RegistrationLog, flag_ratio: float) -> dict[str, Any]:
    images = []
    for image_id in sorted(model.reg_image_ids()):
        image = model.images[image_id]
        camera = model.cameras[image.camera_id]
        stats = log.by_name.get(image.name)
        focal = FocalReport.of(camera.mean_focal_length(), log.focal_sigma.get(image.name), flag_ratio)
        images.append(
            {
                "name": image.name,
                "camera_model": camera.model.name,
                **focal.to_json(),
                "extra_params": [float(camera.params[i]) for i in camera.extra_params_idxs()],
                "width": camera.width,
                "height": camera.height,
                "num_observations": image.num_points3D,
                **({} if stats is None else asdict(stats)),
            }
        )
    return {
        "num_registered": model.num_reg_images(),
        "num_points3D": model.num_points3D(),
        "mean_reprojection_error": float(model.compute_mean_reprojection_error()),
        "focal_sigma_flag_ratio": flag_ratio,
        "focal_flagged": [image["name"] for image in images if image["focal_flagged"]],
        "images": images,
    }


def reconstruct(
    image_dir: Path,
    output_dir: Path,
    config: Config,
    *,
    database_path: Path | None = None,
    observers: Sequence[Observer] = (),
    progress: Progress | None = None,
) -> ReconstructionSummary:
    """Reconstruct the images in ``image_dir`` into ``output_dir`` (layout in the module docstring).

    Args:
        image_dir: the photos.
        output_dir: created if missing; an existing database there is reused.
        config: the whole run's settings (validated already).
        database_path: use this database instead of ``output_dir/database.db``.
        observers: receive the mapper's events (progress bars, rerun recorder).
        progress: called as ``progress(done, total)`` during feature extraction.

    Raises:
        PipelineError: no usable images, or nothing could be reconstructed.
    """
    image_dir, output_dir = Path(image_dir), Path(output_dir)
    if not image_dir.is_dir():
        raise PipelineError(f"image folder not found: {image_dir}")
    created = not output_dir.exists()
    output_dir.mkdir(parents=True, exist_ok=True)
    database_path = Path(database_path) if database_path else output_dir / "database.db"
    for target in (output_dir / "sparse", output_dir / "summary.json"):
        recover_interrupted(target)  # a previous run killed while writing
    timings: dict[str, float] = {}
    if holds_keypoints_only(database_path):
        # Another tool's database (keypoints and matches, no descriptors): mapped as it is.
        names = sorted(name for name, count in keypoint_counts(database_path).items() if count > 0)
        logger.info(
            "%s holds keypoints without descriptors (another tool's database): mapping its %d images "
            "without extracting or matching",
            database_path,
            len(names),
        )
    else:
        names = _extract_and_match(image_dir, output_dir, database_path, config, progress, created, timings)

    log = RegistrationLog()
    start = time.perf_counter()
    models, partition = _map(database_path, image_dir, output_dir, config, len(names), [log, *observers])
    timings["mapping"] = time.perf_counter() - start
    if not models:
        raise PipelineError(
            f"no model could be built from {len(names)} images (no image pair with enough verified matches)"
        )

    start = time.perf_counter()
    registered = {models[k].images[i].name for k in range(len(models)) for i in models[k].reg_image_ids()}
    summary = ReconstructionSummary(
        image_dir=str(image_dir),
        output_dir=str(output_dir),
        num_images=len(names),
        models=[_model_report(m, log, config.mapper.focal_sigma_flag_ratio) for m in models],
        unregistered=sorted(set(names) - registered),
        skipped=sorted(set(list_images(image_dir, database_path)) - set(names)),
        joined=log.joins,
        retried=log.retried,
        timings=timings,
        partition=partition,
    )
    # The models and their summary replace the previous ones together.
    with atomic_outputs() as outputs:
        write_model_set(models, outputs.path(output_dir / "sparse", directory=True), config.export)
        timings["writing"] = time.perf_counter() - start
        outputs.path(output_dir / "summary.json").write_text(json_text(summary.to_json()))
    return summary


def _map(
    database_path: Path,
    image_dir: Path,
    output_dir: Path,
    config: Config,
    num_images: int,
    observers: Sequence[Observer],
) -> tuple[list[pycolmap.Reconstruction], dict[str, Any] | None]:
    """The models of the database, in one process or partitioned (``mapper.partition``), and the
    partition's report (None in one process)."""
    if not partition_wanted(config.mapper, num_images):
        return run_mapper(database_path, image_dir, config.mapper, observers), None
    # The clusters run on Ray whatever parallel.backend says: a session started here ends here.
    with ray_session(replace(config.parallel, backend="ray")):
        models, report = map_partitioned(
            database_path, image_dir, config.mapper, config.parallel, output_dir / "clusters", observers
        )
    return models, report.to_json()


def _extract_and_match(
    image_dir: Path,
    output_dir: Path,
    database_path: Path,
    config: Config,
    progress: Progress | None,
    created: bool,
    timings: dict[str, float],
) -> list[str]:
    """Features and matching into ``database_path``; the names of the images with features.

    One Ray session for both fanned-out steps, ended before the mapper: its start is timed with
    the features, its end with the matching.
    """
    start = time.perf_counter()
    try:
        with ray_session(config.parallel):
            names = extract_features_parallel(
                image_dir, database_path, config.features, config.parallel, progress=progress
            )
            timings["features"] = time.perf_counter() - start
            if len(names) < 2:
                raise PipelineError(f"need at least 2 images with features in {image_dir}, found {len(names)}")
            start = time.perf_counter()
            match_features_parallel(database_path, config.matching, config.parallel, image_dir)
    except BaseException:
        # Leave no half-made output directory behind, unless it holds features worth reusing
        # (an interrupted first run goes on from them next time).
        if created and not _has_features(database_path, output_dir):
            shutil.rmtree(output_dir, ignore_errors=True)
        raise
    timings["matching"] = time.perf_counter() - start
    return names


def _has_features(database_path: Path, output_dir: Path) -> bool:
    """Whether ``database_path`` lies in ``output_dir`` and holds features of some image."""
    try:
        if not database_path.is_file() or output_dir.resolve() not in database_path.resolve().parents:
            return False
        return any(count > 0 for count in keypoint_counts(database_path).values())
    except Exception:  # noqa: BLE001 - a database that cannot be read in any way holds nothing to keep
        return False


def _partition_lines(partition: dict[str, Any]) -> list[str]:
    """The partitioned mapping's account: clusters, what was left apart, focal disagreements."""
    clusters = partition["clusters"]
    lines = [
        f"partitioned: {len(clusters)} clusters ("
        + ", ".join(f"{c['name']} {'+'.join(map(str, c['models'])) or 'failed'}" for c in clusters)
        + f"), {len(partition['merge']['joined'])} joined"
    ]
    lines += [f"  left apart: {entry['model']} ({entry['reason']})" for entry in partition["merge"]["apart"]]
    if partition["failed"]:
        lines.append(
            f"  failed: {', '.join(partition['failed'])}; {len(partition['recovered'])} of their "
            f"{len(partition['retried'])} images registered against the merged model"
        )
    for d in partition["merge"]["focal_disagreements"]:
        lines.append(
            f"  focal of {d['image']}: {d['focal_kept']:.1f} ({d['kept_from']}) kept, "
            f"{d['focal_other']:.1f} ({d['other']}) differs by {100 * d['relative']:.1f} %"
        )
    return lines


def format_summary(summary: ReconstructionSummary) -> str:
    """A one-screen account of a reconstruction."""
    lines = [
        f"registered {summary.num_registered} of {summary.num_images} images in {len(summary.models)} model(s)",
    ]
    for k, model in enumerate(summary.models):
        lines.append(
            f"model {k}: {model['num_registered']} images, {model['num_points3D']} points, "
            f"mean reprojection error {model['mean_reprojection_error']:.2f} px"
        )
        lines.append(f"  {'image':<28} {'focal':>9} {'σ_f':>7} {'σ_f/f':>7} {'estimator':>12} {'inliers':>9}")
        for image in model["images"]:
            inliers = f"{image['num_inliers']}/{image['num_matches']}" if "num_inliers" in image else "-"
            sigma, ratio = image.get("focal_sigma"), image.get("focal_sigma_ratio")
            sigma_text = f"{sigma:7.1f}" if sigma is not None else f"{'-':>7}"
            ratio_text = f"{100 * ratio:6.2f}%" if ratio is not None else f"{'-':>7}"
            lines.append(
                f"  {image['name'][:28]:<28} {image['focal_length']:9.1f} {sigma_text} {ratio_text} "
                f"{image.get('estimator', '-'):>12} {inliers:>9}"
                + ("  ! focal poorly determined" if image.get("focal_flagged") else "")
            )
        if model.get("focal_flagged"):
            lines.append(
                f"  focal length poorly determined (σ_f/f > {100 * model['focal_sigma_flag_ratio']:.1f} %): "
                + ", ".join(model["focal_flagged"])
            )
    for join in summary.joined:
        models = " and ".join(str(k) for k in join["models"])
        lines.append(
            f"models {models} joined ({join['num_inliers']} + {join['num_2d3d_inliers']} Sim(3) inliers of "
            f"{join['num_correspondences']} 3D-3D + {join['num_2d3d_correspondences']} 2D-3D correspondences)"
            if join["joined"]
            else f"models {models} left apart: {join['reason']}"
        )
    for retry in summary.retried:
        lines.append(
            f"images no model held, tried again against model {retry['model']}: "
            f"{len(retry['registered'])} of {len(retry['tried'])} registered"
        )
    if summary.partition:
        lines.extend(_partition_lines(summary.partition))
    if summary.unregistered:
        lines.append(f"not registered: {', '.join(summary.unregistered)}")
    if summary.skipped:
        lines.append(f"skipped (unreadable, too small or without features): {', '.join(summary.skipped)}")
    lines.append("time: " + ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in summary.timings.items()))
    lines.append(f"output: {summary.output_dir}")
    return "\n".join(lines)
