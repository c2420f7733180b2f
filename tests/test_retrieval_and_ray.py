"""Unordered collections: retrieval matching chosen by "auto", and the Ray fan-out of features
and matching (same database as the local path; a worker killed mid-shard costs nothing)."""

from __future__ import annotations

import os
import shutil
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm import matching, parallel
from p35p_sfm.config import Config
from p35p_sfm.features import FeaturesConfig
from p35p_sfm.mapper import MapperConfig
from p35p_sfm.matching import MatchingConfig, looks_like_sequence
from p35p_sfm.parallel import ParallelConfig, extract_features_parallel, match_features_parallel
from p35p_sfm.pipeline import reconstruct
from p35p_sfm.synthetic import overlapping_pairs, render_strip_images

FEATURES = FeaturesConfig(num_threads=2)
RAY = ParallelConfig(backend="ray", workers=2, images_per_task=3, pairs_per_task=6)


def test_only_video_frames_look_like_a_sequence() -> None:
    frames = [f"video/frame_{k:05d}.jpg" for k in range(0, 60, 2)]
    assert looks_like_sequence(frames)
    assert looks_like_sequence(frames, ["2024:01:01 10:00:%02d" % (k // 2) for k in range(30)])
    assert not looks_like_sequence(frames, ["2024:01:01 10:00:%02d" % ((29 - k) // 2) for k in range(30)])
    assert not looks_like_sequence([f"IMG_{k:04d}.JPG" for k in (412, 413, 415, 420, 433)])  # gaps: photos
    assert not looks_like_sequence([f"IMG_{k:04d}.JPG" for k in range(5)] + [f"PXL_{k:04d}.jpg" for k in range(5)])
    assert not looks_like_sequence(["3fa1c2d0.png", "77b0e912.png", "a0c43f11.png", "e1d2c3b4.png"])


@pytest.fixture(scope="module")
def strip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """14 rendered 480×360 images along a wall under random names, each overlapping ±3 neighbours."""
    folder = tmp_path_factory.mktemp("strip")
    truth = render_strip_images(folder, num_images=14, width=480, height=360, points_per_image=200, overlap=3, seed=3)
    return folder, truth


def test_auto_retrieves_pairs_of_shuffled_names_and_every_image_registers(strip, tmp_path: Path) -> None:
    folder, truth = strip
    config = Config(
        features=FEATURES,
        matching=MatchingConfig(exhaustive_max_images=8, vocabtree_num_images=6, num_threads=2),
        mapper=MapperConfig(num_threads=2),
    )
    summary = reconstruct(folder, tmp_path / "out", config)
    database = tmp_path / "out" / "database.db"
    with sqlite3.connect(database) as db:
        names = sorted(name for (name,) in db.execute("SELECT name FROM images"))
        assert matching.matching_method(config.matching, names) == "vocabtree"
        ids = dict(db.execute("SELECT image_id, name FROM images"))
        matched = {
            tuple(sorted((ids[p // 2147483647], ids[p % 2147483647])))
            for (p,) in db.execute("SELECT pair_id FROM matches")
        }
    true_pairs = overlapping_pairs(truth)
    found = len(true_pairs & matched) / len(true_pairs)
    print(f"true overlapping pairs found by retrieval: {found:.0%} ({len(matched)} pairs matched)")
    assert len(matched) < 14 * 13 / 2  # not exhaustive
    assert len(summary.models) == 1 and summary.num_registered == 14
    # Neighbours that share many points are found; the misses are the far ends of the overlap.
    strong = overlapping_pairs(truth, min_shared=60)
    assert len(strong & matched) / len(strong) >= 0.85
    assert found >= 0.7


def test_reconstruct_on_ray_gives_the_local_model_and_ends_ray_before_mapping(strip, tmp_path: Path) -> None:
    """A whole run on an embedded Ray: every image registers, as in the local run above, and the
    session it started is over before the mapper's first event (placed before this module's
    Ray-cluster fixture, which would keep a session of its own running)."""
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized(), "a Ray session was left running by an earlier test"
    folder, _ = strip
    config = Config(
        features=FEATURES,
        matching=MatchingConfig(exhaustive_max_images=8, vocabtree_num_images=6, num_threads=2),
        mapper=MapperConfig(num_threads=2),
        parallel=RAY,
    )
    ray_up_while_mapping: list[bool] = []
    summary = reconstruct(
        folder, tmp_path / "out", config, observers=[lambda _: ray_up_while_mapping.append(ray.is_initialized())]
    )
    assert len(summary.models) == 1 and summary.num_registered == 14
    assert ray_up_while_mapping and not any(ray_up_while_mapping)


def test_ray_session_ends_only_a_session_it_started(monkeypatch) -> None:
    ray = pytest.importorskip("ray")
    up = {"now": False}
    calls: list[str] = []
    monkeypatch.setattr(ray, "is_initialized", lambda: up["now"])
    monkeypatch.setattr(ray, "init", lambda **kw: (calls.append(f"init {kw.get('address', '')}"), up.update(now=True)))
    monkeypatch.setattr(ray, "shutdown", lambda: (calls.append("shutdown"), up.update(now=False)))
    with parallel.ray_session(RAY):
        assert up["now"]
    assert calls == ["init ", "shutdown"] and not up["now"]
    calls.clear()
    with (
        pytest.raises(RuntimeError, match="a step failed"),
        parallel.ray_session(ParallelConfig(backend="ray", address="head:6379")),
    ):
        raise RuntimeError("a step failed")
    assert calls == ["init head:6379", "shutdown"] and not up["now"]  # joined, and left, on error too
    calls.clear()
    up["now"] = True  # the caller's session
    with parallel.ray_session(RAY):
        pass
    with parallel.ray_session(ParallelConfig()):
        pass
    assert calls == [] and up["now"]
    up["now"] = False
    with parallel.ray_session(ParallelConfig()):  # local: Ray is not started
        assert not up["now"]
    assert calls == []


def _eight_image_database(small: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    """A database in a folder of its own with the features of the first 8 of ``small``'s images."""
    database = tmp_path / "db" / "database.db"
    database.parent.mkdir()
    names = sorted(p.name for p in small.iterdir())
    extract_features_parallel(small, database, FEATURES, ParallelConfig(), image_names=names[:8])
    return database, names


def test_the_trained_vocabulary_is_kept_beside_the_database(small: Path, tmp_path: Path, monkeypatch) -> None:
    """Matching and a later reconstruct retrieve with one vocabulary (no second training, the same
    pairs); new features give a new one, which replaces the old."""
    database, names = _eight_image_database(small, tmp_path)
    config = MatchingConfig(method="vocabtree", vocabtree_num_images=4, num_threads=2)
    trained = []
    train = matching.train_visual_index
    monkeypatch.setattr(matching, "train_visual_index", lambda *a, **k: trained.append(1) or train(*a, **k))
    first = matching.plan_pairs(database, config, tmp_path)
    kept = list(database.parent.glob("database.db.vocabulary-*.bin"))
    assert len(trained) == 1 and len(kept) == 1
    # Reused, not trained again; and retrieval plans one list every time (on 2 threads
    # pycolmap's queries differed in 7 of 25 such runs of 8 plans).
    # The kept plan is removed before each, so that retrieval runs every time.
    for _ in range(7):
        _remove_kept_plans(database)
        assert matching.plan_pairs(database, config, tmp_path) == first
    assert len(trained) == 1
    extract_features_parallel(small, database, FEATURES, ParallelConfig(), image_names=names[:10])
    matching.plan_pairs(database, config, tmp_path)
    assert len(trained) == 2
    again = list(database.parent.glob("database.db.vocabulary-*.bin"))
    assert len(again) == 1 and again != kept
    assert not [p for p in database.parent.iterdir() if ".tmp" in p.name]
    # A folder that cannot take it: the vocabulary serves this run from the scratch folder.
    again[0].unlink()

    def refuse(*args) -> None:
        raise PermissionError("read-only")

    monkeypatch.setattr(os, "replace", refuse)
    path = matching.collection_vocabulary(database, config, tmp_path)
    assert path.parent == tmp_path and path.is_file()
    assert not list(database.parent.glob("database.db.vocabulary-*"))


def _remove_kept_plans(database: Path) -> None:
    for plan in database.parent.glob("database.db.pairs-*.txt"):
        plan.unlink()


def test_the_retrieval_plan_is_kept_beside_the_database(small: Path, tmp_path: Path, monkeypatch) -> None:
    """A second plan of the same database reads the first's pairs instead of retrieving again;
    other features plan afresh and replace it; a damaged plan file is ignored and rewritten."""
    database, names = _eight_image_database(small, tmp_path)
    config = MatchingConfig(method="vocabtree", vocabtree_num_images=4, num_threads=2)
    retrievals = []
    generator = pycolmap.VocabTreePairGenerator
    monkeypatch.setattr(pycolmap, "VocabTreePairGenerator", lambda *a: retrievals.append(1) or generator(*a))
    first = matching.plan_pairs(database, config, tmp_path)
    plans = list(database.parent.glob("database.db.pairs-*.txt"))
    assert len(retrievals) == 1 and len(plans) == 1
    assert matching.plan_pairs(database, config, tmp_path) == first and len(retrievals) == 1
    # Another number of neighbours is another plan.
    other = MatchingConfig(method="vocabtree", vocabtree_num_images=2, num_threads=2)
    assert matching.plan_pairs(database, other, tmp_path) != first and len(retrievals) == 2
    assert matching.plan_pairs(database, config, tmp_path) == first and len(retrievals) == 3
    # A copy of the database with its kept files, under another name: the same plan, not retrieved.
    copy = database.with_name("copy.db")
    for kept in database.parent.glob("database.db*"):
        shutil.copy(kept, copy.with_name("copy.db" + kept.name.removeprefix("database.db")))
    assert matching.plan_pairs(copy, config, tmp_path) == first and len(retrievals) == 3
    # A damaged file: ignored, retrieved again, rewritten.
    plans = list(database.parent.glob("database.db.pairs-*.txt"))
    plans[0].write_text("1 999\nnot a pair\n")
    assert matching.plan_pairs(database, config, tmp_path) == first and len(retrievals) == 4
    assert matching.plan_pairs(database, config, tmp_path) == first and len(retrievals) == 4
    # New features: a new vocabulary, a new plan, the old one gone.
    extract_features_parallel(small, database, FEATURES, ParallelConfig(), image_names=names[:10])
    _, pairs = matching.plan_pairs(database, config, tmp_path)
    assert len(retrievals) == 5 and max(b for _, b in pairs) > max(b for _, b in first[1])
    assert len(list(database.parent.glob("database.db.pairs-*.txt"))) == 1


def test_retrieval_in_shards_of_query_images_gives_the_whole_plan(small: Path, tmp_path: Path) -> None:
    """What the Ray backend relies on to fan retrieval out: the union of shards' pairs is the plan."""
    database, _ = _eight_image_database(small, tmp_path)
    config = MatchingConfig(method="vocabtree", vocabtree_num_images=3, num_threads=2)
    _, whole = matching.plan_pairs(database, config, tmp_path)
    (vocabulary,) = database.parent.glob("database.db.vocabulary-*.bin")
    with_vocabulary = MatchingConfig(method="vocabtree", vocabtree_num_images=3, vocabtree_path=str(vocabulary))
    ids = list(range(1, 9))
    assert matching.retrieve_pairs(database, with_vocabulary) == whole
    shards = [matching.retrieve_pairs(database, with_vocabulary, ids[k::3]) for k in range(3)]
    assert all(shards) and sorted(set().union(*shards)) == whole
    assert all(a in ids[k::3] or b in ids[k::3] for k, shard in enumerate(shards) for a, b in shard)
    assert matching.retrieve_pairs(database, with_vocabulary, []) == []
    with pytest.raises(ValueError, match="vocabtree_path"):
        matching.retrieve_pairs(database, config, ids)


@pytest.mark.parametrize(
    ("count", "per_task", "workers"), [(7327, 400, 2), (300, 8, 2), (5, 8, 2), (1, 8, 4), (0, 8, 2)]
)
def test_shards_are_even_and_keep_every_worker_busy(count: int, per_task: int, workers: int) -> None:
    items = list(range(count))
    shards = parallel.even_shards(items, per_task, workers)
    assert [i for shard in shards for i in shard] == items  # all of them, once, in order
    assert all(1 <= len(shard) <= per_task for shard in shards)
    if shards:
        assert max(map(len, shards)) - min(map(len, shards)) <= 1
        assert len(shards) % workers == 0 or len(shards) == count


def test_pair_shards_hold_every_pair_once_and_read_fewer_images() -> None:
    """Retrieval-like pairs (each image with 30 others at random): the block order keeps the
    shards even and cuts the images a shard's task must read."""
    rng = np.random.default_rng(0)
    pairs = sorted({tuple(sorted((int(a), int(b)))) for a in range(1, 301) for b in rng.choice(300, 30) + 1 if a != b})
    shards = parallel.pair_shards(pairs, 1000, 2)
    assert sorted(pair for shard in shards for pair in shard) == pairs
    assert [len(shard) for shard in shards] == [len(shard) for shard in parallel.even_shards(pairs, 1000, 2)]

    def reads(cut: list[list[tuple[int, int]]]) -> int:
        return sum(len({i for pair in shard for i in pair}) for shard in cut)

    assert reads(shards) < 0.85 * reads(parallel.even_shards(pairs, 1000, 2))
    assert parallel.pair_shards([], 1000, 2) == []


def test_the_vocabulary_is_trained_the_same_way_every_time(tmp_path: Path) -> None:
    """On 2 threads pycolmap's k-means gave another vocabulary each run, even on 5000 descriptors."""
    rng = np.random.default_rng(0)
    descriptors = [rng.integers(0, 60, (500, 128), dtype=np.uint8) for _ in range(10)]
    for k in range(3):
        matching.train_visual_index(descriptors, 100, tmp_path / f"vocabulary-{k}.bin")
    trained = [(tmp_path / f"vocabulary-{k}.bin").read_bytes() for k in range(3)]
    assert trained[0] == trained[1] == trained[2]


def _table(database: Path, table: str, key: str) -> dict:
    """Rows of ``table`` keyed by image name(s) instead of ids (sorted, comparable)."""
    with sqlite3.connect(database) as db:
        ids = dict(db.execute("SELECT image_id, name FROM images"))
        rows = db.execute(f"SELECT * FROM {table}").fetchall()
        columns = [c[1] for c in db.execute(f"PRAGMA table_info({table})")]
    out = {}
    for row in rows:
        record = dict(zip(columns, row))
        value = record.pop(key)
        name = ids[value] if key == "image_id" else (ids[value // 2147483647], ids[value % 2147483647])
        out[name] = record
    return out


def _content(database: Path) -> dict:
    return {
        "keypoints": _table(database, "keypoints", "image_id"),
        "descriptors": _table(database, "descriptors", "image_id"),
        "matches": _table(database, "matches", "pair_id"),
        "two_view_geometries": _table(database, "two_view_geometries", "pair_id"),
    }


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # Tasks defined in this test module travel by value (the workers cannot import it).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def small(strip) -> Path:
    return strip[0]


@pytest.mark.parametrize("method", ["exhaustive", "vocabtree"])
def test_ray_gives_the_local_database(small: Path, tmp_path: Path, ray_cluster, method: str, monkeypatch) -> None:
    config = MatchingConfig(method=method, vocabtree_num_images=4, num_threads=2)
    retrieval_shards: list[list[int]] = []
    run_tasks = parallel.run_tasks

    def recording(function, arguments, *rest):
        if function is parallel.retrieve_shard:
            retrieval_shards.extend(ids for _, _, ids in arguments)
        return run_tasks(function, arguments, *rest)

    monkeypatch.setattr(parallel, "run_tasks", recording)
    local, remote = tmp_path / "local.db", tmp_path / "ray.db"
    names = sorted(p.name for p in small.iterdir())[:8]
    extract_features_parallel(small, local, FEATURES, ParallelConfig(), image_names=names)
    match_features_parallel(local, config, ParallelConfig())
    extract_features_parallel(small, remote, FEATURES, RAY, image_names=names)
    match_features_parallel(remote, config, RAY)
    expected, got = _content(local), _content(remote)
    # Retrieval ran as one task per worker, its query images split between them.
    assert sorted(map(len, retrieval_shards)) == ([] if method == "exhaustive" else [4, 4])
    assert len(expected["keypoints"]) == 8
    assert len(expected["matches"]) == 28 if method == "exhaustive" else 8 <= len(expected["matches"]) < 28
    for table in expected:
        assert got[table].keys() == expected[table].keys(), table
        assert got[table] == expected[table], table


def _crash_once(marker: Path, work, *args):
    """The shard's work, but the worker process dies the first time (no exception: os._exit)."""
    if not marker.exists():
        marker.write_text("crashed")
        os._exit(1)
    return work(*args)


def _extract_crashing(image_dir, names, config):
    return _crash_once(Path(str(image_dir) + ".crashed-features"), parallel.extract_shard, image_dir, names, config)


def _match_crashing(snapshot, pairs, config):
    return _crash_once(Path(str(snapshot) + ".crashed"), parallel.match_shard, snapshot, pairs, config)


def test_a_killed_worker_is_retried_with_nothing_lost_or_doubled(small: Path, tmp_path: Path, ray_cluster) -> None:
    names = sorted(p.name for p in small.iterdir())[:6]
    images = tmp_path / "images"
    images.mkdir()
    for name in names:
        (images / name).write_bytes((small / name).read_bytes())
    config = MatchingConfig(method="exhaustive", num_threads=2)
    reference = tmp_path / "reference.db"
    extract_features_parallel(images, reference, FEATURES, RAY)
    match_features_parallel(reference, config, RAY)

    database = tmp_path / "database.db"
    extract_features_parallel(images, database, FEATURES, RAY, task=_extract_crashing)
    match_features_parallel(database, config, RAY, task=_match_crashing)
    assert Path(str(images) + ".crashed-features").exists()
    assert (tmp_path / "database.db.features-snapshot.crashed").exists()
    assert _content(database) == _content(reference)
    with sqlite3.connect(database) as db:
        assert db.execute("SELECT COUNT(*) FROM keypoints").fetchone() == (6,)
        assert db.execute("SELECT COUNT(*) FROM matches").fetchone() == (15,)
