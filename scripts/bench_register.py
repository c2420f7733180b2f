#!/usr/bin/env python
"""Benchmark of ``register``: leave-one-out, or the re-registration protocol, on the public scenes.

``--protocol leave-one-out`` (the default), on fountain-P11, lund-door and a planar synthetic scene:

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

``--protocol reregister`` (MegaScenes' test, built on COLMAP's registrator; see
:mod:`p35p_sfm.testing.reregistration`), on fountain, lund (no EXIF), planar, fountain-mixed
and lund-mixed (``--seeds``) and sacre-coeur: the full model of each scene by our mapper (once,
kept in ``OUT/reregister/<size>/<scene>/full_model``, in the ground truth's frame and units; for
sacre-coeur, which has none, centred with unit median camera distance from the centroid), then
per draw (``--draws``, seeded 0, 1, ..., a seed that repeats an earlier draw passed over) ``--fraction`` of its images taken out and registered
back by ``register`` (focal unknown); with ``--each``, every image alone once instead. Beside it on the same correspondences: our estimator,
``estimate_and_refine_absolute_pose`` (P4Pf; "stock", and "stock+k" with the radial term), and
pycolmap's ``IncrementalMapper`` (``register_next_image``, ``triangulate_image``,
``iterative_local_refinement`` with its default options) from ``register``'s working database.
Per scene and method: registration rate, focal error median/max, rotation and camera-centre
median against the full model's cameras (models aligned by a Sim3 on the kept images).

    scripts/bench_register.py --protocol reregister --out bench-output --draws 3 --fraction 0.25 \
        [--scenes fountain lund planar fountain-mixed lund-mixed sacre-coeur] [--max-image-size 400]

Prints a table and writes ``OUT/bench_register_reregister_<size>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from p35p_sfm.config import ConfigError, load_config
from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.io import atomic_path, load_model, write_json_atomic
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.register import ImageResult, register_images
from p35p_sfm.synthetic import render_planar_lattice_images
from p35p_sfm.testing.datasets import (
    FOUNTAIN,
    LUND_DOOR,
    SACRE_COEUR,
    build_database,
    data_root,
    find_scene,
    mixed_warps,
    prepare_warped,
)
from p35p_sfm.testing.registration import measure_registration, model_without
from p35p_sfm.testing.reregistration import METHODS as REREGISTER_METHODS
from p35p_sfm.testing.reregistration import distinct_draws, measure_draw, reregister, summarize_draws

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
            model,
            database,
            [image_dir / name_k],
            config=args.register,
            features=features,
            matching=matching,
            mapper=mapper,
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
            config=args.register,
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


# --------------------------------------------------------------------------- re-registration protocol

REREGISTER_SCENES = ("fountain", "lund", "planar", "fountain-mixed", "lund-mixed", "sacre-coeur")


def reregister_scenes(
    args: argparse.Namespace, data: Path, work: Path
) -> Iterator[tuple[str, Path, pycolmap.Reconstruction | None, int]]:
    """(label, image folder, ground truth or None, SIFT resolution) of each scene of ``args.scenes``."""
    for scene in args.scenes:
        if scene == "planar":
            truth = render_planar_lattice_images(work / "planar" / "images")
            yield scene, work / "planar" / "images", truth, args.max_image_size_planar
            continue
        name = FOUNTAIN if scene.startswith("fountain") else LUND_DOOR if scene.startswith("lund") else SACRE_COEUR
        folder = find_scene(name, data)
        if folder is None:
            print(f"{scene}: not found at {data / name} (set P35P_DATA); skipped", flush=True)
            continue
        if scene == "sacre-coeur":
            yield scene, folder / "images", None, args.max_image_size
            continue
        reference = load_ground_truth(folder if scene.startswith("fountain") else folder / "colmap_ground_truth")
        if not scene.endswith("-mixed"):
            yield scene, folder / "images", reference, args.max_image_size
            continue
        for seed in args.seeds:
            label = f"{scene}-s{seed}"
            warps = mixed_warps([image.name for image in reference.images.values() if image.has_pose], seed)
            truth = prepare_warped(folder / "images", reference, warps, work / label)
            yield label, work / label / "images", truth, args.max_image_size


def scene_units(model: pycolmap.Reconstruction, truth: pycolmap.Reconstruction | None) -> pycolmap.Sim3d:
    """The Sim3 taking ``model`` into the scene's units: onto ``truth``, or without one centred at the
    cameras' centroid and scaled to a unit median camera distance from it."""
    if truth is not None:
        sim3 = evaluate_model(model, truth).sim3
        if sim3 is None:
            raise RuntimeError("the full model cannot be aligned to the ground truth")
        return sim3
    centres = np.array([image.projection_center() for image in model.images.values() if image.has_pose])
    centroid = centres.mean(axis=0)
    scale = 1.0 / float(np.median(np.linalg.norm(centres - centroid, axis=1)))
    return pycolmap.Sim3d(scale, pycolmap.Rotation3d(), -scale * centroid)


def full_model(
    image_dir: Path, truth: pycolmap.Reconstruction | None, work: Path, size: int, args: argparse.Namespace
) -> tuple[pycolmap.Reconstruction, Path]:
    """The scene's database (exhaustive matching, EXIF not used) and our mapper's largest model of it,
    in the scene's units (:func:`scene_units`); both kept in ``work`` and reused."""
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    build_database(image_dir, database, size, args.num_threads, use_exif_focal=False)
    cached = work / "full_model"
    if cached.is_dir():
        return load_model(cached), database
    config = MapperConfig(num_threads=args.num_threads, extract_colors=False)
    models = sorted(run_mapper(database, None, config), key=lambda m: -m.num_reg_images())
    if not models:
        raise RuntimeError(f"no model of {image_dir}")
    model = models[0]
    model.transform(scene_units(model, truth))
    with atomic_path(cached, directory=True) as tmp:
        model.write(tmp)
    return model, database


def reregister_scene(
    label: str, image_dir: Path, truth: pycolmap.Reconstruction | None, size: int, args: argparse.Namespace
) -> dict[str, Any]:
    """The full model of one scene, then the draws of the protocol: rows, summary, full-model facts."""
    work = args.out / "reregister" / str(size) / label
    full, database = full_model(image_dir, truth, work, size, args)
    features = FeaturesConfig(max_image_size=size, num_threads=args.num_threads, use_exif_focal=False)
    matching = MatchingConfig(num_threads=args.num_threads)
    mapper = MapperConfig(num_threads=args.num_threads)
    with pycolmap.Database.open(database) as db:
        num_images = db.num_images()
    scene: dict[str, Any] = {
        "max_image_size": size,
        "num_images": num_images,
        "full_num_registered": full.num_reg_images(),
    }
    if truth is not None:
        scene["full_vs_truth"] = evaluate_model(full, truth).summary()
    rows = []
    if args.each:
        names = sorted(image.name for image in full.images.values() if image.has_pose)
        draws = [(index, [name]) for index, name in enumerate(names)]
    else:
        draws = distinct_draws(full, args.fraction, args.draws)
    for draw_seed, removed in draws:
        draw = reregister(
            full,
            database,
            image_dir,
            removed,
            work / f"draw{draw_seed}",
            features=features,
            matching=matching,
            mapper=mapper,
            register=args.register,
        )
        for row in measure_draw(draw, full, mapper):
            row |= {"scene": label, "draw": draw_seed}
            rows.append(row)
            print(_format_reregister_row(row), flush=True)
    scene["summary"] = summarize_draws(rows)
    scene["images"] = rows
    return scene


def _format_reregister_row(row: dict[str, Any]) -> str:
    cells = []
    for method in REREGISTER_METHODS:
        cell = row[method]
        if "rotation_error_deg" not in cell:
            cells.append(f"{'fail':>5} {'':>7} {'':>7}")
        else:
            mark = "" if cell["success"] else "!"
            cells.append(
                f"{str(cell['num_inliers']) + mark:>5} {cell['rotation_error_deg']:7.3f} {100 * cell['focal_error']:6.2f}%"
            )
    return f"{row['scene']:<16} {row['draw']:>2} {row['name']:<30} {row['num_correspondences']:>5}  " + "  ".join(cells)


def _reregister_header() -> str:
    titles = "".join(f"{method:<24}" for method in REREGISTER_METHODS)
    cell = f"{'inl':>5} {'rot°':>7} {'focal':>7}"
    return (
        f"{'':<16} {'':>2} {'':<30} {'':>5}  {titles}\n"
        f"{'scene':<16} {'dr':>2} {'image':<30} {'corr':>5}  " + "  ".join([cell] * len(REREGISTER_METHODS))
    )


def target_met(summary: dict[str, Any], peer: str) -> bool:
    """Issue #15's target against ``peer``: ``register``'s registration rate at least the peer's and its
    focal error median at most the peer's (over the images each registered)."""
    ours, theirs = summary["register"], summary[peer]
    if ours["rate"] < theirs["rate"]:
        return False
    if "focal_error_median" not in theirs:
        return True
    return "focal_error_median" in ours and ours["focal_error_median"] <= theirs["focal_error_median"]


def format_reregister_summary(scenes: dict[str, Any]) -> str:
    lines = [
        "",
        f"{'scene':<16} {'method':<9} {'registered':>10} {'focal % med/max':>16} {'rot° med':>9} {'centre med':>11}",
    ]
    for label, scene in scenes.items():
        summary = scene["summary"]
        for method in REREGISTER_METHODS:
            e = summary[method]
            focal = (
                f"{100 * e['focal_error_median']:.2f}/{100 * e['focal_error_max']:.2f}"
                if "focal_error_median" in e
                else "-"
            )
            rotation = f"{e['rotation_error_deg_median']:.3f}" if "rotation_error_deg_median" in e else "-"
            centre = f"{e['centre_error_median']:.4g}" if "centre_error_median" in e else "-"
            lines.append(
                f"{label:<16} {method:<9} {str(e['registered']) + '/' + str(e['attempts']):>10} {focal:>16} {rotation:>9} {centre:>11}"
            )
        verdict = ", ".join(
            f"vs {peer}: {'met' if target_met(summary, peer) else 'NOT met'}" for peer in ("stock", "stock+k", "mapper")
        )
        lines.append(f"{label:<16} target (rate >=, focal median <=): {verdict}")
    lines.append(
        "centre: scene units (fountain metres, lund-door and planar their reference's units, sacre-coeur the full\n"
        "model's median camera distance from its centroid); errors over the registered images, against the full model."
    )
    return "\n".join(lines)


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """The command line's settings, for the report (paths as text, the register step's as a dict)."""
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    settings["register"] = dataclasses.asdict(args.register)
    return settings


def run_reregister(args: argparse.Namespace, data: Path) -> int:
    """The re-registration protocol on ``args.scenes``; table on stdout, JSON in ``args.out``."""
    work = args.out / "reregister" / str(args.max_image_size)
    print(_reregister_header(), flush=True)
    scenes: dict[str, Any] = {}
    for label, image_dir, truth, size in reregister_scenes(args, data, work):
        scenes[label] = reregister_scene(label, image_dir, truth, size, args)
    if not scenes:
        print(f"no scene found in {data} (set P35P_DATA)")
        return 1
    print(format_reregister_summary(scenes))
    settings = _settings(args)
    report = {"settings": settings, "pycolmap": pycolmap.__version__, "scenes": scenes}
    path = args.out / f"bench_register_reregister_{args.max_image_size}.json"
    write_json_atomic(path, report)
    print(f"\nwritten: {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder (bench_register.json, work files)")
    parser.add_argument("--protocol", choices=["leave-one-out", "reregister"], default="leave-one-out")
    parser.add_argument(
        "--scenes",
        nargs="+",
        default=None,
        choices=REREGISTER_SCENES,
        help="default: fountain lund planar (leave-one-out), all (reregister)",
    )
    parser.add_argument("--max-image-size", type=int, default=400, help="SIFT resolution for the real scenes")
    parser.add_argument("--max-image-size-planar", type=int, default=1024, help="SIFT resolution for the planar scene")
    parser.add_argument("--limit", type=int, default=None, help="leave out only the first N images of each scene")
    parser.add_argument("--num-threads", type=int, default=2)
    parser.add_argument("--draws", type=int, default=3, help="reregister: random draws per scene (seeds 0, 1, ...)")
    parser.add_argument("--fraction", type=float, default=0.25, help="reregister: share of the images taken out")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="reregister: seeds of the mixed variants")
    parser.add_argument(
        "--each",
        action="store_true",
        help="reregister: every registered image taken out alone, once (leave-one-out against the full model)",
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="register.KEY=VALUE",
        help="settings of the register step (the [register] section of the config)",
    )
    args = parser.parse_args(argv)
    if any(not item.startswith("register.") for item in args.set):
        parser.error("--set takes register.KEY=VALUE settings only")
    try:
        args.register = load_config(None, args.set).register
    except ConfigError as error:
        parser.error(str(error))
    loo_scenes = ("fountain", "lund", "planar")
    if args.scenes is None:
        args.scenes = list(loo_scenes if args.protocol == "leave-one-out" else REREGISTER_SCENES)
    elif args.protocol == "leave-one-out" and not set(args.scenes) <= set(loo_scenes):
        parser.error(f"leave-one-out runs on {', '.join(loo_scenes)} only")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    pycolmap.logging.minloglevel = 2

    data = data_root(Path(__file__).resolve().parents[1])
    if args.protocol == "reregister":
        return run_reregister(args, data)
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
    settings = _settings(args)
    write_json_atomic(args.out / "bench_register.json", {"settings": settings, "summary": summary, "images": rows})
    print(f"\nwritten: {args.out / 'bench_register.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
