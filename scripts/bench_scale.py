#!/usr/bin/env python
"""The cost curve on rendered unordered scenes: ours (local, and Ray) against stock pycolmap.

Scenes: ``synthetic.render_strip_images`` — cameras along a long textured wall, random file
names, each image overlapping only its neighbourhood, focal 0.6–2× the default guess. Each stage
of each variant runs in a child process of its own; the peak memory is the largest resident set
of that child and all its descendants (Ray's workers too), sampled every 0.1 s. Our variants
run stage by stage, their order alternating (see ``_run_ours_stages``); ``--rounds R`` runs
their features and matching R times each (the median is reported, every round's seconds kept).

    .venv/bin/python scripts/bench_scale.py --sizes 100 300 --out build/bench_scale

With ``--mapping-only`` the scenes are the same strip's feature/match databases written
directly (``synthetic.synthesize_strip_database``: no pictures, features or matching), and only
the mapping is compared, on one database per size: ``ours`` (``p35p-sfm reconstruct`` on the
database, one process, ``mapper.num_threads=2``), ``ours-partitioned`` (``mapper.partition=on``,
embedded Ray, 2 workers of one thread each), ``stock-hierarchical`` (``pycolmap.hierarchical_mapping``,
2 workers, its clusters as large as ours) and ``stock-global`` (``pycolmap.global_mapping``,
2 threads). Each record has the share of images in the largest model, the rotation / centre /
focal errors of that model against the truth (medians and maxima, after a Sim(3) on the camera
centres), the peak memory of the largest single process beside the process tree's, and for the
partitioned run the per-cluster task times with an estimate for 8 and 32 workers (``_estimate``),
and how many of our images' σ_f cover their focal error (3 σ_f). A table follows each size. The
database and its truth stay in ``OUT/scene<N>/``; ``--reuse-scenes`` maps them again.

    .venv/bin/python scripts/bench_scale.py --mapping-only --sizes 300 --out build/bench_partition

Variants: ``ours`` (``p35p-sfm features|matching|reconstruct``, matching "auto"), ``ours-ray``
(the same with ``--backend ray --workers 2``: features and matching; its mapping is the local
code on the same database, checked equal), ``stock-exhaustive`` and ``stock-vocabtree``
(pycolmap's ``extract_features``, ``match_exhaustive`` or ``match_vocabtree`` with a vocabulary
trained on the collection the same way, ``incremental_mapping``). Results go to
``OUT/results.json`` (one record per size, variant and stage) and a table on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np

STOCK_FEATURES = """
import pycolmap, sys
db, images = sys.argv[1], sys.argv[2]
pycolmap.Database.open(db).close()
options = pycolmap.FeatureExtractionOptions(); options.use_gpu = False
pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.PER_IMAGE, extraction_options=options,
                          device=pycolmap.Device.cpu)
"""

STOCK_MATCHING = """
import pycolmap, sys, tempfile
from pathlib import Path
db, method = sys.argv[1], sys.argv[2]
options = pycolmap.FeatureMatchingOptions(); options.use_gpu = False
if method == "exhaustive":
    pycolmap.match_exhaustive(db, options, device=pycolmap.Device.cpu)
else:
    from p35p_sfm.matching import train_visual_index
    with pycolmap.Database.open(db) as d:
        descriptors = [d.read_descriptors(i.image_id).data for i in d.read_all_images()]
    scratch = tempfile.mkdtemp()
    train_visual_index(descriptors, 4096, Path(scratch) / "vocab.bin")
    pairing = pycolmap.VocabTreePairingOptions(); pairing.vocab_tree_path = str(Path(scratch) / "vocab.bin")
    pairing.num_images = 31  # as ours: 30 neighbours per image (pycolmap's default, 100, is all pairs here)
    pycolmap.match_vocabtree(db, options, pairing, device=pycolmap.Device.cpu)
"""

STOCK_MAPPING = """
import json, pycolmap, sys
from pathlib import Path
db, images, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
out.mkdir(parents=True, exist_ok=True)
models = pycolmap.incremental_mapping(db, images, out)
sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
(out / "models.json").write_text(json.dumps(sizes))
"""


STOCK_HIERARCHICAL = """
import json, pycolmap, sys
from pathlib import Path
db, images, out, leaf, overlap = sys.argv[1], sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
out.mkdir(parents=True, exist_ok=True)
options = pycolmap.HierarchicalPipelineOptions()
options.num_workers, options.num_threads = 2, 2
options.clustering_options.leaf_max_num_images, options.clustering_options.image_overlap = leaf, overlap
models = sorted(pycolmap.hierarchical_mapping(db, images, out, options).values(), key=lambda m: -m.num_reg_images())
if models:
    (out / "largest").mkdir(exist_ok=True)
    models[0].write(out / "largest")
(out / "models.json").write_text(json.dumps([m.num_reg_images() for m in models]))
"""

STOCK_GLOBAL = """
import json, pycolmap, sys
from pathlib import Path
db, images, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
out.mkdir(parents=True, exist_ok=True)
options = pycolmap.GlobalPipelineOptions()
options.num_threads = 2
models = sorted(pycolmap.global_mapping(db, images, out, options).values(), key=lambda m: -m.num_reg_images())
if models:
    (out / "largest").mkdir(exist_ok=True)
    models[0].write(out / "largest")
(out / "models.json").write_text(json.dumps([m.num_reg_images() for m in models]))
"""

MAPPING_VARIANTS = ["ours", "ours-partitioned", "stock-hierarchical", "stock-global"]


def _errors(model_dir: Path, truth) -> dict[str, float]:
    """Rotation (°), centre (share of the strip's length) and relative focal errors of the model
    in ``model_dir`` against ``truth``: medians and maxima. Centres after a Sim(3) on the camera
    centres; rotations up to the one rotation that fits them best, since the centres of a strip
    lie near a line and leave a turn about it to the Sim(3) (stock hierarchical's at 600 images:
    30° median after the Sim(3) alone)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    centres = np.array([truth.images[i].projection_center() for i in truth.reg_image_ids()])
    length = float(np.ptp(centres[:, 0]))
    sim = pycolmap.align_reconstructions_via_proj_centers(rec, truth, max_proj_center_error=0.05 * length)
    if sim is None:
        return {}
    rec.transform(sim)
    deltas, centre, focal = [], [], []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        true = truth.images[truth.find_image_with_name(image.name).image_id]
        # The world turn that takes the truth's orientation to the model's.
        deltas.append(image.cam_from_world().rotation.matrix().T @ true.cam_from_world().rotation.matrix())
        centre.append(float(np.linalg.norm(image.projection_center() - true.projection_center())) / length)
        true_focal = truth.cameras[true.camera_id].focal_length
        focal.append(abs(rec.cameras[image.camera_id].focal_length / true_focal - 1))
    u, _, vt = np.linalg.svd(np.sum(deltas, axis=0))
    mean = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt  # the chordal mean of the turns
    cosines = [(np.trace(delta @ mean.T) - 1) / 2 for delta in deltas]
    rotation = [math.degrees(math.acos(min(1.0, max(-1.0, c)))) for c in cosines]
    return {
        f"{name}_{stat}": round(float(fn(values)), 6)
        for name, values in (("rotation_deg", rotation), ("centre", centre), ("focal", focal))
        for stat, fn in (("median", np.median), ("max", np.max))
    }


def _sigma_coverage(summary: dict, truth) -> dict[str, int]:
    """How many images of the largest model state a σ_f within which (3 σ_f) their focal error
    lies, of those with a σ_f (``summary.json``)."""
    truth_focal = {image.name: image.camera.focal_length for image in truth.images.values()}
    stated = (
        [i for i in summary["models"][0]["images"] if i.get("focal_sigma") is not None] if summary["models"] else []
    )
    covered = sum(abs(i["focal_length"] - truth_focal[i["name"]]) <= 3 * i["focal_sigma"] for i in stated)
    return {"focal_sigma_covered": covered, "focal_sigma_count": len(stated)}


def _estimate(tasks: list[float], images: list[int], serial: float, n: int, overlap: int, workers: int) -> float:
    """Mapping seconds on ``workers`` (an estimate, not a measurement): the serial part measured
    (Ray, partition, merge, retry) plus one cluster of ``n / workers`` images and its overlap
    from two neighbours, at the measured seconds per cluster image (the tasks grow about
    linearly with their images on the strip)."""
    rate = sum(tasks) / sum(images)
    return serial + rate * (math.ceil(n / workers) + 2 * overlap)


def bench_mapping_size(
    n: int, variants: list[str], out: Path, seed: int, ours_set: list[str], cluster: int, reuse: bool = False
) -> list[dict]:
    """The ``--mapping-only`` comparison on one strip database of ``n`` images (module docstring);
    ``reuse``: the database and truth a previous run wrote for the same size and seed."""
    import pycolmap

    from p35p_sfm.synthetic import synthesize_strip_database

    scene = out / f"scene{n}"
    images = scene / "images"  # empty: the database holds keypoints only, nothing reads pictures
    images.mkdir(parents=True, exist_ok=True)
    database = scene / "database.db"
    written = {"num_images": n, "seed": seed}
    if reuse and (scene / "scene.json").is_file() and json.loads((scene / "scene.json").read_text()) == written:
        truth = pycolmap.Reconstruction(scene / "truth")
    else:
        truth = synthesize_strip_database(database, num_images=n, seed=seed)
        _fresh_dir(scene / "truth")
        truth.write(scene / "truth")  # for --reuse-scenes and later looks at the models
        (scene / "scene.json").write_text(json.dumps(written))
    python = sys.executable
    cli = str(Path(python).parent / "p35p-sfm")
    common = ["export.write_ply=false", "mapper.extract_colors=false", "mapper.num_threads=2", *ours_set]
    records = []
    for variant in variants:
        load_before = os.getloadavg()[0]
        work = scene / variant
        _fresh_dir(work)
        db = work / "database.db"
        shutil.copyfile(database, db)
        if variant.startswith("ours"):
            settings = list(common)
            if variant == "ours-partitioned":
                settings += ["mapper.partition=on", f"mapper.partition_max_images={cluster}"]
            command = [cli, "reconstruct", str(images), str(work / "out"), "--database", str(db)]
            command += [arg for item in settings for arg in ("--set", item)]
            command += ["--backend", "ray", "--workers", "2"] if variant == "ours-partitioned" else []
            seconds, tree_mb, process_mb, cpu_seconds = measure(command, work / "mapping.log")
            summary = json.loads((work / "out" / "summary.json").read_text())
            models = [m["num_registered"] for m in summary["models"]]
            largest = work / "out" / "sparse" / "0"
            extra = {"mapping_only_seconds": summary["timings"]["mapping"], **_sigma_coverage(summary, truth)}
            partition = summary.get("partition")
            if partition:
                tasks = [c["seconds"] for c in partition["clusters"]]
                extra_images = [c["core"] + c["overlap"] for c in partition["clusters"]]
                serial = summary["timings"]["mapping"] - partition["seconds"]["clusters"]
                extra |= {
                    "cluster_seconds": tasks,
                    "cluster_images": extra_images,
                    "phase_seconds": partition["seconds"],
                    "apart": partition["merge"]["apart"],
                    "failed": partition["failed"],
                    "focal_disagreements": len(partition["merge"]["focal_disagreements"]),
                    "estimate_seconds": {
                        w: round(_estimate(tasks, extra_images, serial, n, 50, w), 1) for w in (2, 8, 32)
                    },
                }
        else:
            script = work / "stage.py"
            if variant == "stock-hierarchical":
                script.write_text(textwrap.dedent(STOCK_HIERARCHICAL))
                args = [str(db), str(images), str(work / "sparse"), str(cluster), "50"]
            else:
                script.write_text(textwrap.dedent(STOCK_GLOBAL))
                args = [str(db), str(images), str(work / "sparse")]
            seconds, tree_mb, process_mb, cpu_seconds = measure([python, str(script), *args], work / "mapping.log")
            models = json.loads((work / "sparse" / "models.json").read_text())
            largest = work / "sparse" / "largest"
            extra = {}
        record = {
            "num_images": n,
            "variant": variant,
            "settings": ours_set if variant.startswith("ours") else [],
            "stages": {
                "mapping": {
                    "seconds": round(seconds, 2),
                    "cpu_seconds": round(cpu_seconds, 1),
                    "peak_mb": round(tree_mb, 1),
                }
            },
            "peak_process_mb": round(process_mb, 1),
            "load": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # 1-minute load average, before / after
            "models": models,
            "largest_share": round(max(models, default=0) / n, 4),
            **(_errors(largest, truth) if models else {}),
            **extra,
        }
        print(json.dumps(record), flush=True)
        records.append(record)
        (out / "results.json").write_text(json.dumps(_load(out) + [record], indent=1))
    return records


def _tree_usage(pid: int) -> dict[int, tuple[int, float]]:
    """Resident memory (bytes) and CPU seconds (user + system) so far of process ``pid`` and of
    each of its descendants, by pid."""
    import psutil

    usage: dict[int, tuple[int, float]] = {}
    try:
        root = psutil.Process(pid)
        processes = [root, *root.children(recursive=True)]
    except psutil.Error:
        return usage
    for process in processes:
        try:
            with process.oneshot():
                times = process.cpu_times()
                usage[process.pid] = (process.memory_info().rss, times.user + times.system)
        except psutil.Error:
            pass
    return usage


def run_stage(command: list[str], log: Path) -> tuple[float, float]:
    """Seconds and peak resident memory (MB, the process tree) of ``command``."""
    return measure(command, log)[:2]


def measure(command: list[str], log: Path) -> tuple[float, float, float, float]:
    """Seconds, peak resident memory of the process tree and of its largest process (MB), and the
    CPU seconds of the process tree (each process's last sample, every 0.1 s) of ``command``."""
    start = time.perf_counter()
    with log.open("w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        peak = 0
        peak_process = 0
        cpu: dict[int, float] = {}
        stop = threading.Event()

        def sample() -> None:
            nonlocal peak, peak_process
            while not stop.is_set():
                usage = _tree_usage(process.pid)
                peak = max(peak, sum(rss for rss, _ in usage.values()))
                peak_process = max(peak_process, *(rss for rss, _ in usage.values()), 0)
                cpu.update({pid: seconds for pid, (_, seconds) in usage.items()})
                time.sleep(0.1)

        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        code = process.wait()
        stop.set()
        thread.join()
    seconds = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({code}); see {log}")
    return seconds, peak / 2**20, peak_process / 2**20, sum(cpu.values())


def pair_stats(database: Path, truth_pairs: set[tuple[str, str]]) -> dict:
    import sqlite3

    with sqlite3.connect(database) as db:
        ids = dict(db.execute("SELECT image_id, name FROM images"))
        matched = {
            tuple(sorted((ids[p // 2147483647], ids[p % 2147483647])))
            for (p,) in db.execute("SELECT pair_id FROM matches")
        }
        verified = db.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0]
    return {
        "pairs_matched": len(matched),
        "pairs_verified": int(verified),
        "true_pairs": len(truth_pairs),
        "true_pairs_found": len(truth_pairs & matched) / max(1, len(truth_pairs)),
    }


def _fresh_dir(path: Path) -> None:
    """An empty folder at ``path`` (what a previous run left there is removed)."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)


def _run_ours_stages(
    variants: list[str], scene: Path, images: Path, cli: list[str], ours_set: list[str], rounds: int
) -> tuple[dict[str, dict[str, tuple[float, float]]], dict[str, dict[str, list[float]]]]:
    """Seconds and peak MB per stage of our variants, run stage by stage (every variant's
    features, then every variant's matching, then mapping), the variants' order reversed at each
    stage and round: this machine's speed drifts by up to 30 % within minutes (the same feature
    job 48 s and 37 s), so the stages compared run next to each other, neither always first.
    With ``rounds`` > 1 features and matching run that many times (each matching round from the
    features-only database, its vocabulary trained again); the seconds given are the median, the
    peak the largest, and every round's seconds are returned beside them."""
    stages: dict[str, dict[str, tuple[float, float]]] = {variant: {} for variant in variants}
    times: dict[str, dict[str, list[float]]] = {variant: {} for variant in variants}

    def extra(variant: str) -> list[str]:
        ray = ["--backend", "ray", "--workers", "2"] if variant == "ours-ray" else []
        return ray + [arg for item in ours_set for arg in ("--set", item)]

    def reset(variant: str, stage: str) -> None:
        work, db = scene / variant, scene / variant / "database.db"
        if stage == "features":
            _fresh_dir(work)
            return
        features_only = work / "features-only.db"
        if not features_only.exists():
            shutil.copyfile(db, features_only)
        shutil.copyfile(features_only, db)
        for kept in (*work.glob("database.db.vocabulary-*"), *work.glob("database.db.pairs-*")):
            kept.unlink()

    order = list(variants)
    for stage in ("features", "matching", "mapping"):
        for _ in range(rounds if stage != "mapping" else 1):
            for variant in order:
                work, db = scene / variant, scene / variant / "database.db"
                if stage == "mapping":
                    if variant != "ours":  # the Ray variant's mapping is the local code: not run twice
                        continue
                    command = [*cli, "reconstruct", str(images), str(work / "out"), "--database", str(db)]
                    command += ["--set", "export.write_ply=false", *extra(variant)]
                else:
                    reset(variant, stage)
                    command = [*cli, stage, str(images) if stage == "features" else str(db)]
                    command += [str(db)] if stage == "features" else ["--image-dir", str(images)]
                    command += extra(variant)
                seconds, peak = run_stage(command, work / f"{stage}.log")
                times[variant].setdefault(stage, []).append(round(seconds, 2))
                stages[variant][stage] = (
                    float(np.median(times[variant][stage])),
                    max(peak, stages[variant].get(stage, (0.0, 0.0))[1]),
                )
            order.reverse()
    return stages, times


def bench_size(
    n: int,
    variants: list[str],
    out: Path,
    seed: int,
    width: int,
    height: int,
    ours_set: list[str],
    rounds: int,
) -> list[dict]:
    from p35p_sfm.synthetic import overlapping_pairs, render_strip_images

    scene = out / f"scene{n}"
    images = scene / "images"
    shutil.rmtree(images, ignore_errors=True)
    (scene / "stock-features.db").unlink(missing_ok=True)
    truth = render_strip_images(images, num_images=n, width=width, height=height, seed=seed)
    truth_pairs = overlapping_pairs(truth)
    python = sys.executable
    cli = [str(Path(python).parent / "p35p-sfm")]  # the installed command (not the checkout)
    records = []
    ours = [v for v in variants if v.startswith("ours")]
    ours_stages, ours_rounds = _run_ours_stages(ours, scene, images, cli, ours_set, rounds)
    for variant in variants:
        work = scene / variant
        db = work / "database.db"
        registered, models = None, None
        if variant.startswith("ours"):
            stages = ours_stages[variant]
            if variant == "ours":
                summary = json.loads((work / "out" / "summary.json").read_text())
                registered = summary["num_registered"]
                models = [m["num_registered"] for m in summary["models"]]
                stages["mapping_only"] = (summary["timings"]["mapping"], stages["mapping"][1])
        else:
            _fresh_dir(work)
            stages = {}
            method = variant.removeprefix("stock-")
            script = work / "stage.py"
            shared = scene / "stock-features.db"  # both stock variants start from one extraction
            if shared.exists():
                shutil.copyfile(shared, db)
                stages["features"] = tuple(json.loads((scene / "stock-features.json").read_text()))
            for stage, code, args in (
                ("features", STOCK_FEATURES, [str(db), str(images)]),
                ("matching", STOCK_MATCHING, [str(db), method]),
                ("mapping", STOCK_MAPPING, [str(db), str(images), str(work / "sparse")]),
            ):
                if stage in stages:
                    continue
                script.write_text(textwrap.dedent(code))
                stages[stage] = run_stage([python, str(script), *args], work / f"{stage}.log")
                if stage == "features":
                    shutil.copyfile(db, shared)
                    (scene / "stock-features.json").write_text(json.dumps(stages[stage]))
            models = json.loads((work / "sparse" / "models.json").read_text())
            registered = models[0] if models else 0
        record = {
            "num_images": n,
            "variant": variant,
            "settings": ours_set if variant.startswith("ours") else [],
            "stages": {k: {"seconds": round(s, 2), "peak_mb": round(m, 1)} for k, (s, m) in stages.items()},
            "round_seconds": ours_rounds.get(variant, {}),
            "total_seconds": round(sum(s for k, (s, _) in stages.items() if k != "mapping_only"), 2),
            "largest_model": registered if variant.startswith("stock") else (max(models) if models else None),
            "registered": registered,
            "models": models,
            **pair_stats(db, truth_pairs),
        }
        print(json.dumps(record), flush=True)
        records.append(record)
        (out / "results.json").write_text(json.dumps(_load(out) + [record], indent=1))
    return records


def print_mapping_table(records: list[dict]) -> None:
    """The ``--mapping-only`` records of one size as a table, times also as ratios to ``ours``."""
    ours = next((r for r in records if r["variant"] == "ours"), None)
    print(
        "| images | variant | mapping s (× ours) | CPU s (× ours) | largest model | rotation ° | centre % | focal % | σ_f covers |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in records:
        stage = r["stages"]["mapping"]
        ratio = {
            k: f" ({stage[k] / ours['stages']['mapping'][k]:.2f}×)" if ours else "" for k in ("seconds", "cpu_seconds")
        }
        errors = [
            f"{r[f'{name}_median'] * scale:.2f} ({r[f'{name}_max'] * scale:.2f})" if f"{name}_median" in r else "–"
            for name, scale in (("rotation_deg", 1), ("centre", 100), ("focal", 100))
        ]
        covers = f"{r['focal_sigma_covered']}/{r['focal_sigma_count']}" if "focal_sigma_count" in r else "–"
        print(
            f"| {r['num_images']} | {r['variant']} | {stage['seconds']:.1f}{ratio['seconds']} | "
            f"{stage['cpu_seconds']:.1f}{ratio['cpu_seconds']} | {100 * r['largest_share']:.1f} % | "
            + " | ".join(errors)
            + f" | {covers} |"
        )


def _load(out: Path) -> list[dict]:
    path = out / "results.json"
    return json.loads(path.read_text()) if path.exists() else []


def growth(records: list[dict]) -> dict[str, dict[str, float]]:
    """Fitted exponent b of seconds ≈ a·N^b per variant and stage (least squares in log-log)."""
    fits: dict[str, dict[str, float]] = {}
    for variant in sorted({r["variant"] for r in records}):
        rows = sorted((r for r in records if r["variant"] == variant), key=lambda r: r["num_images"])
        if len({r["num_images"] for r in rows}) < 2:
            continue
        for stage in rows[0]["stages"]:
            xs = [math.log(r["num_images"]) for r in rows if stage in r["stages"]]
            ys = [math.log(max(1e-3, r["stages"][stage]["seconds"])) for r in rows if stage in r["stages"]]
            fits.setdefault(variant, {})[stage] = round(float(np.polyfit(xs, ys, 1)[0]), 2)
    return fits


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300])
    parser.add_argument("--variants", nargs="+", default=["ours", "ours-ray", "stock-exhaustive", "stock-vocabtree"])
    parser.add_argument("--out", type=Path, default=Path("build/bench_scale"))
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--ours-set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="settings for our variants, e.g. matching.exhaustive_max_images=30",
    )
    parser.add_argument(
        "--rounds", type=int, default=1, help="times our variants' features and matching run (median reported)"
    )
    parser.add_argument("--fit-only", action="store_true", help="only print the fitted growth of OUT/results.json")
    parser.add_argument(
        "--mapping-only",
        action="store_true",
        help=f"compare only the mapping, on strip databases written directly (variants {' '.join(MAPPING_VARIANTS)})",
    )
    parser.add_argument(
        "--cluster-images", type=int, default=300, help="--mapping-only: images per cluster, ours and hierarchical"
    )
    parser.add_argument(
        "--reuse-scenes",
        action="store_true",
        help="--mapping-only: map the databases an earlier run wrote under OUT for the same size and seed "
        "(writing the 2400-image one takes ~18 minutes)",
    )
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.mapping_only:
        variants = args.variants if args.variants != parser.get_default("variants") else MAPPING_VARIANTS
        for n in args.sizes:
            records = bench_mapping_size(
                n, variants, args.out, args.seed, args.ours_set, args.cluster_images, args.reuse_scenes
            )
            print_mapping_table(records)
    elif not args.fit_only:
        for n in args.sizes:
            bench_size(n, args.variants, args.out, args.seed, args.width, args.height, args.ours_set, args.rounds)
    print(json.dumps({"growth_exponents": growth(_load(args.out))}, indent=1))


if __name__ == "__main__":
    main()
