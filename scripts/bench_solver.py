#!/usr/bin/env python
"""Benchmark the P3.5P solver against PoseLib's P4Pf on the paper's synthetic problems.

Same problems for every solver, one run. Prints a table, writes JSON and a
PNG of the log10 relative focal error histograms (the paper's Fig. 2), then a
table of coplanar problems by the plane's tilt from head-on (issue #15).

    .venv/bin/python scripts/bench_solver.py [--runs 4000] [--out build/bench]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from p35p_sfm import P35PStatus, p35p_status, solve_p35p, solve_p35p_batch
from p35p_sfm.testing.problems import make_minimal_problems, make_tilted_plane_problems

TILT_BUCKETS = [(0, 1), (1, 2), (2, 5), (5, 10), (10, 20), (20, 40), (40, 60)]


def per_call_seconds(fn, problems, repeats: int) -> tuple[float, list]:
    """Best-of-``repeats`` mean seconds per call of ``fn`` over all problems, and its outputs."""
    best, outputs = np.inf, []
    for _ in range(repeats):
        start = time.perf_counter()
        outputs = [fn(x, X) for x, X in zip(problems.points2D, problems.points3D)]
        best = min(best, (time.perf_counter() - start) / len(problems.focal))
    return best, outputs


def log_delta(focals_per_problem: list, truth: np.ndarray) -> np.ndarray:
    """log10 of the best relative focal error per problem (+inf when no solution)."""
    out = np.full(len(truth), np.inf)
    for k, focals in enumerate(focals_per_problem):
        if len(focals):
            out[k] = np.log10(max(np.min(np.abs(np.asarray(focals) - truth[k]) / truth[k]), 1e-17))
    return out


def run(runs: int, repeats: int) -> dict:
    import poselib

    rows, histograms = [], {}
    for scene in ("general", "coplanar"):
        problems = make_minimal_problems(np.random.default_rng(2015), runs, coplanar=scene == "coplanar")
        # Native batch: one call for all problems.
        batch_time = np.inf
        for _ in range(repeats):
            start = time.perf_counter()
            batch = solve_p35p_batch(problems.points2D, problems.points3D)
            batch_time = min(batch_time, (time.perf_counter() - start) / runs)
        unfiltered = solve_p35p_batch(problems.points2D, problems.points3D, filter=False)
        ours_focals = [batch.focal[batch.problem_index == k] for k in range(runs)]

        py_time, py_out = per_call_seconds(lambda x, X: solve_p35p(x, X), problems, repeats)
        pl_time, pl_out = per_call_seconds(lambda x, X: poselib.p4pf(x, X, True), problems, repeats)
        pl_focals = [focals for _poses, focals in pl_out]

        ours = log_delta(ours_focals, problems.focal)
        theirs = log_delta(pl_focals, problems.focal)
        histograms[scene] = {"p35p": ours, "poselib.p4pf": theirs}
        assert len(py_out) == runs
        rows.append(
            {
                "scene": scene,
                "solver": "p35p (ours)",
                "native_us_per_solve": batch_time * 1e6,
                "python_us_per_call": py_time * 1e6,
                "success_1e-8": float(np.mean(ours < -8)),
                "success_1e-6": float(np.mean(ours < -6)),
                "mean_solutions_filtered": len(batch.focal) / runs,
                "mean_solutions_unfiltered": len(unfiltered.focal) / runs,
            }
        )
        rows.append(
            {
                "scene": scene,
                "solver": "poselib.p4pf (filter on)",
                "native_us_per_solve": None,
                "python_us_per_call": pl_time * 1e6,
                "success_1e-8": float(np.mean(theirs < -8)),
                "success_1e-6": float(np.mean(theirs < -6)),
                "mean_solutions_filtered": sum(len(f) for f in pl_focals) / runs,
                "mean_solutions_unfiltered": None,
            }
        )
    return {"rows": rows, "histograms": histograms}


def tilt_rows(runs: int) -> list[dict]:
    """Noise-free coplanar problems per tilt bucket: ours and PoseLib's P4Pf on the same problems."""
    import poselib

    rows = []
    for lo, hi in TILT_BUCKETS:
        problems = make_tilted_plane_problems(np.random.default_rng(15 + lo), runs, (lo, hi))
        batch = solve_p35p_batch(problems.points2D, problems.points3D)
        ours = log_delta([batch.focal[batch.problem_index == k] for k in range(runs)], problems.focal)
        # Filtered solutions whose focal is wrong yet whose 8th coordinate fits to a small share
        # of f: no filter that tolerates that much image noise can drop them.
        wrong = np.abs(np.log(batch.focal / problems.focal[batch.problem_index])) > 1e-4
        fit = batch.residual / batch.focal
        strict = solve_p35p_batch(problems.points2D, problems.points3D, epsilon=1e-3)
        unobservable = sum(
            p35p_status(x, X) == P35PStatus.focal_unobservable for x, X in zip(problems.points2D, problems.points3D)
        )
        pl_focals = [poselib.p4pf(x, X, True)[1] for x, X in zip(problems.points2D, problems.points3D)]
        theirs = log_delta(pl_focals, problems.focal)
        rows.append(
            {
                "tilt_deg": f"{lo}-{hi}",
                "success_1e-8": float(np.mean(ours < -8)),
                "success_1e-4": float(np.mean(ours < -4)),
                "mean_solutions_filtered": len(batch.focal) / runs,
                "mean_solutions_eps_1e-3": len(strict.focal) / runs,
                "wrong_fitting_1e-3": float(np.sum(wrong & (fit < 1e-3)) / runs),
                "wrong_fitting_1e-4": float(np.sum(wrong & (fit < 1e-4)) / runs),
                "unobservable": unobservable / runs,
                "poselib_success_1e-8": float(np.mean(theirs < -8)),
                "poselib_success_1e-4": float(np.mean(theirs < -4)),
                "poselib_mean_solutions": sum(len(f) for f in pl_focals) / runs,
            }
        )
    return rows


def print_table(rows: list[dict]) -> None:
    cols = list(rows[0])

    def fmt(v):
        return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    widths = [max(len(c), *(len(fmt(r[c])) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for r in rows:
        print("  ".join(fmt(r[c]).ljust(w) for c, w in zip(cols, widths)))


def plot(histograms: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    bins = np.linspace(-17, 1, 37)
    for ax, (scene, by_solver) in zip(axes, histograms.items()):
        for name, values in by_solver.items():
            shown = np.clip(np.where(np.isfinite(values), values, 1.0), -17, 1)
            ax.hist(shown, bins=bins, histtype="step", linewidth=1.5, label=name)
        ax.set_title(f"{scene} points (no solution counted at 0)")
        ax.set_xlabel("log10 relative focal error")
        ax.set_ylabel("runs")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats, best kept")
    parser.add_argument("--out", type=Path, default=Path("build/bench"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    result = run(args.runs, args.repeats)
    print_table(result["rows"])
    by_scene = {r["scene"]: r for r in result["rows"] if r["solver"].startswith("p35p")}
    pl = {r["scene"]: r for r in result["rows"] if r["solver"].startswith("poselib")}
    ratios = {s: by_scene[s]["python_us_per_call"] / pl[s]["python_us_per_call"] for s in by_scene}
    print("python per-call time ratio ours / poselib.p4pf:", {s: round(v, 3) for s, v in ratios.items()})
    plot(result["histograms"], args.out / "bench_solver_log_delta.png")
    tilts = tilt_rows(args.runs)
    print(f"coplanar problems by tilt from head-on, {args.runs} per bucket, noise-free:")
    print_table(tilts)
    report = {
        "date": date.today().isoformat(),
        "machine": platform.processor() or platform.machine(),
        "runs": args.runs,
        "rows": result["rows"],
        "python_time_ratio_vs_poselib": ratios,
        "tilt_rows": tilts,
    }
    (args.out / "bench_solver.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report))


if __name__ == "__main__":
    main()
