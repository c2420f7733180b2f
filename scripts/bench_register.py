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
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pycolmap

from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.geometry import RansacOptions, estimate_pose_focal
from p35p_sfm.io import write_json_atomic
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.register import ImageResult, register_images

logger = logging.getLogger("bench_register")

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the planar scene


def planar_scene(
    directory: Path,
    *,
    num_images: int = 8,
    focal_factors: Sequence[float] = (1.0, 0.6, 1.5, 2.5, 0.8, 1.2, 2.0, 3.0),
    tilt_deg: float = 35.0,
    grid: int = 20,
    width: int = 1024,
    height: int = 768,
    seed: int = 0,
) -> pycolmap.Reconstruction:
    """Render a scene whose 3D points lie exactly on one tilted plane; return its ground truth.

    The points sit on a jittered ``grid`` x ``grid`` lattice in a square of side 2 on the
    plane through the origin whose normal is tilted by ``tilt_deg`` from the z axis, so
    that the rendered patches (pycolmap's ``synthesize_images``, one PNG per image in
    ``directory``) hardly overlap. Image k has its own SIMPLE_RADIAL camera (no distortion)
    of focal ``focal_factors[k % len] * 1.2 * max(width, height)``, looks at the origin from
    a direction within 30° of the plane normal and stands at the distance where the square
    fills about 80 % of the frame. Every point seen by two or more images has a track.
    """
    rng = np.random.default_rng(seed)
    tilt = math.radians(tilt_deg)
    normal = np.array([0.0, math.sin(tilt), math.cos(tilt)])
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(normal, e1)
    lattice = (np.arange(grid) + 0.5) / grid * 2 - 1
    u, v = np.meshgrid(lattice, lattice)
    uv = np.stack([u.ravel(), v.ravel()], axis=1) + rng.uniform(-0.3, 0.3, (grid * grid, 2)) / grid
    xyz = uv[:, :1] * e1 + uv[:, 1:] * e2

    rec = pycolmap.Reconstruction()
    observations: dict[int, list[tuple[int, int]]] = {}
    for k in range(num_images):
        image_id = camera_id = k + 1
        focal = focal_factors[k % len(focal_factors)] * 1.2 * max(width, height)
        camera = pycolmap.Camera.create_from_model_name(camera_id, "SIMPLE_RADIAL", focal, width, height)
        rec.add_camera_with_trivial_rig(camera)
        # Viewing direction: the plane normal turned by up to 30° about a random axis.
        angle = math.radians(rng.uniform(10, 30))
        axis = np.cross(normal, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        direction = pycolmap.Rotation3d(axis * angle).matrix() @ normal  # from the origin to the camera
        distance = 1.0 * focal / (0.8 * min(width, height) / 2) * 1.1
        centre = direction * distance
        forward = -direction
        right = np.cross(forward, rng.normal(size=3) * 0.1 + np.array([0.0, 1.0, 0.0]))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        in_cam = xyz @ rotation.T + cam_from_world.translation
        projected = focal * in_cam[:, :2] / in_cam[:, 2:] + np.array([width / 2, height / 2])
        inside = np.flatnonzero(
            (in_cam[:, 2] > 0) & np.all((projected >= 20) & (projected < np.array([width, height]) - 20), axis=1)
        )
        image = pycolmap.Image(
            name=f"planar_{k:02d}.png", keypoints=projected[inside], camera_id=camera_id, image_id=image_id
        )
        rec.add_image_with_trivial_frame(image, cam_from_world)
        for point2D_idx, point_index in enumerate(inside):
            observations.setdefault(int(point_index), []).append((image_id, point2D_idx))
    for point_index, elements in observations.items():
        if len(elements) >= 2:
            track = pycolmap.Track([pycolmap.TrackElement(i, j) for i, j in elements])
            rec.add_point3D(xyz[point_index], track)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, directory)
    return rec


def model_without(truth: pycolmap.Reconstruction, name: str) -> pycolmap.Reconstruction:
    """A copy of ``truth`` in which image ``name`` is not registered (its observations removed)."""
    model = pycolmap.Reconstruction(truth)
    image = model.find_image_with_name(name)
    model.deregister_frame(image.frame_id)
    return model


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


# --------------------------------------------------------------------------- measuring


def pose_errors(
    cam_from_world: pycolmap.Rigid3d, truth: pycolmap.Image, truth_from_model: pycolmap.Sim3d
) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre error (ground-truth units) of a model pose."""
    matrix = truth_from_model.matrix()
    scaled_rotation = matrix[:, :3]
    rotation_in_truth = cam_from_world.rotation.matrix() @ (scaled_rotation / truth_from_model.scale).T
    centre_in_truth = scaled_rotation @ (-cam_from_world.rotation.matrix().T @ cam_from_world.translation) + matrix[:, 3]
    delta = rotation_in_truth @ truth.cam_from_world().rotation.matrix().T
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(delta) - 1) / 2))))
    return angle, float(np.linalg.norm(centre_in_truth - truth.projection_center()))


def run_estimators(
    result: ImageResult, width: int, height: int, mapper: MapperConfig
) -> dict[str, dict[str, Any]]:
    """Ours and stock pycolmap on the correspondences ``result`` holds, same threshold and trial cap."""
    size = max(width, height)
    centre = (width / 2.0, height / 2.0)
    out: dict[str, dict[str, Any]] = {}

    options = RansacOptions(
        confidence=mapper.ransac_confidence,
        max_iterations=mapper.ransac_max_iterations,
        min_num_inliers=mapper.abs_pose_min_num_inliers,
        min_focal=mapper.min_focal_ratio * size,
        max_focal=mapper.max_focal_ratio * size,
    )
    start = time.perf_counter()
    ours = estimate_pose_focal(result.points2D, result.points3D, centre, max_error=mapper.abs_pose_max_error, options=options)
    seconds = time.perf_counter() - start
    out["ours"] = {"seconds": seconds, "estimate": None if ours is None else (ours.cam_from_world, ours.focal_length, ours.num_inliers)}

    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = True
    estimation.ransac.max_error = mapper.abs_pose_max_error
    estimation.ransac.confidence = mapper.ransac_confidence
    estimation.ransac.max_num_trials = mapper.ransac_max_iterations
    estimation.ransac.random_seed = 0
    # "stock": pose + focal, the camera model ours estimates; "stock+k": also the radial
    # distortion, as the stock incremental mapper refines an image of unknown focal.
    for method, refine_distortion in (("stock", False), ("stock+k", True)):
        camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL", 1.2 * size, width, height)
        refinement = pycolmap.AbsolutePoseRefinementOptions()
        refinement.refine_focal_length = True
        refinement.refine_extra_params = refine_distortion
        start = time.perf_counter()
        answer = (
            pycolmap.estimate_and_refine_absolute_pose(result.points2D, result.points3D, camera, estimation, refinement)
            if len(result.points2D) >= 4
            else None
        )
        seconds = time.perf_counter() - start
        out[method] = {
            "seconds": seconds,
            "estimate": None if answer is None else (answer["cam_from_world"], camera.mean_focal_length(), answer["num_inliers"]),
        }
    return out


def measure(
    result: ImageResult,
    output_model: pycolmap.Reconstruction,
    truth: pycolmap.Reconstruction,
    truth_from_model: pycolmap.Sim3d,
    mapper: MapperConfig,
) -> dict[str, Any]:
    """One row per method: the registration pipeline, and ours / stock on its correspondences."""
    truth_image = truth.find_image_with_name(result.name)
    truth_focal = truth.cameras[truth_image.camera_id].mean_focal_length()
    width, height = truth.cameras[truth_image.camera_id].width, truth.cameras[truth_image.camera_id].height
    rows: dict[str, Any] = {"name": result.name, "num_correspondences": result.num_correspondences}

    # Success is the mapper's acceptance rule: enough inliers, and a large enough share of them.
    min_inliers = max(mapper.abs_pose_min_num_inliers, mapper.abs_pose_min_inlier_ratio * result.num_correspondences)

    def row(pose: pycolmap.Rigid3d | None, focal: float | None, inliers: int, seconds: float) -> dict[str, Any]:
        if pose is None:
            return {"success": False, "num_inliers": 0, "seconds": seconds}
        rotation, centre = pose_errors(pose, truth_image, truth_from_model)
        return {
            "success": inliers >= min_inliers, "num_inliers": inliers, "seconds": seconds,
            "rotation_error_deg": rotation, "centre_error": centre, "focal_error": abs(focal - truth_focal) / truth_focal,
        }

    if result.registered:
        image = output_model.images[result.image_id]
        rows["register"] = row(image.cam_from_world(), result.focal_length, result.num_inliers, math.nan)
    else:
        rows["register"] = {"success": False, "reason": result.reason, "num_inliers": result.num_inliers}
        print(f"{result.name}: not registered: {result.reason}")
    for method, outcome in run_estimators(result, width, height, mapper).items():
        estimate = outcome["estimate"]
        if estimate is None:
            rows[method] = row(None, None, 0, outcome["seconds"])
        else:
            rows[method] = row(estimate[0], estimate[1], estimate[2], outcome["seconds"])
    return rows


# --------------------------------------------------------------------------- scenes


def _data_root() -> Path:
    return Path(os.environ.get("P35P_DATA", ROOT.parent / "shared" / "datasets"))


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
        measured = measure(result.images[0], result.reconstruction, truth, own.sim3, mapper)
        measured["register"]["seconds"] = seconds
        measured |= {
            "scene": name, "model_num_images": model.num_reg_images(),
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
    truth = planar_scene(image_dir)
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
            model, database if database.exists() else None, [image_dir / image.name],
            model_image_dir=image_dir, features=features, matching=matching, mapper=mapper, database_out=kept,
        )
        seconds = time.perf_counter() - start
        measured = measure(result.images[0], result.reconstruction, truth, pycolmap.Sim3d(), mapper)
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
        summary[scene]["model_centre_error_median"] = float(np.median([r["model_centre_error_median"] for r in scene_rows]))
    return summary


def _format_summary(summary: dict[str, Any]) -> str:
    lines = ["", f"{'scene':<9} {'method':<9} {'success':>8} {'rot° med/max':>14} {'centre med/max':>18} "
             f"{'focal % med/max':>16} {'ms med':>8}"]
    for scene, entry in summary.items():
        for method in METHODS:
            e = entry[method]

            def pair(key: str, scale: float = 1.0, spec: str = ".3f") -> str:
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
    parser.add_argument("--scenes", nargs="+", default=["fountain", "lund", "planar"], choices=["fountain", "lund", "planar"])
    parser.add_argument("--max-image-size", type=int, default=400, help="SIFT resolution for the real scenes")
    parser.add_argument("--max-image-size-planar", type=int, default=1024, help="SIFT resolution for the planar scene")
    parser.add_argument("--limit", type=int, default=None, help="leave out only the first N images of each scene")
    parser.add_argument("--num-threads", type=int, default=2)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    pycolmap.logging.minloglevel = 2

    data = _data_root()
    print(_header(), flush=True)
    rows: list[dict[str, Any]] = []
    for scene in args.scenes:
        work = args.out / "work" / scene
        if scene == "planar":
            rows += planar(work, args)
            continue
        folder = data / ("fountain-P11" if scene == "fountain" else "lund-door")
        if not folder.is_dir():
            print(f"{scene}: not found at {folder} (set P35P_DATA); skipped")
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
