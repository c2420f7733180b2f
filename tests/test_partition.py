"""Partitioned mapping: the view graph's clusters, mapped apart and merged into one model."""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm import parallel
from p35p_sfm.config import Config
from p35p_sfm.io import load_model
from p35p_sfm.mapper import MapperConfig
from p35p_sfm.parallel import ParallelConfig
from p35p_sfm.partition import ViewGraph, partition_database, partition_view_graph, read_view_graph
from p35p_sfm.pipeline import reconstruct
from p35p_sfm.synthetic import synthesize_scene_database, synthesize_strip_database


@pytest.fixture(scope="module")
def strip_database(tmp_path_factory) -> tuple[Path, object]:
    database = tmp_path_factory.mktemp("strip") / "database.db"
    truth = synthesize_strip_database(database, num_images=40, seed=1)
    return database, truth


def test_the_partition_covers_every_image_and_repeats(strip_database) -> None:
    database, truth = strip_database
    clusters = partition_database(database, max_images=16, overlap=4)
    assert 2 <= len(clusters) <= 4
    assert [c.name for c in clusters] == [f"cluster-{k:02d}" for k in range(len(clusters))]
    cores = [set(c.core) for c in clusters]
    assert all(len(core) <= 16 for core in cores)
    # Each image is in exactly one core; the overlap images are other clusters' cores.
    assert sorted(name for c in clusters for name in c.core) == sorted(i.name for i in truth.images.values())
    for cluster in clusters:
        assert not set(cluster.overlap) & set(cluster.core)
        assert 0 < len(cluster.overlap) <= 4 * (len(clusters) - 1)
    # Neighbouring clusters share images: the strip's clusters form a connected chain of overlaps.
    linked = {0}
    for _ in clusters:
        linked |= {k for k, c in enumerate(clusters) for j in linked if set(c.images) & set(clusters[j].images)}
    assert linked == set(range(len(clusters)))
    assert partition_database(database, max_images=16, overlap=4) == clusters
    assert len({c.key for c in clusters}) == len(clusters)


def test_parts_metis_leaves_a_little_too_large_are_evened_out(strip_database) -> None:
    database, _ = strip_database
    # METIS cuts the 40 images 22 + 18: two images move across instead of a third cluster of 2.
    clusters = partition_database(database, max_images=20, overlap=6)
    assert [(len(c.core), len(c.overlap)) for c in clusters] == [(20, 6), (20, 6)]
    # The overlap goes on past the images on the cut (each image of the strip links 8 others).
    assert len(set(clusters[0].images) & set(clusters[1].images)) == 12


def test_small_parts_are_packed_and_isolated_images_kept() -> None:
    # Two triangles and an image without pairs: fits one cluster of 8; two of 4 with 3 + 3 + 1.
    names = [f"{k}.png" for k in range(7)]
    edges = np.array([[0, 1], [1, 2], [0, 2], [3, 4], [4, 5], [3, 5]])
    graph = ViewGraph(names, edges, np.full(len(edges), 100))
    (whole,) = partition_view_graph(graph, max_images=8, overlap=2)
    assert sorted(whole.core) == names and whole.overlap == ()
    packed = partition_view_graph(graph, max_images=4, overlap=2)
    assert [len(c.core) for c in packed] == [4, 3]
    assert all(c.overlap == () for c in packed)  # no verified pair across them: nothing to share
    assert sorted(n for c in packed for n in c.core) == names


def test_the_overlap_takes_the_strongest_links(strip_database) -> None:
    database, _ = strip_database
    graph = read_view_graph(database)
    clusters = partition_view_graph(graph, max_images=16, overlap=1)
    index = {name: k for k, name in enumerate(graph.names)}
    for cluster in clusters:
        core = {index[n] for n in cluster.core}
        for guest in cluster.overlap:
            g = index[guest]
            weight = sum(w for (a, b), w in zip(graph.edges.tolist(), graph.weights) if {a, b} & {g} and {a, b} & core)
            assert weight > 0


def test_auto_partitions_only_above_its_threshold() -> None:
    auto = MapperConfig(partition="auto")
    threshold = auto.partition_auto_min_images
    assert not parallel.partition_wanted(auto, threshold)
    assert parallel.partition_wanted(auto, threshold + 1)
    assert parallel.partition_wanted(MapperConfig(partition="on"), 2)
    assert not parallel.partition_wanted(MapperConfig(partition="off"), 10 * threshold)
    with pytest.raises(ValueError, match="partition must be one of"):
        MapperConfig(partition="yes")


# -- mapped on Ray and merged

RAY = ParallelConfig(backend="ray", workers=2, max_retries=2)
PARTITIONED = MapperConfig(partition="on", partition_max_images=16, partition_overlap=4, extract_colors=False)


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    ray = pytest.importorskip("ray")
    # Ray's workers put the driver's working directory on their path: from the checkout they
    # would import its p35p_sfm, which has no native core, in place of the installed one.
    here = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("ray"))
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        os.chdir(here)
    # Tasks defined in this test module travel by value (the workers cannot import it).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def _errors(rec: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation (°), centre (scene units) and relative focal errors after a Sim(3) to the truth."""
    aligned = pycolmap.Reconstruction(rec)
    aligned.transform(pycolmap.align_reconstructions_via_proj_centers(rec, truth, max_proj_center_error=0.5))
    rotation, centre, focal = [], [], []
    for image_id in aligned.reg_image_ids():
        image, true = aligned.images[image_id], truth.images[image_id]
        rotation.append(
            np.degrees((image.cam_from_world().rotation * true.cam_from_world().rotation.inverse()).angle())
        )
        centre.append(np.linalg.norm(image.projection_center() - true.projection_center()))
        focal.append(
            abs(aligned.cameras[image.camera_id].focal_length / truth.cameras[true.camera_id].focal_length - 1)
        )
    return np.array(rotation), np.array(centre), np.array(focal)


def test_reconstruct_partitioned_gives_the_single_process_model(strip_database, tmp_path: Path, ray_cluster) -> None:
    database, truth = strip_database
    (tmp_path / "images").mkdir()
    summaries = {}
    for mode in ("off", "on"):
        config = Config(mapper=dataclasses.replace(PARTITIONED, partition=mode), parallel=RAY)
        out = tmp_path / mode
        summaries[mode] = reconstruct(tmp_path / "images", out, config, database_path=database)
    partition = summaries["on"].partition
    assert summaries["off"].partition is None
    assert len(partition["clusters"]) == 3 and partition["failed"] == [] and partition["merge"]["apart"] == []
    assert len(partition["merge"]["joined"]) == 2
    assert [m["num_registered"] for m in summaries["on"].models] == [40]
    # Every image has its σ_f from the merged model's adjustment, as in the single-process run.
    assert all(image["focal_sigma"] is not None for image in summaries["on"].models[0]["images"])
    errors = {mode: _errors(load_model(tmp_path / mode / "sparse" / "0"), truth) for mode in summaries}
    for (single, partitioned), tolerance in zip(zip(errors["off"], errors["on"]), (1.1, 1.1, 1.1)):
        assert np.median(partitioned) <= tolerance * np.median(single) + 1e-3
        assert partitioned.max() <= tolerance * single.max() + 1e-3
    assert errors["on"][2].max() < 0.05  # focal lengths within 5 % of the truth


def _crash_once(database, image_dir, config, cluster, keep_dir):
    """The cluster's task, but the first worker to run one dies (no exception: os._exit)."""
    marker = Path(keep_dir).parent / "crashed"
    if not marker.exists():
        marker.write_text(cluster.name)
        os._exit(1)
    return parallel.map_cluster(database, image_dir, config, cluster, keep_dir)


def _recorded(database, image_dir, config, cluster, keep_dir):
    """The cluster's task, leaving a note of the cluster it mapped."""
    (Path(keep_dir).parent / f"mapped-{cluster.name}").write_text("")
    return parallel.map_cluster(database, image_dir, config, cluster, keep_dir)


def test_a_killed_worker_is_retried_and_a_rerun_maps_only_what_is_missing(
    strip_database, tmp_path: Path, ray_cluster
) -> None:
    database, _ = strip_database
    keep = tmp_path / "clusters"
    marker = tmp_path / "crashed"
    models, report = parallel.map_partitioned(database, None, PARTITIONED, RAY, keep, task=_crash_once)
    assert marker.exists() and report.failed == []
    assert [m.num_reg_images() for m in models] == [40]
    folders = sorted(keep.iterdir())
    assert len(folders) == 3 and all((f / "cluster.json").is_file() for f in folders)
    # An interrupted run: one cluster's model missing (and a half-written one left behind).
    shutil.rmtree(folders[1])
    (keep / f"{folders[1].name}.tmp-deadbeef").mkdir()
    models, report = parallel.map_partitioned(database, None, PARTITIONED, RAY, keep, task=_recorded)
    assert sorted(p.name for p in tmp_path.glob("mapped-*")) == [f"mapped-{folders[1].name.rsplit('-', 1)[0]}"]
    assert [c["kept"] for c in report.clusters] == [True, False, True]
    assert [m.num_reg_images() for m in models] == [40]
    assert sorted(keep.iterdir()) == folders


def _failing_second(database, image_dir, config, cluster, keep_dir):
    """The cluster's task, except that cluster-01 fails to map."""
    if cluster.name == "cluster-01":
        return {"name": cluster.name, "images": list(cluster.images), "models": [], "seconds": 0.0, "error": "boom"}
    return parallel.map_cluster(database, image_dir, config, cluster, keep_dir)


def test_a_failed_cluster_is_reported_and_its_images_tried_against_the_merged_model(
    strip_database, tmp_path: Path, ray_cluster
) -> None:
    database, _ = strip_database
    clusters = partition_database(database, max_images=16, overlap=4)
    models, report = parallel.map_partitioned(database, None, PARTITIONED, RAY, tmp_path, task=_failing_second)
    assert report.failed == ["cluster-01"]
    assert report.clusters[1]["error"] == "boom"
    elsewhere = {name for c in clusters if c.name != "cluster-01" for name in c.images}
    # Its images no other cluster held are tried (with any image a cluster left unregistered).
    assert set(clusters[1].images) - elsewhere <= set(report.retried)
    assert len(report.recovered) >= 0.9 * len(report.retried)
    assert models[0].num_reg_images() >= 38


def test_clusters_sharing_no_images_are_not_merged_and_are_reported(tmp_path: Path, ray_cluster) -> None:
    database = tmp_path / "database.db"
    synthesize_scene_database(database, num_images=16, num_groups=2, seed=3)
    clusters = partition_database(database, max_images=8, overlap=4)
    assert len(clusters) == 2 and all(c.overlap == () for c in clusters)
    config = dataclasses.replace(PARTITIONED, partition_max_images=8)
    models, report = parallel.map_partitioned(database, None, config, RAY, tmp_path / "clusters")
    assert [c["models"] for c in report.clusters] == [[8], [8]], [c["error"] for c in report.clusters]
    assert sorted(m.num_reg_images() for m in models) == [8, 8], report
    assert report.merge.joined == [], report
    assert sorted(entry["model"] for entry in report.merge.apart) == ["cluster-00/0", "cluster-01/0"], report
    assert all("shares no images or verified matches" in entry["reason"] for entry in report.merge.apart)
    assert all(entry["holds"] == [entry["model"]] for entry in report.merge.apart)
