#!/usr/bin/env python
"""Benchmark robust pose + focal estimation: ours against pycolmap's P4Pf path.

Every cell of the grid (N points × outlier ratio × pixel noise × scene) holds the
same problems for all three methods:
  ours                       p35p_sfm.estimate_pose_focal (LO-RANSAC + P3.5P)
  pycolmap                   pycolmap.estimate_absolute_pose, estimate_focal_length=True
  pycolmap-refined           pycolmap.estimate_and_refine_absolute_pose, same option
and, as the limit of what the data allow, an "oracle": pycolmap.refine_absolute_pose
(focal refined) started from the true camera on the true inliers.
Success: focal within 1 % and rotation within 0.5°. Prints a table, writes JSON
and a plot (success vs outlier ratio at N=100, σ=1 px).

    .venv/bin/python scripts/bench_ransac.py [--trials 20] [--quick] [--out build/bench]
        [--scenes S ...] [--sizes N ...] [--outliers R ...] [--noises σ ...] [--ours-set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from datetime import date
from pathlib import Path

import numpy as np
import pycolmap

from p35p_sfm import RansacOptions, estimate_pose_focal
from p35p_sfm.geometry import rotation_angle_deg
from p35p_sfm.testing.problems import PoseFocalProblem, make_pose_focal_problem

MAX_ERROR = 4.0  # pixels, the inlier threshold of every method
# name -> make_pose_focal_problem's scene arguments. near-planar: a relief of 1e-4 / 1e-3 of
# the extent, seen where it is; triangulated-planar: a plane seen exactly, its 3D points off by
# 1e-3 of the extent (a facade's triangulated structure), with planes tilted 15°–40° as in the
# other scenes or 0°–40° (nearer head-on: the focal is less determined, for everyone).
SCENES = {
    "general": dict(scene="general"),
    "planar": dict(scene="planar"),
    "near-planar-1e-4": dict(scene="near-planar", plane_noise=1e-4),
    "near-planar-1e-3": dict(scene="near-planar", plane_noise=1e-3),
    "triangulated-planar-1e-3": dict(scene="triangulated-planar", plane_noise=1e-3),
    "triangulated-planar-1e-3-tilt0": dict(scene="triangulated-planar", plane_noise=1e-3, tilt_deg=(0.0, 40.0)),
}


def run_ours(problem: PoseFocalProblem, seed: int, options: dict):
    start = time.perf_counter()
    est = estimate_pose_focal(
        problem.points2D,
        problem.points3D,
        problem.principal_point,
        max_error=MAX_ERROR,
        options=RansacOptions(seed=seed, **options),
    )
    elapsed = time.perf_counter() - start
    if est is None:
        return elapsed, None, None, None
    per_iteration = est.num_hypotheses / max(est.num_iterations, 1)
    return elapsed, est.cam_from_world.rotation.matrix(), est.focal_length, per_iteration


def run_pycolmap(problem: PoseFocalProblem, refine: bool, seed: int):
    width, height = 2 * problem.principal_point[0], 2 * problem.principal_point[1]
    camera = pycolmap.Camera.create_from_model_name(
        1, "SIMPLE_PINHOLE", 1.2 * max(width, height), int(width), int(height)
    )
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.estimate_focal_length = True
    options.ransac.max_error = MAX_ERROR
    options.ransac.random_seed = seed
    start = time.perf_counter()
    if refine:
        refinement = pycolmap.AbsolutePoseRefinementOptions()
        refinement.refine_focal_length = True
        result = pycolmap.estimate_and_refine_absolute_pose(
            problem.points2D, problem.points3D, camera, options, refinement
        )
    else:
        result = pycolmap.estimate_absolute_pose(problem.points2D, problem.points3D, camera, options)
    elapsed = time.perf_counter() - start
    if result is None:
        return elapsed, None, None, None
    return elapsed, result["cam_from_world"].rotation.matrix(), camera.mean_focal_length(), None


def run_oracle(problem: PoseFocalProblem, seed: int):
    width, height = 2 * problem.principal_point[0], 2 * problem.principal_point[1]
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", problem.focal, int(width), int(height))
    options = pycolmap.AbsolutePoseRefinementOptions()
    options.refine_focal_length = True
    start = time.perf_counter()
    result = pycolmap.refine_absolute_pose(
        pycolmap.Rigid3d(pycolmap.Rotation3d(problem.R), problem.t),
        problem.points2D,
        problem.points3D,
        problem.is_inlier,
        camera,
        options,
    )
    elapsed = time.perf_counter() - start
    if result is None:
        return elapsed, None, None, None
    return elapsed, result["cam_from_world"].rotation.matrix(), camera.mean_focal_length(), None


def run_cell(
    num_points: int, outliers: float, noise: float, scene: str, trials: int, seed: int, ours_options: dict
) -> list[dict]:
    rng = np.random.default_rng([seed, num_points, int(outliers * 100), int(noise * 10), list(SCENES).index(scene)])
    problems = [
        make_pose_focal_problem(rng, num_points, outlier_ratio=outliers, noise_px=noise, **SCENES[scene])
        for _ in range(trials)
    ]
    runs = {
        "ours": lambda p, s: run_ours(p, s, ours_options),
        "pycolmap": lambda p, s: run_pycolmap(p, False, s),
        "pycolmap-refined": lambda p, s: run_pycolmap(p, True, s),
        "oracle": run_oracle,
    }
    rows = []
    for method, run in runs.items():
        times, focal_err, rot_err, hyp, ok = [], [], [], [], []
        for k, problem in enumerate(problems):
            elapsed, R, focal, per_iteration = run(problem, seed + k)
            times.append(elapsed)
            if R is None:
                ok.append(False)
                continue
            fe = abs(focal - problem.focal) / problem.focal
            re = rotation_angle_deg(R, problem.R)
            focal_err.append(fe)
            rot_err.append(re)
            ok.append(fe < 0.01 and re < 0.5)
            if per_iteration is not None:
                hyp.append(per_iteration)
        rows.append(
            {
                "N": num_points,
                "outliers": outliers,
                "noise_px": noise,
                "scene": scene,
                "method": method,
                "success": float(np.mean(ok)),
                "median_focal_error": float(np.median(focal_err)) if focal_err else None,
                "median_rotation_error_deg": float(np.median(rot_err)) if rot_err else None,
                "median_time_ms": float(np.median(times) * 1e3),
                "hypotheses_per_iteration": float(np.mean(hyp)) if hyp else None,
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    header = (
        f"{'scene':<31}{'N':>5}{'out':>5}{'σ':>5}  {'method':<17}{'success':>8}"
        f"{'focal err':>10}{'rot err°':>9}{'ms':>8}{'hyp/it':>7}"
    )
    lines = [header]
    for r in rows:

        def f(v, spec):  # "-" for a missing value, in the column's width
            return format(v, spec) if v is not None else "-".rjust(int(spec.split(".")[0]))

        lines.append(
            f"{r['scene']:<31}{r['N']:>5}{r['outliers']:>5.1f}{r['noise_px']:>5.1f}  {r['method']:<17}"
            f"{r['success']:>8.1%}{f(r['median_focal_error'] and 100 * r['median_focal_error'], '9.3f')}%"
            f"{f(r['median_rotation_error_deg'], '9.3f')}{r['median_time_ms']:>8.3f}"
            f"{f(r['hypotheses_per_iteration'], '7.2f')}"
        )
    return "\n".join(lines)


def plot(rows: list[dict], scenes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes), figsize=(4 * len(scenes), 3.6), sharey=True, squeeze=False)
    axes = axes[0]
    for ax, scene in zip(axes, scenes):
        for method in dict.fromkeys(r["method"] for r in rows):
            if method == "oracle":
                continue
            pts = sorted(
                (r["outliers"], r["success"])
                for r in rows
                if r["scene"] == scene and r["method"] == method and r["N"] == 100 and r["noise_px"] == 1.0
            )
            if pts:
                ax.plot(*zip(*pts), marker="o", label=method)
        ax.set_title(f"{scene} (N=100, σ=1 px)")
        ax.set_xlabel("outlier ratio")
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("success (focal < 1 %, rotation < 0.5°)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def summarize(rows: list[dict]) -> dict:
    """The targets of the issue, checked on this run."""
    by_cell = {}
    for r in rows:
        by_cell.setdefault((r["scene"], r["N"], r["outliers"], r["noise_px"]), {})[r["method"]] = r
    worse_than_refined = [k for k, m in by_cell.items() if m["ours"]["success"] < m["pycolmap-refined"]["success"]]
    below_oracle = [m["oracle"]["success"] - m["ours"]["success"] for m in by_cell.values()]
    target_cells = [m["ours"]["success"] for (s, n, o, sig), m in by_cell.items() if n == 100 and o <= 0.5 and sig <= 1]
    ratio = [m["ours"]["median_time_ms"] / m["pycolmap-refined"]["median_time_ms"] for m in by_cell.values()]
    general_ratio = [
        m["ours"]["median_time_ms"] / m["pycolmap-refined"]["median_time_ms"]
        for (s, *_), m in by_cell.items()
        if s == "general"
    ]
    return {
        "cells": len(by_cell),
        "cells_where_ours_below_pycolmap_refined": [list(k) for k in worse_than_refined],
        "max_success_gap_ours_vs_oracle": float(max(below_oracle)),
        "min_success_ours_N100_outliers<=0.5_sigma<=1": min(target_cells) if target_cells else None,
        "median_time_ratio_ours_vs_refined_all_cells": float(np.median(ratio)),
        "median_time_ratio_ours_vs_refined_general_cells": float(np.median(general_ratio)) if general_ratio else None,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20, help="problems per cell")
    parser.add_argument("--quick", action="store_true", help="N=100 only, σ ∈ {0, 1}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("build/bench"))
    parser.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    parser.add_argument("--sizes", nargs="+", type=int, help="numbers of matches (default 50 100 1000)")
    parser.add_argument("--outliers", nargs="+", type=float, default=[0.0, 0.3, 0.5, 0.7])
    parser.add_argument("--noises", nargs="+", type=float, help="pixel noise σ (default 0 0.5 1 2)")
    parser.add_argument(
        "--ours-set", nargs="+", default=[], metavar="KEY=VALUE", help="RansacOptions of ours (A/B runs)"
    )
    args = parser.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    args.out.mkdir(parents=True, exist_ok=True)
    sizes, noises = ([100], [0.0, 1.0]) if args.quick else ([50, 100, 1000], [0.0, 0.5, 1.0, 2.0])
    sizes, noises = args.sizes or sizes, args.noises or noises
    ours_options = dict(item.split("=", 1) for item in args.ours_set)
    ours_options = {key: json.loads(value) for key, value in ours_options.items()}
    rows = []
    for scene, n, outliers, noise in itertools.product(args.scenes, sizes, args.outliers, noises):
        rows += run_cell(n, outliers, noise, scene, args.trials, args.seed, ours_options)
    print(format_table(rows))
    summary = summarize(rows)
    print(json.dumps(summary, indent=2))
    plot(rows, args.scenes, args.out / "bench_ransac_success.png")
    report = {
        "date": date.today().isoformat(),
        "trials_per_cell": args.trials,
        "ours_options": ours_options,
        "max_error_px": MAX_ERROR,
        "summary": summary,
        "rows": rows,
    }
    (args.out / "bench_ransac.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
