#!/usr/bin/env python3
"""Mapping benchmark: our mapper against stock ``pycolmap.incremental_mapping``.

Both mappers run on copies of the same database (SIFT on the CPU at ``--max-image-size``,
exhaustive matching, one camera per image), so only the mapping stage differs. Scenes
(from ``../shared/datasets`` or ``$P35P_DATA``):

- ``fountain``: fountain-P11, no EXIF, Strecha ground truth (metres).
- ``fountain-cropped``: the same with every odd-numbered image (5 of 11) centre-cropped to
  half size. The focal length in pixels is unchanged, so the default guess 1.2·max(w, h) is
  0.67× the truth for the crops and 1.34× for the full images: off by 2× between the two.
  Ground truth: same focal, principal point moved with the crop (both made by
  ``p35p_sfm.testing.datasets``).
- ``lund-door``: lund-door with its EXIF focal lengths as priors; reference = the COLMAP
  text model in ``colmap_ground_truth/`` (a reconstruction; centre errors in its units).
- ``lund-door-noexif``: the same with the EXIF focal ignored (``use_exif_focal=false``).
- ``lund-door-cropped``: every lund-door image centre-cropped to ``F`` of each side, no EXIF.
  The focal length in pixels stays, so at ``F = 0.3`` the guess 1.2·max(w, h) is 0.29× the
  truth for every image and no pair starts near it. One row per ``--fractions`` value, named
  ``lund-door-cF``; reference = the COLMAP model with the principal point moved.
- ``lund-door-zoomed``: the same crops resampled (bicubic) to the full size, as a phone's
  digital zoom by ``1 / F`` with the metadata stripped: the focal length grows by ``1 / F``,
  the guess is again 0.29× the truth at ``F = 0.3``. Rows ``lund-door-zF``; reference with
  focal and principal point scaled.

For each scene and mapper: images registered (largest model, and in all models), number of
models, relative rotation / camera-centre / focal errors against ground truth (median and
max, largest model, ``p35p_sfm.evaluate.evaluate_model``), mapping-stage wall and CPU time
(process CPU time, all threads), and the ratio ours / stock. Neither mapper extracts point
colours; stock's time includes writing its models (it always does, a few ms here).

    scripts/bench_mapping.py [--max-image-size 1600] [--out DIR] [--repeats N] [--scenes ...]

Prints a table and writes ``DIR/bench_mapping_<size>.json`` (DIR: ``--out``, default
``build/bench_mapping``). Databases are kept in ``DIR/<size>/<scene>/database.db`` and reused
by later runs (delete DIR to start afresh); so are the two models, ``ours_model`` and
``stock_model``, for inspection. With ``--repeats N`` each mapper runs N times (alternating)
and every figure is the median over the runs.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pycolmap

from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.events import Observer
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.io import write_json_atomic
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.testing.datasets import FOUNTAIN, LUND_DOOR, crop_ground_truth, data_root, find_scene, write_cropped_images

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("fountain", "fountain-cropped", "lund-door", "lund-door-noexif", "lund-door-cropped", "lund-door-zoomed")


# --------------------------------------------------------------------------- running both mappers


def build_database(
    image_dir: Path, database: Path, max_image_size: int, num_threads: int, *, use_exif_focal: bool = True
) -> dict[str, float]:
    """Features + exhaustive matching into ``database`` (reused when done already); seconds per step."""
    features = FeaturesConfig(max_image_size=max_image_size, num_threads=num_threads, use_exif_focal=use_exif_focal)
    start = time.perf_counter()
    extract_features(image_dir, database, features)
    middle = time.perf_counter()
    match_features(database, MatchingConfig(method="exhaustive", num_threads=num_threads))
    return {"features_s": middle - start, "matching_s": time.perf_counter() - middle}


def run_ours(
    database: Path, num_threads: int, seed: int = 0, observers: Sequence[Observer] = ()
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """Our mapper on ``database``: models (largest first), wall and CPU seconds."""
    config = MapperConfig(num_threads=num_threads, extract_colors=False, seed=seed)
    wall, cpu = time.perf_counter(), time.process_time()
    models = run_mapper(database, None, config, observers)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return sorted(models, key=lambda m: -m.num_reg_images()), wall, cpu


def run_stock(
    database: Path, image_dir: Path, output: Path, num_threads: int, seed: int = 0
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """``pycolmap.incremental_mapping`` on ``database``: models (largest first), wall and CPU seconds."""
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = seed
    options.extract_colors = False
    wall, cpu = time.perf_counter(), time.process_time()
    models = pycolmap.incremental_mapping(database, image_dir, output, options)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return sorted(models.values(), key=lambda m: -m.num_reg_images()), wall, cpu


def measure(models: Sequence[pycolmap.Reconstruction], truth: pycolmap.Reconstruction) -> dict[str, Any]:
    """Registered counts and the errors of the largest model against ``truth``."""
    row: dict[str, Any] = {
        "num_models": len(models),
        "num_ground_truth": sum(image.has_pose for image in truth.images.values()),
        "num_registered": 0,
        "num_registered_all_models": sum(m.num_reg_images() for m in models),
    }
    if not models:
        return row
    evaluation = evaluate_model(models[0], truth)
    row["num_registered"] = evaluation.num_registered
    row |= evaluation.summary()
    row["num_points3D"] = models[0].num_points3D()
    row["mean_reprojection_error"] = float(models[0].compute_mean_reprojection_error())
    row["focal_lengths"] = {r.name: r.focal_length for r in evaluation.images}
    return row


def bench_scene(
    image_dir: Path, truth: pycolmap.Reconstruction, work: Path, args: argparse.Namespace, *, use_exif_focal: bool = True
) -> dict[str, Any]:
    """Database once, then ``args.repeats`` alternating runs of both mappers on copies of it.

    Each run is measured; the summary of a mapper is the median over its runs of every figure
    (the fewest images registered for the counts). With several threads neither mapper is
    bit-for-bit repeatable (Ceres sums in parallel), so the errors vary a little too.
    """
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    reused = database.is_file()  # then features and matching are found done, and their times mean nothing
    steps = build_database(image_dir, database, args.max_image_size, args.num_threads, use_exif_focal=use_exif_focal)
    for method in ("ours", "stock"):
        shutil.copyfile(database, work / f"{method}.db")
    runs: dict[str, list[dict[str, Any]]] = {"ours": [], "stock": []}
    last: dict[str, pycolmap.Reconstruction] = {}
    for repeat in range(args.repeats):
        order = ("ours", "stock") if repeat % 2 == 0 else ("stock", "ours")
        for method in order:
            if method == "ours":
                models, wall, cpu = run_ours(work / "ours.db", args.num_threads)
            else:
                models, wall, cpu = run_stock(work / "stock.db", image_dir, work / "stock_sparse", args.num_threads)
            runs[method].append(measure(models, truth) | {"wall_s": wall, "cpu_s": cpu})
            if models:
                last[method] = models[0]
                model_dir = work / f"{method}_model"
                model_dir.mkdir(exist_ok=True)
                models[0].write(model_dir)
    row: dict[str, Any] = {"database": {**steps, "max_image_size": args.max_image_size, "reused": reused}}
    for method in ("ours", "stock"):
        row[method] = summarize(runs[method])
    row["ratio"] = {key: row["ours"][key] / row["stock"][key] for key in ("wall_s", "cpu_s")}
    if len(last) == 2:
        row["agreement"] = compare_models(last["ours"], last["stock"], truth)
    return row


def compare_models(
    ours: pycolmap.Reconstruction, stock: pycolmap.Reconstruction, truth: pycolmap.Reconstruction
) -> dict[str, float]:
    """How far apart the two mappers' models are: are their errors those of one solution?

    ``shared_observations``: observations (image name, 2D point) in both models over those in
    either. ``center_difference_*``: per image registered in both, the distance between its two
    camera centres, each model mapped onto ``truth`` by its own Sim3 (ground-truth units).
    """
    def observations(model: pycolmap.Reconstruction) -> set[tuple[str, int]]:
        return {
            (image.name, int(idx))
            for image in model.images.values()
            if image.has_pose
            for idx in image.get_observation_point2D_idxs()
        }

    mine, theirs = observations(ours), observations(stock)
    result = {"shared_observations": len(mine & theirs) / max(1, len(mine | theirs))}
    aligned = []
    for model in (ours, stock):
        sim3 = evaluate_model(model, truth).sim3
        if sim3 is None:
            return result
        aligned.append({
            image.name: sim3.matrix()[:, :3] @ image.projection_center() + sim3.matrix()[:, 3]
            for image in model.images.values()
            if image.has_pose
        })
    names = sorted(aligned[0].keys() & aligned[1].keys())
    distances = [float(np.linalg.norm(aligned[0][n] - aligned[1][n])) for n in names]
    if distances:
        result["center_difference_median"] = statistics.median(distances)
        result["center_difference_max"] = max(distances)
    return result


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median of each figure over ``runs`` (minimum for the counts), with the runs themselves."""
    summary: dict[str, Any] = {}
    for key in runs[0]:
        if key == "focal_lengths":
            continue
        values = [run.get(key) for run in runs]
        if any(v is None for v in values):
            summary[key] = None
        elif key.startswith("num_"):
            summary[key] = min(values)
        else:
            summary[key] = statistics.median(values)
    summary["runs"] = runs
    return summary


# --------------------------------------------------------------------------- output


def _pair(row: dict[str, Any], key: str, scale: float, spec: str) -> str:
    values = [row.get(f"{key}_median"), row.get(f"{key}_max")]
    return "/".join("-" if v is None else format(scale * v, spec) for v in values)


LEGEND = (
    "reg: ground-truth images in the largest model; all: images registered in all models; mdl: models.\n"
    "centre: 1e-3 ground-truth units (mm for fountain-P11; the lund-door reference has an arbitrary scale).\n"
    "Errors are those of the largest model; wall/cpu: mapping stage only (process CPU time, all threads).\n"
    "models agree: the two largest models of the last run, observations in both / in either, and the distance\n"
    "between an image's two camera centres, each model aligned to the ground truth (units as centre)."
)


def format_table(report: dict[str, Any], *, legend: bool = True) -> str:
    header = (
        f"{'scene':<17} {'mapper':<6} {'reg':>5} {'all':>3} {'mdl':>3}  {'rot ° med/max':>13}  "
        f"{'centre med/max':>15}  {'focal % med/max':>15}  {'wall s':>6} {'cpu s':>6}"
    )
    lines = [
        f"max_image_size {report['max_image_size']}, {report['num_threads']} threads, pycolmap {report['pycolmap']}, "
        f"median of {report['repeats']} run(s) per mapper",
        header,
        "-" * len(header),
    ]
    for scene, row in report["scenes"].items():
        for method in ("ours", "stock"):
            r = row[method]
            lines.append(
                f"{scene:<17} {method:<6} {r['num_registered']:>2}/{r['num_ground_truth']:<2} "
                f"{r['num_registered_all_models']:>3} {r['num_models']:>3}  "
                f"{_pair(r, 'rotation_error_deg', 1, '.3f'):>13}  "
                f"{_pair(r, 'center_error', 1000, '.1f'):>15}  "
                f"{_pair(r, 'focal_error', 100, '.2f'):>15}  "
                f"{r['wall_s']:>6.2f} {r['cpu_s']:>6.2f}"
            )
        lines.append(f"{'':<17} {'ours/stock':<{len(header) - 32}} {row['ratio']['wall_s']:>6.2f} {row['ratio']['cpu_s']:>6.2f}")
        agreement = row.get("agreement")
        if agreement and "center_difference_max" in agreement:
            lines.append(
                f"{'':<17} models agree: {100 * agreement['shared_observations']:.2f} % of observations shared, "
                f"centres {1000 * agreement['center_difference_median']:.2f} / "
                f"{1000 * agreement['center_difference_max']:.2f} apart (med/max)"
            )
    if legend:
        lines.append(LEGEND)
    return "\n".join(lines)


def bench_variants(
    scene: str, folder: Path, work: Path, args: argparse.Namespace
) -> Iterator[tuple[str, dict[str, Any]]]:
    """(row label, :func:`bench_scene` row) of ``scene`` (one per fraction for the cropped/zoomed lund-door)."""
    if scene == "fountain":
        print(f"{scene} ...", file=sys.stderr, flush=True)
        yield scene, bench_scene(folder / "images", load_ground_truth(folder), work / scene, args)
    elif scene == "fountain-cropped":
        print(f"{scene} ...", file=sys.stderr, flush=True)
        images = work / scene / "images"
        cropped = write_cropped_images(folder / "images", images)
        truth = crop_ground_truth(load_ground_truth(folder), cropped)
        yield scene, bench_scene(images, truth, work / scene, args) | {"cropped_images": cropped}
    elif scene in ("lund-door-cropped", "lund-door-zoomed"):
        reference = load_ground_truth(folder / "colmap_ground_truth")
        zoom = scene == "lund-door-zoomed"
        for fraction in args.fractions:
            label = f"lund-door-{'z' if zoom else 'c'}{fraction:g}"
            print(f"{label} ...", file=sys.stderr, flush=True)
            images = work / label / "images"
            names = write_cropped_images(folder / "images", images, lambda _: True, fraction=fraction, zoom=zoom)
            truth = crop_ground_truth(reference, names, fraction=fraction, zoom=zoom)
            yield label, bench_scene(images, truth, work / label, args) | {"fraction": fraction, "zoom": zoom}
    else:
        print(f"{scene} ...", file=sys.stderr, flush=True)
        truth = load_ground_truth(folder / "colmap_ground_truth")
        yield scene, bench_scene(folder / "images", truth, work / scene, args, use_exif_focal=scene == "lund-door")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-image-size", type=int, default=1600, help="longest side SIFT sees (default 1600)")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench_mapping",
                        help="working and output folder (default build/bench_mapping)")
    parser.add_argument("--num-threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1, help="mapping runs per mapper; times are medians")
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument("--fractions", nargs="+", type=float, default=[0.3], metavar="F",
                        help="lund-door-cropped/-zoomed: share of each side kept (default 0.3)")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    pycolmap.logging.minloglevel = 2

    data = data_root(Path(__file__).resolve().parents[1])
    work = args.out / str(args.max_image_size)
    report: dict[str, Any] = {
        "max_image_size": args.max_image_size, "num_threads": args.num_threads, "repeats": args.repeats,
        "pycolmap": pycolmap.__version__, "data": str(data), "scenes": {},
    }
    for scene in args.scenes:
        name = FOUNTAIN if scene.startswith("fountain") else LUND_DOOR
        folder = find_scene(name, data)
        if folder is None:
            print(f"{scene}: not found at {data / name} (set P35P_DATA); skipped", file=sys.stderr)
            continue
        for label, row in bench_variants(scene, folder, work, args):
            report["scenes"][label] = row
            table = format_table({**report, "scenes": {label: row}}, legend=False)
            print("\n".join(table.splitlines()[3:]), file=sys.stderr, flush=True)
    if not report["scenes"]:
        print(f"no scene found in {data} (set P35P_DATA to the datasets folder)", file=sys.stderr)
        return 1
    print(format_table(report))
    path = args.out / f"bench_mapping_{args.max_image_size}.json"
    write_json_atomic(path, report)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
