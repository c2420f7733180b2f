"""The registration of new images into a copy of a model, and its outputs."""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import PipelineError
from ..events import ModelFinished, Observer, notify
from ..export import ExportConfig, write_model_set
from ..features import FeaturesConfig
from ..io import atomic_outputs, atomic_path, json_text, load_model
from ..mapper import (
    FocalReport,
    MapperConfig,
    MappingSession,
    adjust_given_model,
    adjust_local_bundle,
    focal_sigmas,
    register_image,
)
from ..mapper.observations import reprojection_errors
from ..matching import MatchingConfig, match_pairs
from .candidates import retrieve_candidates
from .options import RegisterConfig
from .results import ImageResult, RegisterResult
from .working_database import build_working_database, import_new_images

logger = logging.getLogger(__name__)


def _mean_reprojection_error(rec: pycolmap.Reconstruction, image_id: int) -> float | None:
    errors = reprojection_errors(rec, image_id)
    return float(np.mean(np.linalg.norm(errors, axis=1))) if len(errors) else None


def _register_one(session: MappingSession, image_id: int, config: RegisterConfig, result: ImageResult) -> None:
    """Register one new image (the mapper also triangulates it and tells the observers), adjust it; fills ``result``."""
    outcome = register_image(session, image_id)
    result.points2D, result.points3D = outcome.points2D, outcome.points3D
    result.estimator = outcome.estimator
    result.num_correspondences = outcome.num_correspondences
    result.num_inliers = outcome.num_inliers
    if not outcome.registered:
        result.reason = outcome.reason
        return
    if config.local_bundle_adjustment:
        adjust_local_bundle(session, image_id)
    result.registered = True
    result.reason = ""
    _drop_if_implausible(session, result)


def _drop_if_implausible(session: MappingSession, result: ImageResult) -> None:
    """De-register a registered new image whose camera an adjustment pulled somewhere implausible
    (a weakly constrained one can be): it leaves rather than stay with a wrong pose."""
    config = session.config
    image = session.reconstruction.images[result.image_id]
    camera = image.camera
    if camera.has_bogus_params(config.min_focal_ratio, config.max_focal_ratio, config.max_extra_param):
        session.observation_manager.deregister_frame(image.frame_id)
        result.registered = False
        result.reason = f"implausible camera after bundle adjustment ({camera.params_to_string()})"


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
    _check_inputs(reconstruction, database_path, paths, model_image_dir, database_out)

    pycolmap.set_random_seed(mapper.seed)
    timings: dict[str, float] = {}
    results = [ImageResult(name=p.name, path=str(p), registered=False) for p in paths]
    rec = pycolmap.Reconstruction(reconstruction)
    # Unregistered images of the model play no part (and the output holds only registered ones).
    rec.tear_down()
    todo = _images_to_register(rec, paths, results)
    if not todo:
        notify(observers, ModelFinished(rec, 0))
        return RegisterResult(rec, results, reconstruction.num_reg_images(), timings)
    with tempfile.TemporaryDirectory(prefix="p35p-register-") as scratch_name:
        scratch = Path(scratch_name)
        working = scratch / "database.db"
        start = time.perf_counter()
        model_ids = build_working_database(rec, database_path, model_image_dir, working, features, config)
        timings["model_features"] = time.perf_counter() - start

        start = time.perf_counter()
        todo = _add_new_images(todo, working, features)
        timings["features"] = time.perf_counter() - start

        if todo:
            _match_new_images(rec, working, todo, model_ids, config, matching, scratch, timings)
            start = time.perf_counter()
            _register_all(rec, working, todo, model_ids, config, mapper, observers)
            timings["registration"] = time.perf_counter() - start
        else:
            notify(observers, ModelFinished(rec, 0))

        if database_out is not None:
            with atomic_path(Path(database_out)) as tmp:
                shutil.copyfile(working, tmp)
    return RegisterResult(rec, results, reconstruction.num_reg_images(), timings)


def _check_inputs(
    reconstruction: pycolmap.Reconstruction,
    database_path: Path | None,
    paths: list[Path],
    model_image_dir: Path | None,
    database_out: Path | None,
) -> None:
    """Raise PipelineError before any work on the inputs :func:`register_images` cannot use."""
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
    if (
        database_out is not None
        and database_path is not None
        and Path(database_out).resolve() == Path(database_path).resolve()
    ):
        raise PipelineError(f"the working database would overwrite the input database {database_path}")
    if model_image_dir is not None and not Path(model_image_dir).is_dir():
        raise PipelineError(f"model image folder not found: {model_image_dir}")


def _images_to_register(
    rec: pycolmap.Reconstruction, paths: list[Path], results: list[ImageResult]
) -> list[ImageResult]:
    """The results of the images to register; the others' get their reason (in the model, no file)."""
    model_names = {image.name for image in rec.images.values()}
    todo = []
    for path, result in zip(paths, results):
        if result.name in model_names:
            result.reason = "already in the model"
        elif not path.is_file():
            result.reason = "file not found"
        else:
            todo.append(result)
    return todo


def _add_new_images(todo: list[ImageResult], working: Path, features: FeaturesConfig) -> list[ImageResult]:
    """Import the new images into the working database with their features; those with features
    get their image id and are returned, the others their reason."""
    new_ids = import_new_images([Path(result.path) for result in todo], working, features)
    for result in todo:
        result.image_id = new_ids.get(result.name)
        if result.image_id is None:
            result.reason = "no features (unreadable, too small or blank image)"
    return [result for result in todo if result.image_id is not None]


def _match_new_images(
    rec: pycolmap.Reconstruction,
    working: Path,
    todo: list[ImageResult],
    model_ids: set[int],
    config: RegisterConfig,
    matching: MatchingConfig,
    scratch: Path,
    timings: dict[str, float],
) -> None:
    """Match each new image with its candidate model images (all of them, or by retrieval for
    models of more than ``retrieval_min_images``) and verify the matches; times both steps."""
    start = time.perf_counter()
    query_ids = [result.image_id for result in todo]
    if len(model_ids) > config.retrieval_min_images:
        candidates = retrieve_candidates(working, sorted(model_ids), query_ids, config, scratch)
        timings["retrieval"] = time.perf_counter() - start
    else:
        candidates = {i: sorted(model_ids) for i in query_ids}
    start = time.perf_counter()
    name_of = {i: rec.images[i].name for i in model_ids} | {r.image_id: r.name for r in todo}
    pairs = [(name_of[q], name_of[c]) for q in query_ids for c in candidates[q]]
    match_pairs(working, pairs, matching, scratch)
    timings["matching"] = time.perf_counter() - start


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
            db,
            pycolmap.DatabaseCacheOptions(
                min_num_matches=mapper.min_num_matches, image_names=names, load_all_images=True
            ),
        )
    session = MappingSession(cache, mapper, observers)
    session.begin_model(rec)
    if not config.refine_model_cameras:
        session.held_camera_ids = {rec.images[i].camera_id for i in model_ids}
    if not config.refine_model_poses:
        session.held_frame_ids = {rec.images[i].frame_id for i in model_ids}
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
    sigmas: dict[int, float] = {}
    if config.final_adjustment and any(result.registered for result in todo):
        adjust_given_model(session, {result.image_id for result in todo if result.registered})
        for result in todo:
            if result.registered:
                _drop_if_implausible(session, result)
    new_ids = {result.image_id for result in todo if result.registered}
    if new_ids and mapper.focal_uncertainty:
        # The new images' σ_f given the model (its poses and cameras held fixed).
        sigmas = focal_sigmas(rec, mapper, cache, constant_image_ids=set(rec.reg_image_ids()) - new_ids)
    session.end_model(discard=False)
    for result in todo:
        if not result.registered:
            continue
        image = rec.images[result.image_id]
        camera = rec.cameras[image.camera_id]
        result.focal = FocalReport.of(
            camera.mean_focal_length(), sigmas.get(image.camera_id), mapper.focal_sigma_flag_ratio
        )
        result.mean_reprojection_error = _mean_reprojection_error(rec, result.image_id)
        result.num_observations = image.num_points3D
        if mapper.extract_colors:
            rec.extract_colors_for_image(result.image_id, str(Path(result.path).parent))
    notify(observers, ModelFinished(rec, 0, sigmas))


# --------------------------------------------------------------------------- outputs


def write_outputs(result: RegisterResult, output_dir: Path, export: ExportConfig | None = None) -> None:
    """Write ``output_dir/sparse/0`` (the new model, binary, with its points.ply) and
    ``output_dir/register.json``, atomically and together."""
    output_dir = Path(output_dir)
    with atomic_outputs() as outputs:  # the model and its report appear together
        write_model_set(
            [result.reconstruction], outputs.path(output_dir / "sparse", directory=True), export or ExportConfig()
        )
        outputs.path(output_dir / "register.json").write_text(json_text(result.to_json()))


def expand_images(paths: Sequence[Path]) -> list[Path]:
    """The files given, with a folder standing for its (non-hidden) files."""
    files: list[Path] = []
    for path in map(Path, paths):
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
