#!/usr/bin/env python3
"""Mapping benchmark: our mapper against stock ``pycolmap.incremental_mapping`` and ``pycolmap.global_mapping``.

The mappers (``--mappers``: ``ours``, ``stock`` incremental, ``global`` = GLOMAP) run on copies
of the same database (SIFT on the CPU at ``--max-image-size``, exhaustive matching, one camera
per image), so only the mapping stage differs. Scenes (from ``../shared/datasets`` or
``$P35P_DATA``):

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
- ``fountain-mixed``, ``lund-door-mixed``: like internet photos: every image digitally zoomed
  about its centre by its own factor (log-uniform 1–3×) and given its own radial distortion
  (k1 uniform in [−0.1, 0.05] on the zoomed focal, SIMPLE_RADIAL), no EXIF. One row per
  ``--seeds`` value, ``<scene>-sN``; exact ground truth (each image's K and k1; lund-door's own
  k = −0.034 is removed in the same resampling). EXIF focal lengths are not used.
- ``fountain-far``, ``lund-door-far``: two or three images (chosen by the seed) replaced by
  narrow central crops resampled to full size, distant views with a focal length 3–5× the
  guess 1.2·max(w, h); the others unchanged (EXIF not used). Rows ``<scene>-sN``.
- ``sacre-coeur``: ten internet photos, no EXIF, no ground truth: images registered, 3D points,
  mean reprojection error, and how the mappers' focal lengths agree, image by image.
- ``split``: a synthetic strip of 40 images along a wall (a database, no pictures:
  ``p35p_sfm.synthetic.synthesize_strip_database``, one row per ``--seeds`` value) whose two
  halves link only through the two images next to the middle, 25 true matches (and 3 wrong;
  ``--cut-matches``, rows ``split-mM-sN`` when not 25)
  (``split-sN``): incremental mapping splits it there and our mapper joins the models
  (``mapper.join_models``); ``split-sN-whole``: the same strip with every overlapping pair
  matched, the accuracy a joined model should reach.
  (All made by ``p35p_sfm.testing.datasets``; images under ``DIR/<size>/<row>/images``.)

For each scene and mapper: images registered (largest model, and in all models), number of
models, relative rotation / camera-centre / focal errors against ground truth (median and
max, largest model, ``p35p_sfm.evaluate.evaluate_model``), 3D points and mean reprojection
error, mapping-stage wall and CPU time (process CPU time, all threads), and the ratios ours /
stock and global / stock. No mapper extracts point colours; stock's and global's times include
writing their models (they always do, a few ms here). Where there is ground truth and ours ran,
an ``oracle`` row: ours' tracks bundle-adjusted from the true poses and cameras (``oracle_model``),
the floor of the camera model the mappers fit. With ``--track-spread K`` each mapper's model is
also adjusted to convergence and then re-adjusted K times without a random 0.5 % of its tracks
(``track_spread``): how far its centre median moves with the tracks it happened to keep.

    scripts/bench_mapping.py [--max-image-size 1600] [--out DIR] [--repeats N] [--scenes ...]
                             [--seeds 0 1 2] [--mappers ours stock global] [--track-spread K]

Prints a table and writes ``DIR/bench_mapping_<size>.json`` (DIR: ``--out``, default
``build/bench_mapping``). Databases are kept in ``DIR/<size>/<scene>/database.db`` and reused
by later runs (delete DIR to start afresh; a mixed or far row's images and database are made
again when its warps change); so are the largest models, ``<mapper>_model``, for inspection. With ``--repeats N`` each mapper runs N times (alternating;
run k with random seed k) and every figure is the median over the runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import pickle
import shutil
import statistics
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from p35p_sfm import incremental_mapping
from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.events import ModelFinished, Observer
from p35p_sfm.io import write_json_atomic
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.synthetic import synthesize_strip_database
from p35p_sfm.testing.datasets import (
    FOUNTAIN,
    IMAGE_SUFFIXES,
    LUND_DOOR,
    SACRE_COEUR,
    build_database,
    crop_ground_truth,
    data_root,
    distant_warps,
    far_warps,
    find_scene,
    mixed_warps,
    prepare_warped,
    write_cropped_images,
)
from p35p_sfm.testing.foreign_database import (
    HLOC_VERIFICATION,
    hloc_style_matches,
    write_hloc_database,
)

ROOT = Path(__file__).resolve().parents[1]
SCENES = (
    "fountain",
    "fountain-cropped",
    "lund-door",
    "lund-door-noexif",
    "lund-door-cropped",
    "lund-door-zoomed",
    "fountain-mixed",
    "lund-door-mixed",
    "fountain-far",
    "lund-door-far",
    "fountain-distant",
    "lund-door-distant",
    "sacre-coeur",
    "split",
)
MAPPERS = ("ours", "dropin", "stock", "global")
DEFAULT_MAPPERS = ("ours", "stock", "global")
#: Share of a model's tracks ``--track-spread`` leaves out per trial: about as many as ours' and
#: stock's models differ by on the mixed lund-door scenes (0.3–0.6 %).
TRACK_SPREAD_SHARE = 0.005
#: Images of the ``split`` scene's strip, cut in the middle.
SPLIT_NUM_IMAGES = 40
#: True matches its cut keeps (``synthesize_strip_database``'s default).
SPLIT_CUT_MATCHES = 25


# --------------------------------------------------------------------------- running the mappers


#: ``--set KEY=VALUE`` overrides of our mapper's config (MapperConfig fields), parsed.
MAPPER_OVERRIDES: dict[str, Any] = {}


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` (``mapper.`` prefix optional) → a MapperConfig field and its typed value."""
    key, _, value = text.partition("=")
    key = key.removeprefix("mapper.")
    fields = {f.name: f for f in dataclasses.fields(MapperConfig)}
    if key not in fields or not value:
        raise argparse.ArgumentTypeError(f"not a mapper setting: {text!r}")
    default = getattr(MapperConfig(), key)
    if isinstance(default, bool):
        return key, value.lower() in ("1", "true", "yes")
    return key, type(default)(value)


def run_ours(
    database: Path, num_threads: int, seed: int = 0, observers: Sequence[Observer] = ()
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """Our mapper on ``database`` (with :data:`MAPPER_OVERRIDES`): models (largest first), wall and CPU seconds."""
    config = MapperConfig(num_threads=num_threads, extract_colors=False, seed=seed, **MAPPER_OVERRIDES)
    wall, cpu = time.perf_counter(), time.process_time()
    models = run_mapper(database, None, config, observers)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return sorted(models, key=lambda m: -m.num_reg_images()), wall, cpu


def run_pycolmap(
    method: str, database: Path, image_dir: Path, output: Path, num_threads: int, seed: int = 0
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """``pycolmap.incremental_mapping`` (``stock``) or ``pycolmap.global_mapping`` (``global``,
    GLOMAP) on ``database``, models written to ``output``: models (largest first), wall and CPU seconds."""
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    if method == "stock":
        options, mapping = pycolmap.IncrementalPipelineOptions(), pycolmap.incremental_mapping
        options.extract_colors = False
    else:
        options, mapping = pycolmap.GlobalPipelineOptions(), pycolmap.global_mapping
        options.mapper.num_threads, options.mapper.random_seed = num_threads, seed
    options.num_threads = num_threads
    options.random_seed = seed
    wall, cpu = time.perf_counter(), time.process_time()
    models = mapping(database, image_dir, output, options)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return sorted(models.values(), key=lambda m: -m.num_reg_images()), wall, cpu


def run_dropin(
    database: Path, image_dir: Path, output: Path, num_threads: int, seed: int = 0
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """Ours through ``p35p_sfm.incremental_mapping`` with the options ``stock`` gets (and
    :data:`MAPPER_OVERRIDES`): models (largest first), wall and CPU seconds."""
    shutil.rmtree(output, ignore_errors=True)
    options = {"num_threads": num_threads, "random_seed": seed, "extract_colors": False}
    config = MapperConfig(**MAPPER_OVERRIDES) if MAPPER_OVERRIDES else None
    wall, cpu = time.perf_counter(), time.process_time()
    models = incremental_mapping(database, image_dir, output, options, config=config)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return sorted(models.values(), key=lambda m: -m.num_reg_images()), wall, cpu


def run_mapper_named(
    method: str,
    database: Path,
    image_dir: Path,
    work: Path,
    num_threads: int,
    observers: Sequence[Observer] = (),
    seed: int = 0,
) -> tuple[list[pycolmap.Reconstruction], float, float]:
    """One of :data:`MAPPERS` on ``database`` with random ``seed``: models (largest first), wall
    and CPU seconds."""
    if method == "ours":
        return run_ours(database, num_threads, seed, observers=observers)
    if method == "dropin":
        return run_dropin(database, image_dir, work / "dropin_sparse", num_threads, seed)
    return run_pycolmap(method, database, image_dir, work / f"{method}_sparse", num_threads, seed)


def measure(
    models: Sequence[pycolmap.Reconstruction], truth: pycolmap.Reconstruction | None, num_images: int
) -> dict[str, Any]:
    """Registered counts and the errors of the largest model against ``truth``.

    Without ``truth`` (a scene without ground truth) the counts are over the ``num_images``
    images of the database and there are no errors, only points and reprojection error.
    """
    row: dict[str, Any] = {
        "num_models": len(models),
        "num_ground_truth": num_images if truth is None else sum(image.has_pose for image in truth.images.values()),
        "num_registered": 0,
        "num_registered_all_models": sum(m.num_reg_images() for m in models),
    }
    if not models:
        return row
    if truth is None:
        row["num_registered"] = models[0].num_reg_images()
        row["focal_lengths"] = focal_lengths(models[0])
    else:
        evaluation = evaluate_model(models[0], truth)
        row["num_registered"] = evaluation.num_registered
        row |= evaluation.summary()
        row["focal_lengths"] = {r.name: r.focal_length for r in evaluation.images}
    row["num_points3D"] = models[0].num_points3D()
    row["mean_reprojection_error"] = float(models[0].compute_mean_reprojection_error())
    return row


def focal_sigma_coverage(
    model: pycolmap.Reconstruction, truth: pycolmap.Reconstruction, sigmas: dict[int, float]
) -> dict[str, Any]:
    """Whether each image's stated σ_f covers its focal error: ``focal_sigma_covered`` (images with
    |f − f_gt| ≤ 3 σ_f), ``focal_sigma_count`` (images with a σ_f and a ground truth),
    ``focal_sigma_ratio_max`` (largest σ_f / f), ``focal_flagged`` (σ_f / f above the flag level)."""
    truth_focal = {image.name: image.camera.mean_focal_length() for image in truth.images.values() if image.has_pose}
    flag = MapperConfig(**MAPPER_OVERRIDES).focal_sigma_flag_ratio
    covered = count = 0
    ratios, flagged, per_image = [], [], {}
    for image in model.images.values():
        if not image.has_pose or image.camera_id not in sigmas or image.name not in truth_focal:
            continue
        focal, sigma = image.camera.mean_focal_length(), sigmas[image.camera_id]
        error = abs(focal - truth_focal[image.name])
        count += 1
        covered += error <= 3 * sigma
        ratios.append(sigma / focal)
        per_image[image.name] = {"sigma": sigma, "error": error}
        if sigma / focal > flag:
            flagged.append(image.name)
    return {
        "focal_sigma_covered": covered,
        "focal_sigma_count": count,
        "focal_sigma_ratio_max": max(ratios) if ratios else None,
        "focal_flagged": flagged,
        "focal_sigmas": per_image,
    }


def oracle_model(
    model: pycolmap.Reconstruction, truth: pycolmap.Reconstruction, num_threads: int
) -> pycolmap.Reconstruction:
    """``model``'s tracks bundle-adjusted from the ground truth: what the observations allow.

    A copy of ``model`` in the ground truth's frame, every registered image given its true pose,
    focal length and radial term, its principal point at the image centre (where both mappers
    hold it; the truth's may be elsewhere), then plain global adjustments (no priors, principal
    points fixed) until the focal lengths stop moving. A mapper whose focal lengths match the
    oracle's has reached the optimum of its camera model on these observations.
    """
    rec = pycolmap.Reconstruction(model)
    rec.transform(evaluate_model(model, truth).sim3)
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        true_image = truth.find_image_with_name(image.name)
        camera = rec.cameras[image.camera_id]
        camera.params = _true_params(camera, truth.cameras[true_image.camera_id])
        rec.frames[image.frame_id].set_cam_from_world(image.camera_id, true_image.cam_from_world())
    adjust_to_convergence(rec, num_threads)
    return rec


def adjust_to_convergence(rec: pycolmap.Reconstruction, num_threads: int) -> None:
    """Plain global bundle adjustments of ``rec`` (no priors, principal points fixed, pycolmap's
    default tolerances, which are tight) until its focal lengths stop moving."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = False
    options.print_summary = False
    options.ceres.solver_options.num_threads = num_threads
    options.ceres.solver_options.max_num_iterations = 100
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        ba_config.add_image(image_id)
    ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    for _ in range(5):
        before = focal_lengths(rec)
        pycolmap.create_default_ceres_bundle_adjuster(options, ba_config, rec).solve()
        if all(abs(f / before[name] - 1.0) < 1e-6 for name, f in focal_lengths(rec).items()):
            break


def track_spread(
    model: pycolmap.Reconstruction, truth: pycolmap.Reconstruction, trials: int, share: float, num_threads: int
) -> dict[str, Any]:
    """How much a mapper's camera-centre median depends on which tracks it happened to keep.

    ``converged_center_error_median``: that of ``model`` adjusted to convergence (:func:`adjust_to_convergence`;
    equal to the mapper's own figure when its last adjustment reached the optimum). Then
    ``trials`` times a random ``share`` of its tracks (seeded by the trial's index) left out and
    the rest adjusted to convergence: the spread of those medians is what a difference of that
    many tracks between two mappers' models does to the figure.
    """
    base = pycolmap.Reconstruction(model)
    adjust_to_convergence(base, num_threads)
    ids = np.array(sorted(base.points3D))
    medians = []
    for trial in range(trials):
        rec = pycolmap.Reconstruction(base)
        for point3D_id in np.random.default_rng(trial).choice(ids, int(share * len(ids)), replace=False):
            rec.delete_point3D(int(point3D_id))
        adjust_to_convergence(rec, num_threads)
        medians.append(evaluate_model(rec, truth).summary()["center_error_median"])
    return {
        "share": share,
        "converged_center_error_median": evaluate_model(base, truth).summary()["center_error_median"],
        "center_error_medians": medians,
        "center_error_median_sd": statistics.stdev(medians) if len(medians) > 1 else None,
    }


def focal_spread(model: pycolmap.Reconstruction, trials: int, num_threads: int) -> dict[str, Any]:
    """An empirical σ_f to check the stated one against: ``model`` (ours) re-adjusted ``trials``
    times from half of its tracks (a random half per trial, seeded by the trial's index), with
    our mapper's priors and bounds (:data:`MAPPER_OVERRIDES`). A half-sample estimate has twice
    the variance of the full one and shares half of it, so about the full one it varies by σ_f:
    ``focal_sd`` is the sd of the half-sample focals per image (pixels), ``focal_sd_ratio`` that
    over the focal."""
    from p35p_sfm.mapper.priors import adjust_with_priors

    config = MapperConfig(num_threads=num_threads, **MAPPER_OVERRIDES)
    ids = np.array(sorted(model.points3D))
    focals: dict[str, list[float]] = {}
    for trial in range(trials):
        rec = pycolmap.Reconstruction(model)
        for point3D_id in np.random.default_rng(1000 + trial).choice(ids, len(ids) // 2, replace=False):
            rec.delete_point3D(int(point3D_id))
        adjust_with_priors(rec, config, max_iterations=100)
        for name, focal in focal_lengths(rec).items():
            focals.setdefault(name, []).append(focal)
    sd = {name: statistics.stdev(values) for name, values in focals.items() if len(values) > 1}
    base = focal_lengths(model)
    return {
        "trials": trials,
        "focal_sd": sd,
        "focal_sd_ratio": {name: value / base[name] for name, value in sd.items() if name in base},
    }


def _true_params(camera: pycolmap.Camera, true_camera: pycolmap.Camera) -> np.ndarray:
    """``camera``'s params with the truth's focal length and distortion, principal point at the centre.

    The truth's model may differ from the mapper's (fountain-P11: PINHOLE with fx, fy): its
    focal then enters as the mean focal and its distortion must be none.
    """
    if true_camera.model == camera.model:
        params = np.array(true_camera.params, dtype=np.float64)
    else:
        if np.any(np.asarray(true_camera.params)[list(true_camera.extra_params_idxs())] != 0):
            raise ValueError(
                f"ground-truth camera model {true_camera.model_name} has distortion {camera.model_name} cannot hold"
            )
        params = np.zeros(len(camera.params))
        params[list(camera.focal_length_idxs())] = true_camera.mean_focal_length()
    params[list(camera.principal_point_idxs())] = (camera.width / 2.0, camera.height / 2.0)
    return params


def focal_lengths(model: pycolmap.Reconstruction) -> dict[str, float]:
    """Mean focal length (pixels) of each registered image of ``model``, by name."""
    return {image.name: image.camera.mean_focal_length() for image in model.images.values() if image.has_pose}


def bench_scene(
    image_dir: Path,
    truth: pycolmap.Reconstruction | None,
    work: Path,
    args: argparse.Namespace,
    *,
    use_exif_focal: bool = True,
    database: Path | None = None,
    oracle: bool = True,
) -> dict[str, Any]:
    """Database once (``database``: one built already, else ours in ``work``), then ``args.repeats`` runs of each of ``args.mappers`` on copies of it.

    ``database``: a ready database of ``truth`` (synthetic, no pictures: ``image_dir`` empty)
    instead of one built from the images.

    The order of the mappers turns round from one repeat to the next. Each run is measured;
    the summary of a mapper is the median over its runs of every figure (the fewest images
    registered for the counts). With several threads no mapper is bit-for-bit repeatable
    (Ceres sums in parallel), so the errors vary a little too. ``truth`` None: a scene
    without ground truth (see :func:`measure`).
    """
    work.mkdir(parents=True, exist_ok=True)
    if database is None:
        database = work / "database.db"
        reused = database.is_file()  # then features and matching are found done, and their times mean nothing
        steps = build_database(
            image_dir, database, args.max_image_size, args.num_threads, use_exif_focal=use_exif_focal
        )
    else:
        reused, steps = True, {}
    # A synthetic database's scene has no pictures: its truth counts the images.
    num_images = sum(path.suffix.lower() in IMAGE_SUFFIXES for path in image_dir.iterdir())
    if num_images == 0 and truth is not None:
        num_images = truth.num_images()
    methods = list(args.mappers)
    for method in methods:
        shutil.copyfile(database, work / f"{method}.db")
    runs: dict[str, list[dict[str, Any]]] = {method: [] for method in methods}
    last: dict[str, pycolmap.Reconstruction] = {}
    for repeat in range(args.repeats):
        shift = repeat % len(methods)
        for method in methods[shift:] + methods[:shift]:
            finished: list[ModelFinished] = []
            observers = [lambda e, finished=finished: finished.append(e) if isinstance(e, ModelFinished) else None]
            # Repeat k runs every mapper with random seed k: the repeats sample the spread of a
            # mapper on one database, which on thin databases is large (docs/log/foreign-databases.md).
            models, wall, cpu = run_mapper_named(
                method, work / f"{method}.db", image_dir, work, args.num_threads, observers, seed=repeat
            )
            runs[method].append(measure(models, truth, num_images) | {"wall_s": wall, "cpu_s": cpu})
            if method == "ours" and models and truth is not None:
                sigmas = next((e.focal_sigmas for e in finished if e.reconstruction is models[0]), {})
                runs[method][-1] |= focal_sigma_coverage(models[0], truth, sigmas)
            if models:
                last[method] = models[0]
                model_dir = work / f"{method}_model"
                model_dir.mkdir(exist_ok=True)
                models[0].write(model_dir)
    row: dict[str, Any] = {"database": {**steps, "max_image_size": args.max_image_size, "reused": reused}}
    for method in methods:
        row[method] = summarize(runs[method])
    if oracle and "ours" in last and truth is not None:
        wall, cpu = time.perf_counter(), time.process_time()
        oracle = oracle_model(last["ours"], truth, args.num_threads)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        row["oracle"] = summarize([measure([oracle], truth, num_images) | {"wall_s": wall, "cpu_s": cpu}])
    if args.focal_spread and "ours" in last:
        row["ours"]["focal_spread"] = focal_spread(last["ours"], args.focal_spread, args.num_threads)
    if args.track_spread and truth is not None:
        for method, model in last.items():
            row[method]["track_spread"] = track_spread(
                model, truth, args.track_spread, TRACK_SPREAD_SHARE, args.num_threads
            )
    for method in ("ours", "global"):
        if method in methods and "stock" in methods:
            key = "ratio" if method == "ours" else "ratio_global"
            row[key] = {k: row[method][k] / row["stock"][k] for k in ("wall_s", "cpu_s")}
            if method in last and "stock" in last:
                row["agreement" if method == "ours" else "agreement_global"] = compare_models(
                    last[method], last["stock"], truth
                )
    return row


def compare_models(
    ours: pycolmap.Reconstruction, stock: pycolmap.Reconstruction, truth: pycolmap.Reconstruction | None
) -> dict[str, float]:
    """How far apart two mappers' models are: are their errors those of one solution?

    ``shared_observations``: observations (image name, 2D point) in both models over those in
    either. ``focal_difference_*``: per image registered in both, |f - f_stock| / f_stock.
    ``center_difference_*``: per image registered in both, the distance between its two
    camera centres, each model mapped onto ``truth`` by its own Sim3 (ground-truth units).
    Without ``truth``, ``rotation_difference_deg_*``: relative rotation errors of ``ours``
    taking ``stock`` as the reference, and ``center_difference_*`` with ``ours`` mapped onto
    ``stock``, in units of the median distance of ``stock``'s cameras from their centroid.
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
    focal_ours, focal_stock = focal_lengths(ours), focal_lengths(stock)
    differences = [abs(focal_ours[n] / focal_stock[n] - 1) for n in sorted(focal_ours.keys() & focal_stock.keys())]
    if differences:
        result["focal_difference_median"] = statistics.median(differences)
        result["focal_difference_max"] = max(differences)
    if truth is None:
        evaluation = evaluate_model(ours, stock)
        stats = evaluation.summary()
        centres = np.array([image.projection_center() for image in stock.images.values() if image.has_pose])
        spread = float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1))) if len(centres) else 0.0
        result["rotation_difference_deg_median"] = stats["rotation_error_deg_median"]
        result["rotation_difference_deg_max"] = stats["rotation_error_deg_max"]
        if stats["center_error_median"] is not None and spread > 0:
            result["center_difference_median"] = stats["center_error_median"] / spread
            result["center_difference_max"] = stats["center_error_max"] / spread
        return result
    aligned = []
    for model in (ours, stock):
        sim3 = evaluate_model(model, truth).sim3
        if sim3 is None:
            return result
        aligned.append(
            {
                image.name: sim3.matrix()[:, :3] @ image.projection_center() + sim3.matrix()[:, 3]
                for image in model.images.values()
                if image.has_pose
            }
        )
    names = sorted(aligned[0].keys() & aligned[1].keys())
    distances = [float(np.linalg.norm(aligned[0][n] - aligned[1][n])) for n in names]
    if distances:
        result["center_difference_median"] = statistics.median(distances)
        result["center_difference_max"] = max(distances)
    return result


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median of each figure over ``runs`` (minimum for the counts), with the runs themselves."""
    summary: dict[str, Any] = {}
    for key in dict.fromkeys(key for run in runs for key in run):  # a run without a model has fewer
        if key == "focal_lengths":
            continue
        values = [run.get(key) for run in runs]
        if any(isinstance(v, (list, dict)) for v in values):  # per-image details: those of the last run
            summary[key] = values[-1]
        elif any(v is None for v in values):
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
    "reg: ground-truth images (all images without ground truth) in the largest model; all: images registered\n"
    "in all models; mdl: models. centre: 1e-3 ground-truth units (mm for fountain-P11; the lund-door reference\n"
    "has an arbitrary scale). Errors, points (pts) and mean reprojection error (px) are those of the largest\n"
    "model; wall/cpu: mapping stage only (process CPU time, all threads). oracle: ours' tracks adjusted from\n"
    "the ground truth's poses and cameras, principal points at the image centre as the mappers hold them.\n"
    "X vs stock: the two largest models of the last run, observations in both / in either, per-image focal\n"
    "difference, and the distance between an image's two camera centres, each model aligned to the ground\n"
    "truth (units as centre; without ground truth, X's model aligned to stock's, in units of the median\n"
    "camera distance from the centroid)."
)


def format_table(report: dict[str, Any], *, legend: bool = True) -> str:
    header = (
        f"{'scene':<20} {'mapper':<6} {'reg':>5} {'all':>3} {'mdl':>3}  {'rot ° med/max':>13}  "
        f"{'centre med/max':>15}  {'focal % med/max':>15}  {'pts':>6} {'px':>5}  {'wall s':>6} {'cpu s':>6}"
    )
    lines = [
        f"max_image_size {report['max_image_size']}, {report['num_threads']} threads, pycolmap {report['pycolmap']}, "
        f"median of {report['repeats']} run(s) per mapper",
        header,
        "-" * len(header),
    ]
    for scene, row in report["scenes"].items():
        methods = [method for method in MAPPERS if method in row]
        for method in [*methods, "oracle"] if "oracle" in row else methods:
            r = row[method]
            points, reprojection = r.get("num_points3D"), r.get("mean_reprojection_error")
            lines.append(
                f"{scene:<20} {method:<6} {r['num_registered']:>2}/{r['num_ground_truth']:<2} "
                f"{r['num_registered_all_models']:>3} {r['num_models']:>3}  "
                f"{_pair(r, 'rotation_error_deg', 1, '.3f'):>13}  "
                f"{_pair(r, 'center_error', 1000, '.1f'):>15}  "
                f"{_pair(r, 'focal_error', 100, '.2f'):>15}  "
                f"{'-' if points is None else points:>6} {'-' if reprojection is None else format(reprojection, '.3f'):>5}  "
                f"{r['wall_s']:>6.2f} {r['cpu_s']:>6.2f}"
            )
        for key, name in (("ratio", "ours/stock"), ("ratio_global", "global/stock")):
            if key in row:
                lines.append(
                    f"{'':<20} {name:<{len(header) - 35}} {row[key]['wall_s']:>6.2f} {row[key]['cpu_s']:>6.2f}"
                )
        for key, name in (("agreement", "ours"), ("agreement_global", "global")):
            agreement = row.get(key)
            if not agreement:
                continue
            text = f"{'':<20} {name} vs stock: {100 * agreement['shared_observations']:.2f} % of observations shared"
            if "focal_difference_max" in agreement:
                text += (
                    f", focal {100 * agreement['focal_difference_median']:.2f} / "
                    f"{100 * agreement['focal_difference_max']:.2f} % apart"
                )
            if "center_difference_max" in agreement:
                scale, spec = (1000, ".2f") if "rotation_difference_deg_max" not in agreement else (1, ".4f")
                text += (
                    f", centres {format(scale * agreement['center_difference_median'], spec)} / "
                    f"{format(scale * agreement['center_difference_max'], spec)} apart"
                )
            lines.append(text + " (med/max)")
        for method in methods:
            spread = row[method].get("track_spread")
            if spread and spread["center_error_median_sd"] is not None:
                lines.append(
                    f"{'':<20} {method}: centre median {1000 * spread['converged_center_error_median']:.2f} adjusted to "
                    f"convergence; without {100 * spread['share']:g} % of its tracks "
                    f"{1000 * statistics.mean(spread['center_error_medians']):.2f} ± "
                    f"{1000 * spread['center_error_median_sd']:.2f} (mean ± sd, {len(spread['center_error_medians'])} trials)"
                )
        if row.get("ground_truth") is False:
            lines += _focal_table(row, methods)
    if legend:
        lines.append(LEGEND)
    return "\n".join(lines)


def _focal_table(row: dict[str, Any], methods: Sequence[str]) -> list[str]:
    """Per-image focal length (pixels) of each mapper's last run, for a scene without ground truth."""
    focals = {method: row[method]["runs"][-1].get("focal_lengths", {}) for method in methods}
    names = sorted(set().union(*focals.values()))
    lines = [f"{'':<20} {'focal px':<26}" + "".join(f"{method:>9}" for method in methods)]
    for name in names:
        values = [focals[method].get(name) for method in methods]
        lines.append(f"{'':<20} {name:<26}" + "".join("        -" if v is None else f"{v:>9.1f}" for v in values))
    return lines


def bench_variants(
    scene: str, folder: Path, work: Path, args: argparse.Namespace
) -> Iterator[tuple[str, dict[str, Any]]]:
    """(row label, :func:`bench_scene` row) of ``scene``.

    One row per fraction for the cropped/zoomed lund-door, one per seed for the mixed, far and
    distant variants.
    """
    if scene.endswith(("-mixed", "-far", "-distant")):
        reference = load_ground_truth(folder if scene.startswith("fountain") else folder / "colmap_ground_truth")
        for seed in args.seeds:
            label = f"{scene}-s{seed}"
            print(f"{label} ...", file=sys.stderr, flush=True)
            if scene.endswith("-mixed"):
                warps = mixed_warps([image.name for image in reference.images.values() if image.has_pose], seed)
            elif scene.endswith("-far"):
                warps = far_warps(reference, seed)
            else:
                warps = distant_warps(reference, seed)
            truth = prepare_warped(folder / "images", reference, warps, work / label)
            extra = {"seed": seed, "warps": {n: dataclasses.asdict(w) for n, w in warps.items()}}
            yield from bench_styles(label, work / label / "images", truth, work / label, args, False, extra)
    elif scene == "split":
        for seed in args.seeds:
            name = "split" if args.cut_matches == SPLIT_CUT_MATCHES else f"split-m{args.cut_matches}"
            for label, cut in ((f"{name}-s{seed}", SPLIT_NUM_IMAGES // 2), (f"split-s{seed}-whole", None)):
                print(f"{label} ...", file=sys.stderr, flush=True)
                (work / label / "images").mkdir(parents=True, exist_ok=True)
                synthetic = work / label / "synthetic.db"
                truth = synthesize_strip_database(
                    synthetic, num_images=SPLIT_NUM_IMAGES, cut=cut, cut_matches=args.cut_matches, seed=seed
                )
                row = bench_scene(work / label / "images", truth, work / label, args, database=synthetic)
                yield label, row | {"seed": seed, "cut": cut, "cut_matches": args.cut_matches if cut else None}
    elif scene == "sacre-coeur":
        print(f"{scene} ...", file=sys.stderr, flush=True)
        yield from bench_styles(scene, folder / "images", None, work / scene, args)
    elif scene == "fountain":
        print(f"{scene} ...", file=sys.stderr, flush=True)
        yield from bench_styles(scene, folder / "images", load_ground_truth(folder), work / scene, args)
    elif scene == "fountain-cropped":
        print(f"{scene} ...", file=sys.stderr, flush=True)
        images = work / scene / "images"
        cropped = write_cropped_images(folder / "images", images)
        truth = crop_ground_truth(load_ground_truth(folder), cropped)
        yield from bench_styles(scene, images, truth, work / scene, args, extra={"cropped_images": cropped})
    elif scene in ("lund-door-cropped", "lund-door-zoomed"):
        reference = load_ground_truth(folder / "colmap_ground_truth")
        zoom = scene == "lund-door-zoomed"
        for fraction in args.fractions:
            label = f"lund-door-{'z' if zoom else 'c'}{fraction:g}"
            print(f"{label} ...", file=sys.stderr, flush=True)
            images = work / label / "images"
            names = write_cropped_images(folder / "images", images, lambda _: True, fraction=fraction, zoom=zoom)
            truth = crop_ground_truth(reference, names, fraction=fraction, zoom=zoom)
            extra = {"fraction": fraction, "zoom": zoom}
            yield from bench_styles(label, images, truth, work / label, args, extra=extra)
    else:
        print(f"{scene} ...", file=sys.stderr, flush=True)
        truth = load_ground_truth(folder / "colmap_ground_truth")
        yield from bench_styles(scene, folder / "images", truth, work / scene, args, scene == "lund-door")


# --------------------------------------------------------------------------- other tools' databases

#: ``--database-style``: ``ours`` (our features and matching, :func:`build_database`), or as
#: other tools build a database: hloc's import (:mod:`p35p_sfm.testing.foreign_database`) of
#: OpenCV SIFT features matched by mutual nearest neighbours, or pycolmap's own SIFT and
#: exhaustive matcher with its default options.
DATABASE_STYLES = (
    "ours",
    "hloc-thin",
    "hloc-sift4k",
    "hloc-rootsift4k",
    "hloc-rootsift8k",
    "hloc-ratio0.7",
    "pycolmap-sift",
)
#: hloc-like styles: (keypoints per image, RootSIFT, ratio test). ``hloc-thin``: the fewest
#: matches, where on sacre-coeur ours broke most often before the false-start rules.
HLOC_STYLES = {
    "hloc-thin": (3000, True, 0.8),
    "hloc-sift4k": (4000, False, 0.85),
    "hloc-rootsift4k": (4000, True, 0.85),
    "hloc-rootsift8k": (8000, True, 0.85),
    "hloc-ratio0.7": (8000, True, 0.7),
}


def bench_styles(
    label: str,
    image_dir: Path,
    truth: pycolmap.Reconstruction | None,
    work: Path,
    args: argparse.Namespace,
    use_exif_focal: bool = True,
    extra: dict[str, Any] | None = None,
) -> Iterator[tuple[str, dict[str, Any]]]:
    """The rows of one scene, one per ``args.styles`` database: ``label`` on ours, and
    ``label/<style>/v<k>`` on each of the ``args.verifications`` databases of another style.

    Without ground truth (sacre-coeur) the foreign rows are measured against
    :func:`pseudo_truth`.
    """
    extra = dict(extra or {})
    if truth is None:
        extra["ground_truth"] = False
    for style in args.styles:
        if style == "ours":
            yield label, bench_scene(image_dir, truth, work, args, use_exif_focal=use_exif_focal) | extra
            continue
        reference = truth if truth is not None else pseudo_truth(image_dir, work, args)
        for seed in range(args.verifications):
            name = f"{label}/{style}/v{seed}"
            print(f"{name} ...", file=sys.stderr, flush=True)
            database = foreign_database(style, seed, image_dir, work / style, args)
            row = bench_scene(image_dir, reference, database.parent, args, database=database, oracle=False)
            yield name, row | {"scene": label, "style": style, "verification_seed": seed, "pseudo_truth": truth is None}


def pseudo_truth(image_dir: Path, work: Path, args: argparse.Namespace) -> pycolmap.Reconstruction:
    """The reference of a scene without ground truth: the global mapper's model on our
    database (seed 0; kept in ``work/reference``), where on sacre-coeur the three mappers agree
    on every focal within 1.5 % (../shared/datasets/README.md)."""
    folder = work / "reference"
    if not (folder / "images.bin").is_file():
        work.mkdir(parents=True, exist_ok=True)
        database = work / "reference.db"
        if not database.is_file():
            build_database(image_dir, work / "database.db", args.max_image_size, args.num_threads)
            shutil.copyfile(work / "database.db", database)
        models, _, _ = run_pycolmap("global", database, image_dir, work / "reference_sparse", args.num_threads)
        folder.mkdir(exist_ok=True)
        models[0].write(folder)
    return pycolmap.Reconstruction(folder)


def foreign_database(style: str, seed: int, image_dir: Path, folder: Path, args: argparse.Namespace) -> Path:
    """``folder/v<seed>/database.db`` built in ``style`` (kept for later runs), its two-view
    geometries verified with RANSAC seed ``seed``; the features and raw matches are shared by
    the seeds (``folder/matches.pkl``, ``folder/matched.db``)."""
    path = folder / f"v{seed}" / "database.db"
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    scratch = path.with_name("building.db")
    scratch.unlink(missing_ok=True)
    if style == "pycolmap-sift":
        shutil.copyfile(_pycolmap_matched(image_dir, folder, args), scratch)
        with pycolmap.Database.open(scratch) as database:
            database.clear_two_view_geometries()
        pairs = path.with_name("pairs.txt")
        pairs.write_text("".join(f"{a} {b}\n" for a, b in itertools.combinations(names, 2)))
        options = pycolmap.TwoViewGeometryOptions()
        options.ransac.random_seed = seed
        pycolmap.verify_matches(scratch, pairs, options=options)
    else:
        keypoints, matches = _hloc_matches(style, image_dir, names, folder, args)
        verification = {"ransac": {**HLOC_VERIFICATION["ransac"], "random_seed": seed}}
        write_hloc_database(scratch, image_dir, keypoints, matches, verification_options=verification)
    scratch.rename(path)
    return path


def _hloc_matches(
    style: str, image_dir: Path, names: Sequence[str], folder: Path, args: argparse.Namespace
) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray]]:
    cache = folder / "matches.pkl"
    if cache.is_file():
        with cache.open("rb") as file:
            return pickle.load(file)
    max_keypoints, root, ratio = HLOC_STYLES[style]
    found = hloc_style_matches(
        image_dir, names, max_keypoints=max_keypoints, max_image_size=args.max_image_size, ratio=ratio, root=root
    )
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "matches.tmp").open("wb") as file:
        pickle.dump(found, file)
    (folder / "matches.tmp").rename(cache)
    return found


def _pycolmap_matched(image_dir: Path, folder: Path, args: argparse.Namespace) -> Path:
    """A database of pycolmap's SIFT (CPU, ``max_image_size``) and exhaustive matching, all its
    options at their defaults (one camera per image)."""
    path = folder / "matched.db"
    if path.is_file():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    scratch = folder / "matching.db"
    scratch.unlink(missing_ok=True)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = args.max_image_size
    extraction.num_threads = args.num_threads
    pycolmap.extract_features(
        scratch,
        image_dir,
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = args.num_threads
    pycolmap.match_exhaustive(scratch, matching_options=matching, device=pycolmap.Device.cpu)
    scratch.rename(path)
    return path


def is_broken(run: dict[str, Any]) -> bool:
    """A model that is no reconstruction of the scene: none, focal median > 10 % or rotation
    median > 2°."""
    focal, rotation = run.get("focal_error_median"), run.get("rotation_error_deg_median")
    return focal is None or rotation is None or focal > 0.10 or rotation > 2.0


def mostly_broken(summary: dict[str, Any]) -> bool:
    """Whether most of the runs in a mapper's :func:`summarize` are :func:`is_broken`."""
    runs = summary["runs"]
    return 2 * sum(is_broken(run) for run in runs) > len(runs)


def foreign_summary(scenes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per scene and style (and per scene over all styles): for each mapper the databases, broken
    runs (:func:`is_broken`, over every repeat), medians over the databases of the focal median,
    worst focal, centre median and images registered; and the databases where ours (and the
    drop-in) broke on most repeats while stock held on most, or registered fewer than stock."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in scenes.values():
        if "style" in row:
            groups.setdefault(f"{row['scene']} {row['style']}", []).append(row)
            groups.setdefault(f"{row['scene']} all", []).append(row)
    summary = {}
    for group, rows in groups.items():
        entry: dict[str, Any] = {"databases": len(rows)}
        for method in MAPPERS:
            runs = [row[method] for row in rows if method in row]
            if not runs:
                continue

            def median(key: str, runs: list[dict[str, Any]] = runs) -> float | None:
                values = [run[key] for run in runs if run.get(key) is not None]
                return statistics.median(values) if values else None

            entry[method] = {
                "runs": sum(len(run["runs"]) for run in runs),
                "broken": sum(is_broken(r) for run in runs for r in run["runs"]),
                "focal_error_median": median("focal_error_median"),
                "focal_error_max": median("focal_error_max"),
                "center_error_median": median("center_error_median"),
                "num_registered": median("num_registered"),
                "num_ground_truth": median("num_ground_truth"),
            }
            if method in ("ours", "dropin") and all("stock" in row for row in rows):
                # Per database: broken on most of its runs, where stock is sound on most of its own.
                entry[method]["broken_where_stock_sound"] = sum(
                    mostly_broken(row[method]) and not mostly_broken(row["stock"]) for row in rows
                )
                entry[method]["fewer_registered_than_stock"] = sum(
                    row[method]["num_registered"] < row["stock"]["num_registered"] for row in rows
                )
        summary[group] = entry
    return summary


def format_foreign_summary(summary: dict[str, dict[str, Any]]) -> str:
    header = (
        f"{'scene / style':<36} {'mapper':<6} {'dbs':>3} {'broken runs':>11} {'focal med %':>11} {'worst %':>8} "
        f"{'centre med':>10} {'reg':>5} {'broken, stock sound':>19}"
    )
    lines = [header, "-" * len(header)]
    for group, entry in summary.items():
        for method in MAPPERS:
            r = entry.get(method)
            if r is None:
                continue

            def fmt(value: float | None, scale: float, spec: str) -> str:
                return "-" if value is None else format(scale * value, spec)

            lines.append(
                f"{group:<36} {method:<6} {entry['databases']:>3} {str(r['broken']) + '/' + str(r['runs']):>11} "
                f"{fmt(r['focal_error_median'], 100, '.2f'):>11} {fmt(r['focal_error_max'], 100, '.1f'):>8} "
                f"{fmt(r['center_error_median'], 1000, '.1f'):>10} "
                f"{fmt(r['num_registered'], 1, 'g'):>2}/{fmt(r['num_ground_truth'], 1, 'g'):<2} "
                f"{r.get('broken_where_stock_sound', ''):>19}"
            )
    lines.append(
        "broken: no model, focal median > 10 % or rotation median > 2°, counted over every run (repeat k\n"
        "has random seed k); broken, stock sound: databases where most runs broke and most of stock's held;\n"
        "medians over the databases of each\n"
        "run's figure; centre: 1e-3 ground-truth units; sacre-coeur against the global mapper's model on our\n"
        "database (no ground truth)."
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-image-size", type=int, default=1600, help="longest side SIFT sees (default 1600)")
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "build" / "bench_mapping",
        help="working and output folder (default build/bench_mapping)",
    )
    parser.add_argument("--num-threads", type=int, default=2)
    parser.add_argument(
        "--repeats", type=int, default=1, help="mapping runs per mapper, run k with random seed k; figures are medians"
    )
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument(
        "--fractions",
        nargs="+",
        type=float,
        default=[0.3],
        metavar="F",
        help="lund-door-cropped/-zoomed: share of each side kept (default 0.3)",
    )
    parser.add_argument(
        "--cut-matches",
        type=int,
        default=SPLIT_CUT_MATCHES,
        metavar="M",
        help=f"split: true matches kept across the cut (default {SPLIT_CUT_MATCHES}; below 15 the pair is dropped)",
    )
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=[0, 1, 2],
        metavar="N",
        help="mixed and far variants: one row per seed (default 0 1 2)",
    )
    parser.add_argument(
        "--mappers",
        nargs="+",
        choices=MAPPERS,
        default=list(DEFAULT_MAPPERS),
        help="mappers to run (default: ours stock global; dropin: ours through p35p_sfm.incremental_mapping)",
    )
    parser.add_argument(
        "--database-style",
        dest="styles",
        nargs="+",
        choices=DATABASE_STYLES,
        default=["ours"],
        help="how each scene's database is built (default: ours); the others as other tools build "
        "them, --verifications databases each",
    )
    parser.add_argument(
        "--verifications",
        type=int,
        default=2,
        metavar="N",
        help="foreign database styles: databases per style and scene, verified with RANSAC seeds 0..N-1 (default 2)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        type=parse_override,
        default=[],
        metavar="KEY=VALUE",
        help="our mapper's settings, e.g. --set ba_priors=false (repeatable)",
    )
    parser.add_argument(
        "--track-spread",
        type=int,
        default=0,
        metavar="K",
        help=f"also adjust each mapper's model to convergence, then K times without a random "
        f"{100 * TRACK_SPREAD_SHARE:g} %% of its tracks: the spread of the centre median (default 0: not done)",
    )
    parser.add_argument(
        "--focal-spread",
        type=int,
        default=0,
        metavar="K",
        help="also re-adjust ours' model K times from a random half of its tracks: an empirical σ_f "
        "per image to check the stated one against (default 0: not done)",
    )
    parser.add_argument("--tag", default="", help="report name suffix: bench_mapping_<size>_<tag>.json")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    MAPPER_OVERRIDES.update(dict(args.overrides))
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    pycolmap.logging.minloglevel = 2

    data = data_root(Path(__file__).resolve().parents[1])
    work = args.out / str(args.max_image_size)
    report: dict[str, Any] = {
        "max_image_size": args.max_image_size,
        "num_threads": args.num_threads,
        "repeats": args.repeats,
        "pycolmap": pycolmap.__version__,
        "data": str(data),
        "ours_overrides": MAPPER_OVERRIDES,
        "scenes": {},
    }
    for scene in args.scenes:
        name = FOUNTAIN if scene.startswith("fountain") else SACRE_COEUR if scene == "sacre-coeur" else LUND_DOOR
        folder = data if scene == "split" else find_scene(name, data)  # split: synthetic, no data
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
    if any(style != "ours" for style in args.styles):
        report["foreign_summary"] = foreign_summary(report["scenes"])
        print(format_foreign_summary(report["foreign_summary"]))
    report["mapper_overrides"] = MAPPER_OVERRIDES
    path = args.out / f"bench_mapping_{args.max_image_size}{'_' + args.tag if args.tag else ''}.json"
    write_json_atomic(path, report)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
