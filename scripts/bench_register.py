#!/usr/bin/env python
"""Benchmark of ``register``: leave-one-out on fountain-P11, lund-door and a planar synthetic scene.

For each image k of a scene: a model without k (reconstructed by our mapper for the real
scenes; the exact ground truth for the planar one), then k registered by
:func:`p35p_sfm.register.register_images`. On the very 2D-3D correspondences the registration
found, our estimator (:func:`p35p_sfm.geometry.estimate_pose_focal`) and stock pycolmap
(``estimate_and_refine_absolute_pose`` with ``estimate_focal_length=True``, P4Pf) are run
again, each with the same inlier threshold and trial cap. Reported per estimator: success (a
pose the mapper's rule accepts: at least 30 inliers and 25 % of the correspondences), rotation and camera-centre error against ground truth (in the model's frame
mapped onto the ground truth's by the Sim3 fitted on the model without k), focal error, time.
Stock is run twice: refining pose and focal (the camera model ours estimates) and also the
radial distortion ("stock+k", as the stock incremental mapper does). "register" is the whole
pipeline for that image (features, matching, P3.5P, triangulation, local bundle adjustment).

    scripts/bench_register.py --out bench-output [--scenes fountain lund planar] [--max-image-size 400]

Prints a table and writes ``OUT/bench_register.json``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.io import write_json_atomic
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.register import ImageResult, register_images
from p35p_sfm.synthetic import render_planar_lattice_images
from p35p_sfm.testing.datasets import FOUNTAIN, LUND_DOOR, data_root, find_scene
from p35p_sfm.testing.registration import measure_registration, model_without

logger = logging.getLogger("bench_register")


# --------------------------------------------------------------------------- scenes


def database_without(source: Path, name: str, target: Path) -> None:
    """Copy the database ``source`` to ``target`` without image ``name`` (features and verified matches)."""
    target.unlink(missing_ok=True)
    with pycolmap.Database.open(source) as src, pycolmap.Database.open(target) as dst:
        images = [image for image in src.read_all_images() if image.name != name]
        keep = {image.image_id for image in images}
        frames = [f for f in src.read_all_frames() if any(d.id in keep for d in f.data_ids)]
        cameras = {image.camera_id for image in images}
        rigs = {f.rig_id for f in frames}
        for camera in src.read_all_cameras():
            if camera.camera_id in cameras:
                dst.write_camera(camera, use_camera_id=True)
        for rig in src.read_all_rigs():
            if rig.rig_id in rigs:
                dst.write_rig(rig, use_rig_id=True)
        for frame in frames:
            dst.write_frame(frame, use_frame_id=True)
        for image in images:
            dst.write_image(image, use_image_id=True)
            dst.write_keypoints(image.image_id, src.read_keypoints(image.image_id))
            dst.write_descriptors(image.image_id, src.read_descriptors(image.image_id))
        for pair_id, geometry in zip(*src.read_two_view_geometries()):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            if id1 in keep and id2 in keep:
                dst.write_two_view_geometry(id1, id2, geometry)


def _report_failure(result: ImageResult) -> None:
    if not result.registered:
        print(f"{result.name}: not registered: {result.reason}")


def real_scene(
    name: str, image_dir: Path, truth: pycolmap.Reconstruction, work: Path, args: argparse.Namespace
) -> list[dict[str, Any]]:
    """Leave-one-out on a folder of real images: reconstruct without k, register k, measure."""
    features = FeaturesConfig(max_image_size=args.max_image_size, num_threads=args.num_threads)
    matching = MatchingConfig(num_threads=args.num_threads)
    mapper = MapperConfig(num_threads=args.num_threads)
    work.mkdir(parents=True, exist_ok=True)
    full = work / "all.db"
    names = extract_features(image_dir, full, features)
    match_features(full, matching)
    rows = []
    for name_k in names[: args.limit]:
        database = work / "without.db"
        database_without(full, name_k, database)
        models = run_mapper(database, None, mapper)
        if not models:
            logger.warning("%s: no model without %s", name, name_k)
            continue
        model = models[0]
        own = evaluate_model(model, truth)
        start = time.perf_counter()
        result = register_images(
            model, database, [image_dir / name_k], features=features, matching=matching, mapper=mapper
        )
        seconds = time.perf_counter() - start
        measured = measure_registration(result.images[0], result.reconstruction, truth, own.sim3, mapper)
        _report_failure(result.images[0])
        measured["register"]["seconds"] = seconds
        measured |= {
            "scene": name,
            "model_num_images": model.num_reg_images(),
            "model_centre_error_median": own.summary()["center_error_median"],
        }
        rows.append(measured)
        print(_format_row(measured), flush=True)
    return rows


def planar(work: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Leave-one-out on the planar scene; the model is the exact ground truth without image k.

    The first run extracts the model images' features; later runs reuse them from the
    working database the first one kept (only the image left out before is extracted).
    """
    features = FeaturesConfig(max_image_size=args.max_image_size_planar, num_threads=args.num_threads)
    matching = MatchingConfig(num_threads=args.num_threads)
    mapper = MapperConfig(num_threads=args.num_threads)
    image_dir = work / "images"
    truth = render_planar_lattice_images(image_dir)
    kept = work / "database.db"
    kept.unlink(missing_ok=True)
    rows = []
    for image in sorted(truth.images.values(), key=lambda i: i.name)[: args.limit]:
        model = model_without(truth, image.name)
        database = work / "previous.db"
        if kept.exists():
            kept.replace(database)
        start = time.perf_counter()
        result = register_images(
            model,
            database if database.exists() else None,
            [image_dir / image.name],
            model_image_dir=image_dir,
            features=features,
            matching=matching,
            mapper=mapper,
            database_out=kept,
        )
        seconds = time.perf_counter() - start
        measured = measure_registration(result.images[0], result.reconstruction, truth, pycolmap.Sim3d(), mapper)
        _report_failure(result.images[0])
        measured["register"]["seconds"] = seconds
        measured |= {"scene": "planar", "model_num_images": model.num_reg_images(), "model_centre_error_median": 0.0}
        rows.append(measured)
        print(_format_row(measured), flush=True)
    return rows


# --------------------------------------------------------------------------- report


METHODS = ("register", "ours", "stock", "stock+k")


def _format_cell(row: dict[str, Any]) -> str:
    """Inliers (``!`` marks a pose the mapper's rule rejects) and errors of any pose returned."""
    if "rotation_error_deg" not in row:
        return f"{'fail':>6} {'':>7} {'':>8} {'':>7}"
    mark = "" if row["success"] else "!"
    return (
        f"{str(row['num_inliers']) + mark:>6} {row['rotation_error_deg']:7.3f} {row['centre_error']:8.4g} "
        f"{100 * row['focal_error']:6.3g}%"
    )


def _format_row(row: dict[str, Any]) -> str:
    cells = "  ".join(_format_cell(row[m]) for m in METHODS)
    times = " ".join(f"{1000 * row[m]['seconds']:6.1f}" for m in METHODS[1:])
    return f"{row['scene']:<9} {row['name']:<14} {row['num_correspondences']:>5}  {cells}  {times}"


def _header() -> str:
    cell = f"{'inl':>6} {'rot°':>7} {'centre':>8} {'focal':>7}"
    titles = ("register (pipeline)", "ours (same corr.)", "stock P4Pf (same corr.)", "stock P4Pf + k (same)")
    return (
        f"{'':<9} {'':<14} {'':>5}  " + "  ".join(f"{t:<31}" for t in titles) + "  ms: ours / stock / +k\n"
        f"{'scene':<9} {'image':<14} {'corr':>5}  " + "  ".join([cell] * len(titles))
    )


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per scene and method: success rate, median / max errors, median time."""
    summary: dict[str, Any] = {}
    for scene in sorted({row["scene"] for row in rows}):
        scene_rows = [row for row in rows if row["scene"] == scene]
        summary[scene] = {"num_images": len(scene_rows)}
        for method in METHODS:
            cells = [row[method] for row in scene_rows]
            good = [c for c in cells if c.get("success")]
            entry: dict[str, Any] = {"success": f"{len(good)}/{len(cells)}"}
            for key in ("rotation_error_deg", "centre_error", "focal_error", "seconds"):
                values = [c[key] for c in good if key in c and not math.isnan(c[key])]
                if values:
                    entry[f"{key}_median"] = float(np.median(values))
                    entry[f"{key}_max"] = float(np.max(values))
            summary[scene][method] = entry
        summary[scene]["model_centre_error_median"] = float(
            np.median([r["model_centre_error_median"] for r in scene_rows])
        )
    return summary


def _format_summary(summary: dict[str, Any]) -> str:
    lines = [
        "",
        f"{'scene':<9} {'method':<9} {'success':>8} {'rot° med/max':>14} {'centre med/max':>18} "
        f"{'focal % med/max':>16} {'ms med':>8}",
    ]
    for scene, entry in summary.items():
        for method in METHODS:
            e = entry[method]

            def pair(key: str, scale: float = 1.0, spec: str = ".3f", e: dict = e) -> str:
                if f"{key}_median" not in e:
                    return "-"
                return f"{scale * e[key + '_median']:{spec}}/{scale * e[key + '_max']:{spec}}"

            ms = f"{1000 * e['seconds_median']:.1f}" if "seconds_median" in e else "-"
            lines.append(
                f"{scene:<9} {method:<9} {e['success']:>8} {pair('rotation_error_deg'):>14} "
                f"{pair('centre_error', spec='.4f'):>18} {pair('focal_error', 100, '.2f'):>16} {ms:>8}"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder (bench_register.json, work files)")
    parser.add_argument(
        "--scenes", nargs="+", default=["fountain", "lund", "planar"], choices=["fountain", "lund", "planar"]
    )
    parser.add_argument("--max-image-size", type=int, default=400, help="SIFT resolution for the real scenes")
    parser.add_argument("--max-image-size-planar", type=int, default=1024, help="SIFT resolution for the planar scene")
    parser.add_argument("--limit", type=int, default=None, help="leave out only the first N images of each scene")
    parser.add_argument("--num-threads", type=int, default=2)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    pycolmap.logging.minloglevel = 2

    data = data_root(Path(__file__).resolve().parents[1])
    print(_header(), flush=True)
    rows: list[dict[str, Any]] = []
    for scene in args.scenes:
        work = args.out / "work" / scene
        if scene == "planar":
            rows += planar(work, args)
            continue
        name = FOUNTAIN if scene == "fountain" else LUND_DOOR
        folder = find_scene(name, data, require=())
        if folder is None:
            print(f"{scene}: not found at {data / name} (set P35P_DATA); skipped")
            continue
        truth = load_ground_truth(folder if scene == "fountain" else folder / "colmap_ground_truth")
        rows += real_scene(scene, folder / "images", truth, work, args)
    summary = summarize(rows)
    print(_format_summary(summary))
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    write_json_atomic(args.out / "bench_register.json", {"settings": settings, "summary": summary, "images": rows})
    print(f"\nwritten: {args.out / 'bench_register.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
