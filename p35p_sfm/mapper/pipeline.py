"""The loop (COLMAP's ``controllers/incremental_pipeline``): grow one model after another."""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import PipelineError
from ..events import ModelFinished, ModelsJoined, Observer, UnregisteredRetried, notify
from .bundle import adjust_local_bundle, refine_globally
from .initial_pair import InitOutcome, initialize_model
from .merge import JoinResult, join_linked_models
from .options import MapperConfig
from .registration import RegistrationResult, register_image, register_image_structure_less, revisit_focals
from .session import MappingSession, image_not_of_database, read_keypoints
from .uncertainty import focal_sigmas

logger = logging.getLogger(__name__)

#: Iterations of each adjustment in the global refinement of merged clusters: the clusters and
#: their seams were adjusted already, so it starts near the optimum. At 600 images 15 gave the
#: accuracy of 50 in under half the time; stopping at a relative cost decrease of 1e-5 instead
#: (the refinements while a model grows) lost 30 % of the rotation accuracy on a 40-image strip
#: (docs/log/partitioned-mapping.md).
_MERGE_MAX_NUM_ITERATIONS = 15


class _GrowthSchedule:
    """When to run a global bundle adjustment: after relative or absolute growth of the model."""

    def __init__(self, config: MapperConfig, rec: pycolmap.Reconstruction) -> None:
        self.config = config
        self.mark(rec)

    def mark(self, rec: pycolmap.Reconstruction) -> None:
        self.images = rec.num_reg_images()
        self.points = rec.num_points3D()

    def due(self, rec: pycolmap.Reconstruction) -> bool:
        c = self.config
        images, points = rec.num_reg_images(), rec.num_points3D()
        return (
            images >= c.ba_global_images_ratio * self.images
            or images >= c.ba_global_images_freq + self.images
            or points >= c.ba_global_points_ratio * self.points
            or points >= c.ba_global_points_freq + self.points
        )


def _revisit_focals_and_refine(session: MappingSession, *, final: bool) -> None:
    """Global refinement, preceded by the focal re-estimates (``focal_revisit``) it continues from.

    ``final``: no image was left to register (see :func:`refine_globally`).
    """
    if session.config.focal_revisit:
        revisit_focals(session)
    refine_globally(session, final=final)


def _grow_model(session: MappingSession) -> None:
    """Register images one at a time (next best first) until none can join.

    Always ends with a global refinement run to convergence: the last round that
    registers nothing runs one (unless one ran since the last registration) and
    retries the failed images after it.
    """
    config = session.config
    rec = session.reconstruction
    trials: dict[tuple[int, bool], int] = {}  # (image, structure-less) -> attempts
    failed_at: dict[tuple[int, bool], int] = {}  # (image, structure-less) -> model epoch of its last failure
    epoch = 0  # grows whenever the model changes enough to retry failed images
    schedule = _GrowthSchedule(config, rec)
    # Whether a global refinement ran to convergence since the last registration: those
    # while the model grows stop early unless their tolerance is 0.
    converged_since_last_registration = True
    while True:
        registered = _register_next(session, trials, failed_at, epoch, structure_less=False)
        if registered is None and config.structure_less_fallback:
            registered = _register_next(session, trials, failed_at, epoch, structure_less=True)
        if registered is None:
            if converged_since_last_registration:
                break
            # A global refinement may rescue the failed images: retry them once after it.
            _revisit_focals_and_refine(session, final=True)
            schedule.mark(rec)
            converged_since_last_registration = True
            epoch += 1
            continue
        epoch += 1
        converged_since_last_registration = False
        # A local adjustment after every registration, also when a global refinement follows:
        # its robust loss and filtering deal with the new image's outliers (its pose and focal
        # come from RANSAC) before the global one, whose loss is not robust, fits everything
        # to them. Skipping it cost accuracy, most where the focal lengths differ
        # (docs/benchmarks.md).
        local = adjust_local_bundle(session, registered.image_id)
        # While the local bundle holds the whole model, the local adjustment was a global one
        # (robust, then plain, with the same merging, completion and filtering): the global
        # refinement waits until the model outgrows the bundle.
        if schedule.due(rec) and local.num_images < rec.num_reg_images():
            _revisit_focals_and_refine(session, final=False)
            schedule.mark(rec)
            converged_since_last_registration = config.ba_global_growth_function_tolerance == 0


def _register_next(
    session: MappingSession,
    trials: dict[tuple[int, bool], int],
    failed_at: dict[tuple[int, bool], int],
    epoch: int,
    *,
    structure_less: bool,
) -> RegistrationResult | None:
    """Register the first of pycolmap's next images that joins (from 2D-3D matches, or from 2D-2D
    ones when ``structure_less``), each tried at most ``max_reg_trials`` times and once per model
    ``epoch``; None when none joined."""
    config = session.config
    register = register_image_structure_less if structure_less else register_image
    for image_id in session.mapper.find_next_images(session.mapper_options, structure_less):
        key = (image_id, structure_less)
        if trials.get(key, 0) >= config.max_reg_trials or failed_at.get(key, -1) >= epoch:
            continue
        trials[key] = trials.get(key, 0) + 1
        result = register(session, image_id)
        if result.registered:
            return result
        failed_at[key] = epoch
        logger.debug("image %d not registered: %s", image_id, result.reason)
    return None


def _remaining_cache(
    cache: pycolmap.DatabaseCache, done: set[str], config: MapperConfig
) -> pycolmap.DatabaseCache | None:
    """A database cache of the images no model holds yet (None if fewer than two)."""
    names = {image.name for image in cache.images.values()} - done
    if len(names) < 2:
        return None
    options = pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches, image_names=names)
    return pycolmap.DatabaseCache.create_from_cache(cache, options)


def run_mapper(
    database_path: Path,
    image_dir: Path | None,
    config: MapperConfig,
    observers: Sequence[Observer] = (),
    *,
    image_names: Collection[str] | None = None,
    existing_model: pycolmap.Reconstruction | None = None,
    fix_existing_frames: bool = False,
    constant_camera_ids: Collection[int] = (),
) -> list[pycolmap.Reconstruction]:
    """Reconstruct the scene in a feature/match database, one model per connected part.

    Args:
        database_path: pycolmap database with keypoints, matches and two-view geometries.
        image_dir: where the images are, for point colours (None: no colours).
        config: the mapper's knobs.
        observers: called with :mod:`p35p_sfm.events` as the models grow.
        image_names: map only these database images (None: all).
        existing_model: a model of this database (its image ids and names) to continue; it is
            not modified: its copy grows into the first model.
        fix_existing_frames: the existing model's poses stay fixed in every adjustment.
        constant_camera_ids: cameras whose intrinsics stay fixed in every adjustment.

    Returns:
        The models in the order they were built (``ModelFinished.model_index``), those joined
        into another (``config.join_models``) left out; the first starts from the best initial
        pair (or the existing model) and is usually the largest. A model holds only its
        registered images. After the joins, the images no model holds are tried once more
        against each joined model (:class:`UnregisteredRetried`).

    Raises:
        PipelineError: an existing model whose images are not the database's.
    """
    database_path = Path(database_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"no database at {database_path}")
    pycolmap.set_random_seed(config.seed)
    start = time.perf_counter()
    names = None if image_names is None else set(image_names)
    if names is not None and existing_model is not None:
        names |= {image.name for image in existing_model.images.values()}
    cache_options = pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches)
    if names is not None:
        cache_options.image_names = names
    cache, keypoints = _load_database(database_path, cache_options)
    logger.info("database %s: %d images, %d cameras", database_path, cache.num_images(), cache.num_cameras())

    def new_session(database_cache: pycolmap.DatabaseCache) -> MappingSession:
        session = MappingSession(database_cache, config, observers, keypoints)
        session.held_camera_ids = set(constant_camera_ids)
        return session

    models = _build_models(cache, config, new_session, image_dir, existing_model, fix_existing_frames)
    if config.join_models and len(models) > 1:
        held_frames = set(models[0].reg_frame_ids()) if existing_model is not None and fix_existing_frames else set()
        indexed, joined = _join_all(
            models,
            cache,
            config,
            observers,
            keypoints,
            continued=existing_model is not None,
            held_frame_ids=held_frames,
            held_camera_ids=constant_camera_ids,
        )
        for key in sorted(joined, key=lambda k: -indexed[k].num_reg_images()):
            _register_unregistered(indexed, key, cache, config, new_session, held_frames if key == 0 else set())
            _announce_model(indexed[key], key, config, cache, image_dir, observers)
        models = [indexed[k] for k in sorted(indexed)]
    logger.info(
        "mapping done in %.1f s: %d model(s), %s images registered of %d",
        time.perf_counter() - start,
        len(models),
        "+".join(str(m.num_reg_images()) for m in models),
        cache.num_images(),
    )
    return models


def _build_models(
    cache: pycolmap.DatabaseCache,
    config: MapperConfig,
    new_session: Callable[[pycolmap.DatabaseCache], MappingSession],
    image_dir: Path | None,
    existing_model: pycolmap.Reconstruction | None,
    fix_existing_frames: bool,
) -> list[pycolmap.Reconstruction]:
    """One model after another (an existing one continued first), each from the images no model
    holds yet, until none can start or ``max_num_models`` are built."""
    models: list[pycolmap.Reconstruction] = []
    done: set[str] = set()
    if existing_model is not None:
        model = _continue_model(new_session(cache), existing_model, image_dir, fix_existing_frames)
        models.append(model)
        done |= {model.images[i].name for i in model.reg_image_ids()}
        remaining = _remaining_cache(cache, done, config) if config.multiple_models else None
    else:
        remaining = cache if cache.num_images() >= 2 else None
    while remaining is not None and len(models) < config.max_num_models:
        model = _reconstruct_one(new_session(remaining), image_dir, len(models))
        if model is None:
            break
        models.append(model)
        done |= {model.images[i].name for i in model.reg_image_ids()}
        if not config.multiple_models:
            break
        # A fresh cache (and mapper) without the registered images: the next model
        # cannot start from, or re-register, images a model already holds.
        remaining = _remaining_cache(cache, done, config)
    return models


def _join_all(
    models: list[pycolmap.Reconstruction],
    cache: pycolmap.DatabaseCache,
    config: MapperConfig,
    observers: Sequence[Observer],
    keypoints: dict[int, np.ndarray],
    *,
    continued: bool,
    held_frame_ids: set[int],
    held_camera_ids: Collection[int],
) -> tuple[dict[int, pycolmap.Reconstruction], set[int]]:
    """Join the models that verified matches link, largest first, until no join holds.

    Each joined model replaces the larger of its two (model 0 when it is ``continued`` from an
    existing model: the joined model keeps its place and frame); every attempt is a
    :class:`ModelsJoined`. ``held_frame_ids`` (model 0's) and ``held_camera_ids`` stay fixed.

    Returns:
        The models left by their build index, and the indices of those that are joined models
        (not yet announced by :class:`ModelFinished`).
    """
    joined_keys: set[int] = set()

    def attempted(a: int, b: int, result: JoinResult) -> None:
        notify(observers, ModelsJoined(result.model, (a, b), result.report.to_dict()))
        if result.model is not None:
            joined_keys.discard(b)
            joined_keys.add(a)

    indexed = join_linked_models(
        dict(enumerate(models)),
        cache,
        config,
        keypoints=keypoints,
        observers=observers,
        first_stays=continued,
        held_frame_ids=held_frame_ids,
        held_camera_ids=held_camera_ids,
        on_attempt=attempted,
    )
    return indexed, joined_keys


def _register_unregistered(
    models: dict[int, pycolmap.Reconstruction],
    key: int,
    cache: pycolmap.DatabaseCache,
    config: MapperConfig,
    new_session: Callable[[pycolmap.DatabaseCache], MappingSession],
    held_frame_ids: set[int],
) -> None:
    """Try the images no model holds once more against the joined model ``models[key]`` (grown in
    place by the mapper's registration, triangulation and adjustments): an image whose matches
    to either part were too few may register into both. Sends :class:`UnregisteredRetried`."""
    held = {model.images[i].name for model in models.values() for i in model.reg_image_ids()}
    left = {image.name for image in cache.images.values()} - held
    if not left:
        return
    rec = models[key]
    names = left | {rec.images[i].name for i in rec.reg_image_ids()}
    options = pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches, image_names=names)
    session = new_session(pycolmap.DatabaseCache.create_from_cache(cache, options))
    before = set(rec.reg_image_ids())
    session.begin_model(rec)
    session.held_frame_ids = held_frame_ids
    _grow_model(session)
    session.end_model(discard=False)
    registered = sorted(rec.images[i].name for i in set(rec.reg_image_ids()) - before)
    logger.info("%d of %d unregistered image(s) registered into joined model %d", len(registered), len(left), key)
    notify(session.observers, UnregisteredRetried(rec, key, tuple(sorted(left)), tuple(registered)))


@dataclass
class MergeReport:
    """How models mapped apart were merged (:func:`merge_models`; ``summary.json``'s ``partition``
    entry): the joins (``{model, into, shared_images, inliers, scale}``; ``summary.json``'s
    ``joined`` holds their whole :class:`JoinReport`), the models left apart (``{model, holds,
    reason}``: named after the first input model they hold), and the focal disagreements of
    images two models held."""

    joined: list[dict[str, Any]] = field(default_factory=list)
    apart: list[dict[str, Any]] = field(default_factory=list)
    focal_disagreements: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Plain data (JSON)."""
        return asdict(self)


def merge_models(
    database_path: Path,
    models: Sequence[tuple[str, pycolmap.Reconstruction]],
    config: MapperConfig,
    observers: Sequence[Observer] = (),
    image_dir: Path | None = None,
) -> tuple[list[pycolmap.Reconstruction], MergeReport]:
    """Named models of the database at ``database_path`` (partitioned mapping's clusters) merged
    into as few as hold together.

    The models are joined by :func:`merge.join_linked_models` with only their seams adjusted,
    then each merged model gets one global refinement with our priors (:func:`refine_globally`,
    each adjustment capped at ``_MERGE_MAX_NUM_ITERATIONS``: it starts near the optimum) and is
    announced with :class:`ModelFinished` (σ_f as in :func:`run_mapper`). Returns the models, largest first, and
    the :class:`MergeReport`. The input models are not modified.
    """
    options = pycolmap.DatabaseCacheOptions(min_num_matches=config.min_num_matches)
    cache, keypoints = _load_database(Path(database_path), options)
    ordered = sorted(models, key=lambda named: (-named[1].num_reg_images(), named[0]))
    names = [name for name, _ in ordered]
    report = MergeReport()
    last_failure: dict[int, str] = {}
    members = {k: [name] for k, name in enumerate(names)}  # the input models each model holds

    def attempted(a: int, b: int, result: JoinResult) -> None:
        notify(observers, ModelsJoined(result.model, (a, b), result.report.to_dict()))
        if result.model is None:
            last_failure[a] = f"not joined with {names[b]}: {result.report.reason}"
            last_failure[b] = f"not joined with {names[a]}: {result.report.reason}"
            return
        members[a] += members.pop(b)
        joined = result.report
        report.joined.append(
            {
                "model": names[b],
                "into": names[a],
                "shared_images": joined.num_shared_images,
                "inliers": joined.num_inliers,
                "scale": joined.sim3_scale,
            }
        )
        for entry in result.report.focal_disagreements:
            kept, other = (names[a], names[b]) if entry["kept_from"] == "a" else (names[b], names[a])
            report.focal_disagreements.append({**entry, "kept_from": kept, "other": other})

    indexed = join_linked_models(
        {k: model for k, (_, model) in enumerate(ordered)},
        cache,
        config,
        keypoints=keypoints,
        observers=observers,
        adjust="seam",
        on_attempt=attempted,
    )
    if len(indexed) > 1:
        for k in sorted(indexed):
            reason = last_failure.get(k, "shares no images or verified matches with another model")
            report.apart.append({"model": names[k], "holds": members[k], "reason": reason})
    merged = sorted(indexed.values(), key=lambda m: -m.num_reg_images())
    for index, rec in enumerate(merged):
        session = MappingSession(cache, config, observers, keypoints)
        session.begin_model(rec)
        refine_globally(session, max_num_iterations=_MERGE_MAX_NUM_ITERATIONS)
        session.end_model(discard=False)
        _announce_model(rec, index, config, cache, image_dir, observers)
    return merged, report


def retry_images(
    database_path: Path,
    image_dir: Path | None,
    config: MapperConfig,
    models: Sequence[pycolmap.Reconstruction],
    image_names: Collection[str],
    observers: Sequence[Observer] = (),
) -> tuple[list[pycolmap.Reconstruction], list[str]]:
    """The named images (registered in none of ``models``) tried once more against the first
    model: :func:`run_mapper` continuing it with them (those that do not register there may
    start a model of their own). Returns the models, largest first, and the names registered.
    """
    if not image_names or not models:
        return list(models), []
    logger.info(
        "%d unregistered image(s) tried against the model of %d images", len(image_names), models[0].num_reg_images()
    )
    grown = run_mapper(database_path, image_dir, config, observers, image_names=image_names, existing_model=models[0])
    registered = {model.images[i].name for model in grown for i in model.reg_image_ids()}
    return sorted([*grown, *models[1:]], key=lambda m: -m.num_reg_images()), sorted(registered & set(image_names))


def _load_database(
    database_path: Path, options: pycolmap.DatabaseCacheOptions
) -> tuple[pycolmap.DatabaseCache, dict[int, np.ndarray]]:
    """The database's cache and keypoints, after :func:`_check_database`.

    Two-view geometries of UNDEFINED configuration (inlier matches written without a verification,
    as hloc's ``skip_geometric_verification`` writes them) are skipped by pycolmap's cache; here
    they count as the uncalibrated two-view inliers their producer meant, read from a scratch copy
    (the database itself is never written).
    """
    with pycolmap.Database.open(database_path) as database:
        _check_database(database, database_path)
        pairs, geometries = database.read_two_view_geometries()
        undefined = [
            (pair, geometry)
            for pair, geometry in zip(pairs, geometries)
            if geometry.config == pycolmap.TwoViewGeometryConfiguration.UNDEFINED and len(geometry.inlier_matches)
        ]
        if not undefined:
            cache = pycolmap.DatabaseCache.create(database, options)
            return cache, read_keypoints(database, cache)
    logger.info(
        "%d two-view geometries in %s hold inlier matches without a verification: taken as verified",
        len(undefined),
        database_path,
    )
    with tempfile.TemporaryDirectory(prefix="p35p-database-") as scratch:
        copy = Path(scratch) / "database.db"
        shutil.copyfile(database_path, copy)
        with pycolmap.Database.open(copy) as database:
            for pair_id, geometry in undefined:
                geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                image_id1, image_id2 = pycolmap.pair_id_to_image_pair(pair_id)
                database.update_two_view_geometry(image_id1, image_id2, geometry)
            cache = pycolmap.DatabaseCache.create(database, options)
            return cache, read_keypoints(database, cache)


def _check_database(database: pycolmap.Database, path: Path) -> None:
    """What the mapper needs of any tool's database: images, keypoints, two-view geometries.

    Images without keypoints cannot be registered; they are named in the log, not an error.
    """
    images = database.read_all_images()
    if not images:
        raise PipelineError(f"the database {path} holds no images")
    without = sorted(i.name for i in images if not database.exists_keypoints(i.image_id))
    if len(without) == len(images):
        raise PipelineError(f"the database {path} holds no keypoints: extract features first")
    if without:
        logger.warning(
            "%d image(s) without keypoints in %s cannot be registered: %s", len(without), path, ", ".join(without)
        )
    if database.num_verified_image_pairs() == 0:
        raise PipelineError(
            f"the database {path} holds no two-view geometries (verified matches): run geometric verification "
            "first (pycolmap.verify_matches, or `p35p-sfm matching`)"
        )


def _finish_model(session: MappingSession, rec: pycolmap.Reconstruction, image_dir: Path | None, index: int) -> None:
    session.end_model(discard=False)
    _announce_model(rec, index, session.config, session.database_cache, image_dir, session.observers)


def _announce_model(
    rec: pycolmap.Reconstruction,
    index: int,
    config: MapperConfig,
    cache: pycolmap.DatabaseCache,
    image_dir: Path | None,
    observers: Sequence[Observer],
) -> None:
    """A finished model: its point colours, then :class:`ModelFinished` with σ_f per camera
    (empty when ``focal_uncertainty`` is off)."""
    if image_dir is not None and config.extract_colors:
        rec.extract_colors_for_all_images(str(image_dir))
    sigmas = focal_sigmas(rec, config, cache) if config.focal_uncertainty else {}
    notify(observers, ModelFinished(rec, index, sigmas))
    logger.info("model %d: %d images, %d points", index, rec.num_reg_images(), rec.num_points3D())


def _continue_model(
    session: MappingSession, existing: pycolmap.Reconstruction, image_dir: Path | None, fix_frames: bool
) -> pycolmap.Reconstruction:
    """Grow a copy of ``existing`` by the database's other images (model 0)."""
    mismatch = image_not_of_database(session.database_cache, existing)
    if mismatch:
        raise PipelineError(f"the input model was not built from this database: {mismatch}")
    rec = pycolmap.Reconstruction(existing)
    rec.tear_down()  # unregistered images play no part
    session.begin_model(rec)
    if fix_frames:
        session.held_frame_ids = set(rec.reg_frame_ids())
    logger.info("continuing a model of %d images, %d points", rec.num_reg_images(), rec.num_points3D())
    _grow_model(session)
    _finish_model(session, rec, image_dir, 0)
    return rec


def _reconstruct_one(
    session: MappingSession, image_dir: Path | None, model_index: int
) -> pycolmap.Reconstruction | None:
    """Build one model; discard bad starts and too small models and try another pair.

    A model that stops short of :func:`_restart_size` images is a false start (a thin
    initial pair that the other images cannot register into): kept aside while another pair
    is left and finished only when no later start grows larger, so that its images are not
    taken from a better start. None when no initial pair is left (or ``init_num_trials``
    starts failed) and nothing was set aside.
    """
    config = session.config
    restart_size = _restart_size(session)
    aside: pycolmap.Reconstruction | None = None
    for _ in range(config.init_num_trials):
        rec = pycolmap.Reconstruction()
        session.begin_model(rec)
        outcome = initialize_model(session)
        if outcome is InitOutcome.NO_PAIR_LEFT:
            session.end_model(discard=True)
            break
        if outcome is InitOutcome.INITIALIZED:
            _grow_model(session)
            size = rec.num_reg_images()
            if size >= max(config.min_model_size, restart_size):
                _finish_model(session, rec, image_dir, model_index)
                return rec
            if size < config.min_model_size:
                logger.info("discarding a model of %d images (< %d)", size, config.min_model_size)
            elif aside is None or size > aside.num_reg_images():
                aside = pycolmap.Reconstruction(rec)
                logger.info(
                    "setting aside a model of %d images (< %d): trying another initial pair", size, restart_size
                )
        session.end_model(discard=True)
    if aside is None:
        return None
    logger.info("no start grew beyond %d images: keeping the model set aside", aside.num_reg_images())
    session.begin_model(aside)
    _finish_model(session, aside, image_dir, model_index)
    return aside


def _restart_size(session: MappingSession) -> int:
    """Images below which a finished model is a false start (``model_restart_size``, at most
    ``model_restart_share`` of the images the session's database holds; stock COLMAP's
    rule for its ``min_model_size``)."""
    config = session.config
    share = math.ceil(config.model_restart_share * session.database_cache.num_images())
    return min(config.model_restart_size, share)
