"""Fan-out of feature extraction and matching on Ray, local by default (config section ``[parallel]``).

The steps' work is cut into shards: feature extraction into shards of images, retrieval into
shards of query images (one per worker), matching and geometric verification into shards of
image pairs. With ``backend = "ray"`` each shard is a Ray task that works on a scratch database
of its own (a temporary directory on its worker) and returns what it found (database rows; for
retrieval, image pairs); the driver alone writes the one ``database.db``, each
shard's rows in one SQLite transaction, so a shard lands whole or not at all. A task that raises
or whose worker dies is retried (Ray's ``max_retries``). What the database holds is never redone:
an interrupted run goes on from it, as the local path does.

Partitioned mapping (:func:`map_clusters`) runs our whole mapper on each cluster of
:mod:`partition` as a task reading the shared database; each task keeps its cluster's model(s)
under the output folder (renamed into place when whole), so a rerun maps only the clusters
missing, and a cluster whose mapping fails or whose worker dies past its retries is reported by
name instead of ending the run. It runs on Ray whatever ``backend`` says (the embedded Ray by
default).

With ``backend = "local"`` the steps run as they always did, in this process. Ray is imported
only here, inside the functions that need it. :func:`ray_session` keeps one Ray session for
several steps and ends it after them (``reconstruct`` does, before the mapper).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import sqlite3
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import pycolmap

from .features import FeaturesConfig, Progress, extract_features, extract_in_database, import_images
from .io import load_model
from .matching import MatchingConfig, match_features, match_pairs, plan_missing_pairs, retrieve_pairs
from .partition import Cluster, partition_database

if TYPE_CHECKING:
    # The mapper (and with it the native core) is imported by the mapping tasks only: a worker
    # running a features or matching task does not load it.
    from .mapper import MapperConfig, MergeReport

logger = logging.getLogger(__name__)

Rows = dict[str, list[dict[str, Any]]]
"""Database rows by table name, each row a dict of column → value (blobs as bytes)."""


@dataclass(frozen=True)
class ParallelConfig:
    """Settings of the fan-out (config section ``[parallel]``)."""

    backend: Literal["local", "ray"] = "local"
    address: str = ""  # ray: "" starts an embedded Ray on this machine; "auto" or host:port joins a cluster
    workers: int = 2  # ray: tasks running at a time (each uses one CPU)
    images_per_task: int = 8  # ray: at most this many images per feature-extraction task
    pairs_per_task: int = 1000  # ray: at most this many image pairs per matching task
    max_retries: int = 3  # ray: retries of a task that failed or whose worker died

    def __post_init__(self) -> None:
        minimum = {"workers": 1, "images_per_task": 1, "pairs_per_task": 1, "max_retries": 0}
        wrong = [
            f"{name} must be at least {low}, got {getattr(self, name)}"
            for name, low in minimum.items()
            if getattr(self, name) < low
        ]
        if wrong:
            raise ValueError("; ".join(wrong))


@contextmanager
def ray_session(parallel: ParallelConfig) -> Iterator[None]:
    """Ray started (``backend = "ray"``) for the steps run inside, and ended after them if it was
    started here: its embedded cluster stops, or this process leaves the cluster it joined.

    A session the caller started is left running. Outside any session the first Ray step starts
    one that lasts until the process exits. Ending it frees the workers' memory and the ~3 % of a
    core that an idle embedded Ray takes (measured), before the mapper runs on this machine.
    """
    if parallel.backend != "ray":
        yield
        return
    import ray

    started = not ray.is_initialized()
    if started:
        _start_ray(parallel)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def _start_ray(parallel: ParallelConfig) -> None:
    import ray

    if parallel.address:
        ray.init(address=parallel.address, log_to_driver=False)
    else:
        ray.init(num_cpus=parallel.workers, include_dashboard=False, log_to_driver=False)


def extract_features_parallel(
    image_dir: Path,
    database_path: Path,
    features: FeaturesConfig,
    parallel: ParallelConfig,
    image_names: Sequence[str] | None = None,
    *,
    progress: Progress | None = None,
    task: Callable[..., Rows] | None = None,
) -> list[str]:
    """:func:`features.extract_features`, its extraction fanned out as ``parallel`` says.

    ``task`` replaces the shard function (:func:`extract_shard`; for tests).
    """
    if parallel.backend == "local":
        return extract_features(image_dir, database_path, features, image_names, progress=progress)

    def extractor(
        image_dir: Path, database_path: Path, config: FeaturesConfig, names: list[str], progress: Progress | None
    ) -> None:
        with sqlite3.connect(database_path) as db:
            ids = dict(db.execute("SELECT name, image_id FROM images"))
        shards = even_shards(names, parallel.images_per_task, parallel.workers)
        done = 0
        if progress is not None:
            progress(0, len(names))

        def land(k: int, rows: Rows) -> None:
            nonlocal done
            for row in (*rows["keypoints"], *rows["descriptors"]):
                row["image_id"] = ids[row.pop("name")]
            write_rows(database_path, rows)
            done += len(shards[k])
            if progress is not None:
                progress(done, len(names))

        single_threaded = FeaturesConfig(**{**features.__dict__, "num_threads": 1})
        run_tasks(task or extract_shard, [(image_dir, shard, single_threaded) for shard in shards], parallel, land)

    return extract_features(image_dir, database_path, features, image_names, progress=progress, extractor=extractor)


def match_features_parallel(
    database_path: Path,
    matching: MatchingConfig,
    parallel: ParallelConfig,
    image_dir: Path | None = None,
    *,
    task: Callable[..., Rows] | None = None,
) -> None:
    """:func:`matching.match_features`, matching and verification fanned out as ``parallel`` says.

    The pairs are those the local path matches. Retrieval's queries (when the plan is retrieved)
    and then the matching run as tasks, each on a copy of the database's features (a snapshot
    beside the database, so on the cluster's shared filesystem).
    ``task`` replaces the shard function (:func:`match_shard`; for tests).
    """
    if parallel.backend == "local":
        match_features(database_path, matching, image_dir)
        return
    database_path = Path(database_path)
    snapshot = database_path.with_name(database_path.name + ".features-snapshot")
    snapshot_made = False  # this call's own snapshot (one a killed run left behind is replaced)

    def make_snapshot() -> None:
        nonlocal snapshot_made
        if not snapshot_made:
            _features_snapshot(database_path, snapshot)
            snapshot_made = True

    def retrieve(config: MatchingConfig, image_ids: list[int]) -> list[tuple[int, int]]:
        # One shard of query images per worker: each task indexes every image again (9 s of the
        # 25 s that retrieval takes at 300 images), so more shards than workers would not pay.
        make_snapshot()
        pairs: list[tuple[int, int]] = []
        shards = [image_ids[k :: parallel.workers] for k in range(min(parallel.workers, len(image_ids)))]
        logger.info("retrieval in %d task(s) on Ray", len(shards))
        run_tasks(
            retrieve_shard,
            [(snapshot, config, shard) for shard in shards],
            parallel,
            lambda k, found: pairs.extend(found),
        )
        return pairs

    try:
        with tempfile.TemporaryDirectory(prefix="p35p-matching-") as scratch:
            _, missing = plan_missing_pairs(database_path, matching, Path(scratch), image_dir, retrieve)
        if not missing:
            return
        with sqlite3.connect(database_path) as db:
            names = dict(db.execute("SELECT image_id, name FROM images"))
        make_snapshot()
        shards = [
            [(names[a], names[b]) for a, b in shard]
            for shard in pair_shards(missing, parallel.pairs_per_task, parallel.workers)
        ]
        logger.info("%d matching task(s) on Ray", len(shards))
        single_threaded = MatchingConfig(**{**matching.__dict__, "num_threads": 1})
        run_tasks(
            task or match_shard,
            [(snapshot, shard, single_threaded) for shard in shards],
            parallel,
            lambda k, rows: write_rows(database_path, rows),
        )
    finally:
        snapshot.unlink(missing_ok=True)


def even_shards(items: Sequence[Any], per_task: int, workers: int) -> list[list[Any]]:
    """``items`` cut into consecutive shards of at most ``per_task``, as equal as can be, their
    number a multiple of ``workers`` where there are enough items: the last round of tasks keeps
    every worker busy (a lone last task left one of two workers idle for its whole length)."""
    if not items:
        return []
    count = shard_count(len(items), per_task, workers)
    bounds = [round(k * len(items) / count) for k in range(count + 1)]
    return [list(items[a:b]) for a, b in zip(bounds, bounds[1:])]


def shard_count(num_items: int, per_task: int, workers: int) -> int:
    """How many shards :func:`even_shards` cuts ``num_items`` (≥ 1) into."""
    tasks = -(-num_items // per_task)  # ceil
    return min(num_items, -(-tasks // workers) * workers)


def pair_shards(pairs: Sequence[tuple[int, int]], per_task: int, workers: int) -> list[list[tuple[int, int]]]:
    """``pairs`` (image ids) cut into :func:`even_shards` whose pairs fall among few images.

    A matching task reads the features of every image its pairs touch, ~12 ms of CPU each, where
    the local run reads each image once; in the plan's order (by first image) a shard of retrieval
    pairs touched most of the collection. The images are cut into blocks of consecutive ids, about
    as many block pairs as shards, and the pairs sorted by the blocks of their two images: a shard
    then holds the pairs between a few blocks, and its task reads fewer images (docs/scaling.md).
    """
    if not pairs:
        return []
    count = shard_count(len(pairs), per_task, workers)
    rank = {image_id: k for k, image_id in enumerate(sorted({i for pair in pairs for i in pair}))}
    block = max(1, math.ceil(len(rank) / max(1, round(math.sqrt(2 * count)))))

    def by_blocks(pair: tuple[int, int]) -> tuple[int, int, int, int]:
        a, b = sorted((rank[pair[0]], rank[pair[1]]))
        return a // block, b // block, a, b

    return even_shards(sorted(pairs, key=by_blocks), per_task, workers)


def extract_shard(image_dir: Path, names: Sequence[str], config: FeaturesConfig) -> Rows:
    """The work of one feature task: the keypoint and descriptor rows of the named images.

    The images are imported into a scratch database and extracted there; rows carry the image
    ``name`` in place of the scratch database's image id.
    """
    with tempfile.TemporaryDirectory(prefix="p35p-features-") as scratch:
        database = Path(scratch) / "shard.db"
        import_images(Path(image_dir), database, config, list(names))
        extract_in_database(Path(image_dir), database, config, list(names))
        with sqlite3.connect(database) as db:
            db.row_factory = sqlite3.Row
            return {
                table: [
                    dict(row)
                    for row in db.execute(
                        f"SELECT images.name AS name, {table}.* FROM {table} JOIN images USING (image_id)"
                    )
                ]
                for table in ("keypoints", "descriptors")
            }


def retrieve_shard(snapshot: Path, config: MatchingConfig, image_ids: Sequence[int]) -> list[tuple[int, int]]:
    """The work of one retrieval task: :func:`matching.retrieve_pairs` for ``image_ids``, on a
    scratch copy of the features snapshot."""
    with _scratch_copy(snapshot, "p35p-retrieval-") as database:
        return retrieve_pairs(database, config, image_ids)


def match_shard(snapshot: Path, pairs: Sequence[tuple[str, str]], config: MatchingConfig) -> Rows:
    """The work of one matching task: the match and two-view geometry rows of ``pairs`` (names),
    matched and verified on a scratch copy of the features snapshot."""
    with _scratch_copy(snapshot, "p35p-matching-") as database:
        match_pairs(database, pairs, config, database.parent)
        with sqlite3.connect(database) as db:
            db.row_factory = sqlite3.Row
            return {
                table: [dict(row) for row in db.execute(f"SELECT * FROM {table}")]
                for table in ("matches", "two_view_geometries")
            }


@contextmanager
def _scratch_copy(snapshot: Path, prefix: str) -> Iterator[Path]:
    """A task's own copy of the features snapshot, in a temporary directory (its scratch space)
    that is removed afterwards."""
    with tempfile.TemporaryDirectory(prefix=prefix) as scratch:
        database = Path(scratch) / "shard.db"
        shutil.copyfile(snapshot, database)
        yield database


def write_rows(database_path: Path, rows: Rows) -> None:
    """Insert (or replace) ``rows`` into the database in one transaction: all of them or none."""
    db = sqlite3.connect(database_path, timeout=60)
    try:
        with db:  # commits on success, rolls back on any error
            for table, table_rows in rows.items():
                for row in table_rows:
                    columns = ", ".join(row)
                    marks = ", ".join("?" * len(row))
                    db.execute(f"INSERT OR REPLACE INTO {table} ({columns}) VALUES ({marks})", tuple(row.values()))
    finally:
        db.close()


def _backup(database_path: Path, copy: Path) -> None:
    """A consistent copy of an SQLite database (its write-ahead log included), read-only on it."""
    source = sqlite3.connect(f"file:{Path(database_path)}?mode=ro", uri=True, timeout=60)
    target = sqlite3.connect(copy)
    try:
        source.backup(target)
    finally:
        source.close()
        target.close()


def _features_snapshot(database_path: Path, snapshot: Path) -> None:
    """A copy of the database without its matches: what the matching tasks start from."""
    snapshot.unlink(missing_ok=True)
    source, target = sqlite3.connect(database_path), sqlite3.connect(snapshot)
    try:
        source.backup(target)
        with target:
            target.execute("DELETE FROM matches")
            target.execute("DELETE FROM two_view_geometries")
    finally:
        source.close()
        target.close()


def run_tasks(
    function: Callable[..., Any],
    arguments: Sequence[tuple[Any, ...]],
    parallel: ParallelConfig,
    on_result: Callable[[int, Any], None],
    on_failure: Callable[[int, Exception], None] | None = None,
) -> None:
    """Run ``function(*arguments[k])`` as Ray tasks, at most ``parallel.workers`` at a time, and
    call ``on_result(k, result)`` in this process as each finishes (in the order they finish).

    A task that raises or whose worker dies is retried up to ``parallel.max_retries`` times; a
    task that still fails raises here, after the results that came before it were handed on,
    or, given ``on_failure``, is handed to ``on_failure(k, error)`` and the others go on.
    """
    import ray

    if not ray.is_initialized():
        _start_ray(parallel)
    remote = ray.remote(num_cpus=1, max_retries=parallel.max_retries, retry_exceptions=True)(function)
    queue = list(enumerate(arguments))
    running: dict[Any, int] = {}
    while queue or running:
        while queue and len(running) < parallel.workers:
            k, args = queue.pop(0)
            running[remote.remote(*args)] = k
        done, _ = ray.wait(list(running), num_returns=1)
        for ref in done:
            k = running.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as error:  # noqa: BLE001 - Ray's task and worker errors, past their retries
                if on_failure is None:
                    raise
                on_failure(k, error)
                continue
            on_result(k, result)


@dataclass
class PartitionReport:
    """How a partitioned mapping went (``summary.json``'s ``partition`` entry)."""

    clusters: list[dict[str, Any]]  # name, core and overlap sizes, models, seconds, kept, error
    merge: MergeReport
    failed: list[str]  # clusters that gave no model
    retried: list[str]  # images of failed clusters tried once more against the merged model
    recovered: list[str]  # ... and registered there
    seconds: dict[str, float]  # partition, clusters, merge, retry

    def to_json(self) -> dict[str, Any]:
        """Plain data (JSON)."""
        return {**self.__dict__, "merge": self.merge.to_json()}


def partition_wanted(config: MapperConfig, num_images: int) -> bool:
    """Whether ``mapper.partition`` asks for partitioned mapping of ``num_images`` images."""
    return config.partition == "on" or (config.partition == "auto" and num_images > config.partition_auto_min_images)


def map_partitioned(
    database_path: Path,
    image_dir: Path | None,
    config: MapperConfig,
    parallel: ParallelConfig,
    keep_dir: Path,
    observers: Sequence[Any] = (),
    *,
    task: Callable[..., dict[str, Any]] | None = None,
) -> tuple[list[pycolmap.Reconstruction], PartitionReport]:
    """Partitioned mapping: :func:`partition.partition_database`, :func:`map_clusters` (kept in
    ``keep_dir``), :func:`mapper.merge_models`; the images still unregistered (those of clusters
    that gave no model among them) are then tried once more against the largest merged model
    (:func:`mapper.retry_images`). Returns the models (largest first) and the report; ``observers`` receive the
    merge's and the retry's events (the clusters' own stay on their workers).
    """
    from .mapper import MergeReport, merge_models, retry_images

    seconds: dict[str, float] = {}
    start = time.perf_counter()
    clusters = partition_database(
        database_path, config.partition_max_images, config.partition_overlap, config.min_num_matches
    )
    seconds["partition"] = time.perf_counter() - start
    logger.info(
        "%d cluster(s) of %s images (+ overlap %s)",
        len(clusters),
        "/".join(str(len(c.core)) for c in clusters),
        "/".join(str(len(c.overlap)) for c in clusters),
    )
    start = time.perf_counter()
    outcomes = map_clusters(database_path, image_dir, config, clusters, parallel, keep_dir, task=task)
    seconds["clusters"] = time.perf_counter() - start
    failed = [o for o in outcomes if not o.models]
    for outcome in failed:
        logger.warning("%s gave no model: %s", outcome.cluster.name, outcome.error or "too few images registered")
    named = [(f"{o.cluster.name}/{k}", model) for o in outcomes for k, model in enumerate(o.models)]
    start = time.perf_counter()
    models, merge = merge_models(database_path, named, config, observers, image_dir) if named else ([], MergeReport())
    seconds["merge"] = time.perf_counter() - start
    start = time.perf_counter()
    # Images a cluster did not register (or that failed with its cluster) may register against
    # the merged model, which sees more of their neighbours.
    registered = {m.images[i].name for m in models for i in m.reg_image_ids()}
    retried = sorted({name for cluster in clusters for name in cluster.images} - registered)
    models, recovered = retry_images(database_path, image_dir, config, models, retried, observers)
    seconds["retry"] = time.perf_counter() - start
    report = PartitionReport(
        clusters=[
            {
                "name": o.cluster.name,
                "core": len(o.cluster.core),
                "overlap": len(o.cluster.overlap),
                "models": [m.num_reg_images() for m in o.models],
                "seconds": round(o.seconds, 2),
                "kept": o.kept,
                "error": o.error,
            }
            for o in outcomes
        ],
        merge=merge,
        failed=[o.cluster.name for o in failed],
        retried=retried,
        recovered=recovered,
        seconds={k: round(v, 2) for k, v in seconds.items()},
    )
    return models, report


@dataclass
class ClusterOutcome:
    """What mapping one cluster gave: its models (largest first), or the error it failed with."""

    cluster: Cluster
    models: list[pycolmap.Reconstruction]
    seconds: float = 0.0  # the task's own mapping time (0 for a kept model)
    kept: bool = False  # read from the output folder, mapped by an earlier run
    error: str = ""


def map_clusters(
    database_path: Path,
    image_dir: Path | None,
    config: MapperConfig,
    clusters: Sequence[Cluster],
    parallel: ParallelConfig,
    keep_dir: Path,
    *,
    task: Callable[..., dict[str, Any]] | None = None,
) -> list[ClusterOutcome]:
    """Each cluster mapped by :func:`mapper.run_mapper` on its images, as a Ray task; outcomes in
    the order of ``clusters``.

    A cluster's models are kept in ``keep_dir/<name>-<key>/`` (:func:`map_cluster`); a cluster
    found there is read, not mapped again. Each task gets ``config.num_threads`` shared among the
    workers (at least one thread), and neither σ_f nor point colours (the merge's model gets
    them). ``task`` replaces :func:`map_cluster` (for tests).
    """
    keep_dir = Path(keep_dir)
    keep_dir.mkdir(parents=True, exist_ok=True)
    for leftover in keep_dir.glob("*.tmp-*"):  # a task killed while writing
        shutil.rmtree(leftover, ignore_errors=True)
    outcomes: dict[int, ClusterOutcome] = {}
    missing = []
    for k, cluster in enumerate(clusters):
        folder = cluster_folder(keep_dir, cluster)
        if (folder / "cluster.json").is_file():
            seconds = json.loads((folder / "cluster.json").read_text())["seconds"]
            outcomes[k] = ClusterOutcome(cluster, _read_models(folder), seconds, kept=True)
        else:
            missing.append(k)
    logger.info("%d cluster(s) kept, %d to map on Ray", len(clusters) - len(missing), len(missing))
    threads = max(1, (config.num_threads if config.num_threads > 0 else os.cpu_count() or 1) // parallel.workers)
    # σ_f and point colours come from the merged model: a cluster's own would be thrown away.
    task_config = replace(config, num_threads=threads, focal_uncertainty=False, extract_colors=False)

    def land(j: int, report: dict[str, Any]) -> None:
        cluster = clusters[missing[j]]
        models = [] if report["error"] else _read_models(cluster_folder(keep_dir, cluster))
        outcomes[missing[j]] = ClusterOutcome(cluster, models, report["seconds"], error=report["error"])
        logger.info(
            "%s: %s in %.1f s", cluster.name, "+".join(str(m.num_reg_images()) for m in models), report["seconds"]
        )

    def fail(j: int, error: Exception) -> None:
        cluster = clusters[missing[j]]
        logger.warning("%s failed after its retries: %s", cluster.name, error)
        outcomes[missing[j]] = ClusterOutcome(cluster, [], error=f"{type(error).__name__}: {error}")

    run_tasks(
        task or map_cluster,
        [(Path(database_path), image_dir, task_config, clusters[k], keep_dir) for k in missing],
        parallel,
        land,
        fail,
    )
    return [outcomes[k] for k in range(len(clusters))]


def cluster_folder(keep_dir: Path, cluster: Cluster) -> Path:
    """Where a cluster's models are kept: its name and the digest of its images."""
    return Path(keep_dir) / f"{cluster.name}-{cluster.key}"


def map_cluster(
    database_path: Path, image_dir: Path | None, config: MapperConfig, cluster: Cluster, keep_dir: Path
) -> dict[str, Any]:
    """The work of one mapping task: the cluster's models written to ``<folder>/<k>/`` beside a
    ``cluster.json`` (written last), all in a scratch folder renamed into place.

    A mapping error is the cluster's (retrying the task would repeat it): it is returned as
    ``error`` and nothing is kept, so that a rerun tries again. Returns ``cluster.json``'s content.
    """
    from .mapper import run_mapper

    start = time.perf_counter()
    error = ""
    try:
        # On a copy of its own: pycolmap opens a database for writing, and tasks opening the
        # shared one at the same moment failed now and then ("No registered database factory
        # succeeded").
        with tempfile.TemporaryDirectory(prefix="p35p-mapping-") as scratch:
            database = Path(scratch) / "database.db"
            _backup(database_path, database)
            models = run_mapper(database, image_dir, config, image_names=cluster.images)
    except Exception as failure:  # noqa: BLE001 - any failure of the mapper is this cluster's, reported by name
        models, error = [], f"{type(failure).__name__}: {failure}"
    models.sort(key=lambda m: -m.num_reg_images())
    report = {
        "name": cluster.name,
        "images": list(cluster.images),
        "models": [m.num_reg_images() for m in models],
        "seconds": round(time.perf_counter() - start, 3),
        "error": error,
    }
    if error:
        return report
    target = cluster_folder(keep_dir, cluster)
    scratch = target.with_name(f"{target.name}.tmp-{uuid.uuid4().hex[:8]}")
    scratch.mkdir(parents=True)
    for k, model in enumerate(models):
        (scratch / str(k)).mkdir()
        model.write(scratch / str(k))
    (scratch / "cluster.json").write_text(json.dumps(report, indent=1))
    try:
        scratch.rename(target)
    except OSError:  # another attempt of this task landed first: its models are as good
        shutil.rmtree(scratch, ignore_errors=True)
    return report


def _read_models(folder: Path) -> list[pycolmap.Reconstruction]:
    folders = sorted((path for path in folder.iterdir() if path.is_dir()), key=lambda path: int(path.name))
    return [load_model(path) for path in folders]
