#!/usr/bin/env python
"""Fuzz the native P3.5P solver and LO-RANSAC estimator with random and adversarial input.

    scripts/fuzz_native.py                        # 10^6 solver problems, 2600 estimator calls
    scripts/fuzz_native.py --quick                # the CI version (seconds)
    scripts/fuzz_native.py --seed 3 --replay solver:41 [--problem 17]   # re-run one batch here

Inputs come in batches; batch ``i`` of a kind is generated from ``(seed, kind, i)`` alone
and belongs to family ``i mod (number of families)``, so every failure is reproducible
from the printed batch id. Batches run in a worker subprocess: a worker that dies
(segfault, abort) or stalls is counted as a crash / hang of the batch it was running,
and a new worker carries on with the next batch.

Solver batches go through ``solve_p35p_batch`` four times (filter on/off x half x/y);
problems with NaN/inf go one by one through ``solve_p35p`` and must raise ValueError.
The estimator is called through the native layer (``_core``) so that its raw rotation,
not pycolmap's re-normalised one, is checked (by ``p35p_sfm.testing.checks``, as in the
tests); a model whose inliers hold fewer than 4 distinct or only collinear world points
counts as degenerate. Prints JSON and a table;
exits 1 on any crash, hang, NaN/inf or otherwise invalid output, or unexpected exception.

Under AddressSanitizer + UBSan, with ``_core`` built with -DP35P_SANITIZE=ON and placed in
a copy of the package on PYTHONPATH (the interpreter itself is not instrumented):

    LD_PRELOAD="$(g++ -print-file-name=libasan.so) $(g++ -print-file-name=libubsan.so)" \
    ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 PYTHONPATH=/path/to/copy scripts/fuzz_native.py

A sanitizer report ends the worker and is counted (crash or worker_error) with its text.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import re
import selectors
import subprocess
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from p35p_sfm import _core
from p35p_sfm.geometry import RansacOptions, solve_p35p, solve_p35p_batch
from p35p_sfm.testing.checks import estimate_violations, rotation_defect
from p35p_sfm.testing.problems import make_minimal_problems, make_pose_focal_problem, random_rotations

KINDS = {"solver": 1, "estimator": 2}
SOLVER_CONFIGS = [(f, h) for f in (True, False) for h in ("x", "y")]
# Outcomes that fail the run; the rest of the counters are figures.
FAILURES = (
    "crash",
    "hang",
    "worker_error",
    "unexpected_exception",
    "accepted_nonfinite",
    "nan_output",
    "bad_rotation",
    "bad_focal",
    "bad_index",
    "filter_violation",
    "bad_shape",
    "inlier_violation",
    "degenerate_model",
)
NOT_APPLICABLE = {
    "solver": {"bad_shape", "inlier_violation", "degenerate_model"},
    "estimator": {"bad_index", "filter_violation"},
}
MAX_EXAMPLES = 3  # failure examples kept per batch and failure kind
PRINTED_EXAMPLES = 10


def log_uniform(rng: np.random.Generator, lo: float, hi: float, size=None) -> np.ndarray:
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size=size))


def similarity_to_world(rng: np.random.Generator, X_cam: np.ndarray) -> np.ndarray:
    """Random rotation and shift of camera-frame points (B, K, 3): same projections."""
    Q = random_rotations(rng, X_cam.shape[0])
    return np.einsum("bij,bkj->bki", Q, X_cam) + rng.uniform(-10, 10, size=(X_cam.shape[0], 1, 3))


def project(X_cam: np.ndarray, focal: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        return focal[:, None, None] * X_cam[..., :2] / X_cam[..., 2:3]


def extreme_values(rng: np.random.Generator, shape) -> np.ndarray:
    """Random signs and exponents over the whole double range, subnormals to ~DBL_MAX."""
    exponent = rng.uniform(-320, 308.25, size=shape)
    values = np.sign(rng.uniform(-1, 1, size=shape)) * 10.0**exponent
    return np.where(np.isfinite(values), values, 1e308)


def sprinkle_nonfinite(rng: np.random.Generator, a: np.ndarray, rows: np.ndarray) -> None:
    """Puts NaN / +inf / -inf into 1-3 random entries of each selected row of ``a``."""
    flat = a.reshape(a.shape[0], -1)
    for r in rows:
        where = rng.choice(flat.shape[1], size=rng.integers(1, min(3, flat.shape[1]) + 1), replace=False)
        flat[r, where] = rng.choice([np.nan, np.inf, -np.inf], size=len(where))


# --- minimal problems: (rng, n) -> points2D (n,4,2), points3D (n,4,3), true focal or None ----


def s_general(rng, n):
    p = make_minimal_problems(rng, n)
    return p.points2D, p.points3D, p.focal


def s_coplanar(rng, n):
    p = make_minimal_problems(rng, n, coplanar=True)
    return p.points2D, p.points3D, p.focal


def s_magnitudes(rng, n):
    """World scaled by 10^a, image (and focal) by 10^b, a, b in [-12, 12]."""
    p = make_minimal_problems(rng, n, coplanar=bool(rng.integers(2)))
    a = 10.0 ** rng.uniform(-12, 12, size=n)
    b = 10.0 ** rng.uniform(-12, 12, size=n)
    return p.points2D * b[:, None, None], p.points3D * a[:, None, None], p.focal * b


def s_far_offset(rng, n):
    """A small scene far from the world origin: cancellation when centring."""
    p = make_minimal_problems(rng, n)
    direction = rng.normal(size=(n, 1, 3))
    offset = direction / np.linalg.norm(direction, axis=2, keepdims=True) * 10.0 ** rng.uniform(0, 12, (n, 1, 1))
    return p.points2D, p.points3D * 10.0 ** rng.uniform(-6, 0, (n, 1, 1)) + offset, p.focal


def s_focal_extremes(rng, n):
    """Very wide (focal ~1e-3 px) to nearly orthographic (focal ~1e9 px) cameras."""
    lo = rng.random() < 0.5
    p = make_minimal_problems(rng, n, focal_range=(1e-3, 1e-1) if lo else (1e5, 1e9))
    return p.points2D, p.points3D, p.focal


def s_near_planar(rng, n):
    """Coplanar problems with the points pushed off the plane by 1e-14..1e-2 (relative)."""
    p = make_minimal_problems(rng, n, coplanar=True)
    X_cam = np.einsum("bij,bkj->bki", p.R, p.points3D) + p.t[:, None, :]
    X_cam += rng.normal(size=X_cam.shape) * 10.0 ** rng.uniform(-14, -2, (n, 1, 1))
    return project(X_cam, p.focal), similarity_to_world(rng, X_cam), p.focal


def s_near_collinear(rng, n):
    """Points on a line up to 1e-15..1e-1, imaged by a camera or with random image points."""
    centre = rng.uniform([-1, -1, 4], [1, 1, 8], size=(n, 1, 3))
    direction = rng.normal(size=(n, 1, 3))
    X_cam = centre + rng.uniform(-2, 2, size=(n, 4, 1)) * direction
    X_cam += rng.normal(size=X_cam.shape) * 10.0 ** rng.uniform(-15, -1, (n, 1, 1))
    focal = rng.uniform(200, 2000, size=n)
    x = project(X_cam, focal)
    random_image = rng.random(n) < 0.5
    x[random_image] = rng.uniform(-1000, 1000, size=(random_image.sum(), 4, 2))
    return x, similarity_to_world(rng, X_cam), focal


def s_repeated(rng, n):
    """One or two points repeated in the world, the image, or both (consistently)."""
    x, X, focal = s_general(rng, n)
    for k in range(n):
        i, j = rng.choice(4, size=2, replace=False)
        mode = rng.integers(3)
        if mode != 1:
            X[k, i] = X[k, j]
        if mode != 0:
            x[k, i] = x[k, j]
        if rng.random() < 0.3:
            X[k, (i + 1) % 4] = X[k, j]
    return x, X, None


def s_identical(rng, n):
    """All world points equal, all image points equal, both, zeros, or 3 of 4 equal."""
    x, X, _ = s_general(rng, n)
    for k in range(n):
        mode = rng.integers(5)
        if mode in (0, 2):
            X[k] = X[k, 0]
        if mode in (1, 2):
            x[k] = x[k, 0]
        if mode == 3:
            x[k] = 0.0
            X[k] = 0.0 if rng.random() < 0.5 else X[k]
        if mode == 4:
            X[k, 1:] = X[k, 1]
    return x, X, None


def s_behind(rng, n):
    """Every point behind the camera: the truth solves it, the filter must reject it."""
    X_cam = rng.uniform([-2, -2, -8], [2, 2, -4], size=(n, 4, 3))
    focal = rng.uniform(200, 2000, size=n)
    return project(X_cam, focal), similarity_to_world(rng, X_cam), focal


def s_mixed_depth(rng, n):
    X_cam = rng.uniform([-2, -2, -8], [2, 2, 8], size=(n, 4, 3))
    focal = rng.uniform(200, 2000, size=n)
    return project(X_cam, focal), similarity_to_world(rng, X_cam), focal


def s_random_box(rng, n):
    """Unrelated random points, each problem at its own magnitudes 1e-12..1e12."""
    x = rng.uniform(-1, 1, size=(n, 4, 2)) * 10.0 ** rng.uniform(-12, 12, (n, 1, 1))
    X = rng.uniform(-1, 1, size=(n, 4, 3)) * 10.0 ** rng.uniform(-12, 12, (n, 1, 1))
    X += rng.uniform(-1, 1, size=(n, 1, 3)) * 10.0 ** rng.uniform(-12, 12, (n, 1, 1))
    return x, X, None


def s_extreme(rng, n):
    return extreme_values(rng, (n, 4, 2)), extreme_values(rng, (n, 4, 3)), None


def s_lattice(rng, n):
    """Small integers: exact coincidences, symmetric and axis-aligned configurations."""
    return rng.integers(-3, 4, size=(n, 4, 2)).astype(float), rng.integers(-2, 3, size=(n, 4, 3)).astype(float), None


def s_nonfinite(rng, n):
    x, X, focal = s_general(rng, n)
    bad = np.flatnonzero(rng.random(n) < 0.3)
    sprinkle_nonfinite(rng, x, bad[: len(bad) // 2])
    sprinkle_nonfinite(rng, X, bad[len(bad) // 2 :])
    return x, X, focal


SOLVER_FAMILIES: list[tuple[str, Callable]] = [
    ("general", s_general),
    ("coplanar", s_coplanar),
    ("magnitudes", s_magnitudes),
    ("far-offset", s_far_offset),
    ("focal-extremes", s_focal_extremes),
    ("near-planar", s_near_planar),
    ("near-collinear", s_near_collinear),
    ("repeated", s_repeated),
    ("identical", s_identical),
    ("behind", s_behind),
    ("mixed-depth", s_mixed_depth),
    ("random-box", s_random_box),
    ("extreme", s_extreme),
    ("lattice", s_lattice),
    ("nonfinite", s_nonfinite),
]


# --- estimator calls: rng -> EstimatorCase ---------------------------------------------


@dataclass
class EstimatorCase:
    points2D: np.ndarray
    points3D: np.ndarray
    principal_point: tuple[float, float]
    max_error: float
    options: RansacOptions


def num_points(rng) -> int:
    return int(round(log_uniform(rng, 4, 500)))


def random_options(rng, focal_scale: float = 1000.0) -> RansacOptions:
    """Half the time usual options (so that models are found and checked), else valid options
    anywhere in their range; iterations capped so that garbage input stays affordable."""
    if rng.random() < 0.5:
        return RansacOptions(
            max_iterations=int(rng.integers(100, 2000)),
            seed=int(rng.integers(0, 2**63)),
            local_optimization=bool(rng.integers(2)),
            final_refinement=bool(rng.integers(2)),
        )
    max_iterations = 10000 if rng.random() < 0.03 else int(log_uniform(rng, 1, 3000))
    lo = 0.0 if rng.random() < 0.5 else focal_scale * log_uniform(rng, 1e-3, 2)
    hi = math.inf if rng.random() < 0.5 else lo + focal_scale * log_uniform(rng, 1e-3, 1e3)
    return RansacOptions(
        confidence=float(rng.choice([0.5, 0.99, 0.9999, 1 - 1e-12])),
        min_iterations=int(rng.integers(0, max_iterations + 1)) if rng.random() < 0.5 else 0,
        max_iterations=max_iterations,
        min_num_inliers=int(rng.integers(4, 21)),
        seed=int(rng.integers(0, 2**63)),
        filter_epsilon=float(log_uniform(rng, 1e-4, 1.0)),
        local_optimization=bool(rng.integers(2)),
        final_refinement=bool(rng.integers(2)),
        min_focal=float(lo),
        max_focal=float(hi),
        focal_prior=0.0 if rng.random() < 0.6 else float(focal_scale * log_uniform(rng, 1e-3, 1e3)),
        focal_prior_sigma=float(log_uniform(rng, 1e-3, 10)),
    )


def problem_case(rng, scene: str, n: int | None = None, outlier_ratio: float | None = None) -> EstimatorCase:
    outlier_ratio = float(rng.uniform(0, 0.9)) if outlier_ratio is None else outlier_ratio
    p = make_pose_focal_problem(
        rng,
        n or num_points(rng),
        outlier_ratio=outlier_ratio,
        noise_px=float(rng.uniform(0, 1.5)),
        scene=scene,
        plane_noise=float(10.0 ** rng.uniform(-9, -1)),
        fov_deg=(1.0, 170.0),
        tilt_deg=tuple(np.sort(rng.uniform(0, 80, size=2))),
    )
    max_error = float(log_uniform(rng, 0.05, 50)) if rng.random() < 0.5 else 4.0
    return EstimatorCase(p.points2D, p.points3D, p.principal_point, max_error, random_options(rng, p.focal))


def e_general(rng):
    return problem_case(rng, "general")


def e_planar(rng):
    return problem_case(rng, "planar")


def e_near_planar(rng):
    return problem_case(rng, "near-planar")


def e_magnitudes(rng):
    """World scaled by 10^a, pixels (threshold, focal bounds) by 10^b."""
    c = problem_case(rng, "general")
    a, b = 10.0 ** rng.uniform(-12, 12), 10.0 ** rng.uniform(-6, 6)
    o = c.options
    o = RansacOptions(
        **{**o.__dict__, "min_focal": o.min_focal * b, "max_focal": o.max_focal * b, "focal_prior": o.focal_prior * b}
    )
    pp = (c.principal_point[0] * b, c.principal_point[1] * b)
    return EstimatorCase(c.points2D * b, c.points3D * a, pp, c.max_error * b, o)


def e_minimal(rng):
    """4-7 clean matches: the smallest inputs accepted, down to min_num_inliers = 4."""
    n = int(rng.integers(4, 8))
    c = problem_case(rng, str(rng.choice(["general", "planar"])), n=n, outlier_ratio=0.0)
    c.options.min_num_inliers = int(rng.integers(4, n + 1))
    return c


def e_garbage(rng):
    n = num_points(rng)
    x = rng.uniform(-1, 1, size=(n, 2)) * 10.0 ** rng.uniform(-6, 6)
    X = rng.uniform(-1, 1, size=(n, 3)) * 10.0 ** rng.uniform(-12, 12)
    return EstimatorCase(x, X, (0.0, 0.0), float(log_uniform(rng, 0.05, 50)), random_options(rng))


def e_near_collinear(rng):
    """Points on a line up to 1e-15..1e-2 (relative; the estimator's threshold is 1e-5), seen
    by a real camera, far from or near the world origin."""
    c = problem_case(rng, "general")
    p = make_pose_focal_problem(rng, 2)
    n = len(c.points3D)
    X_cam = np.array([0.0, 0.0, 6.0]) + np.outer(rng.uniform(-1, 1, n), rng.normal(size=3))
    X_cam += rng.normal(size=X_cam.shape) * 10.0 ** rng.uniform(-15, -2)
    with np.errstate(all="ignore"):
        c.points2D = p.focal * X_cam[:, :2] / X_cam[:, 2:3] + p.principal_point
    c.points2D += rng.normal(size=c.points2D.shape) * rng.uniform(0, 1)
    c.points3D = (X_cam - p.t) @ p.R + rng.normal(size=3) * 10.0 ** rng.uniform(0, 8)
    c.principal_point = p.principal_point
    return c


def e_identical(rng):
    """1-3 distinct world points repeated over all matches (image points kept or repeated too)."""
    c = problem_case(rng, "general")
    pick = rng.integers(0, int(rng.integers(1, 4)), size=len(c.points3D))
    c.points3D = c.points3D[pick]
    if rng.random() < 0.5:
        c.points2D = c.points2D[pick]
    return c


def e_repeated(rng):
    """Most matches are exact copies of a few (consistent duplicates, as from repeated tracks)."""
    c = problem_case(rng, "general")
    n = len(c.points3D)
    source = rng.integers(0, max(4, n // 10), size=n)
    copy = rng.random(n) < 0.7
    c.points2D[copy] = c.points2D[source[copy]]
    c.points3D[copy] = c.points3D[source[copy]]
    return c


def e_behind(rng):
    """The scene mirrored through the camera centre: same projections, every point behind."""
    p = make_pose_focal_problem(rng, num_points(rng), noise_px=float(rng.uniform(0, 2)))
    behind = 2 * (-p.R.T @ p.t) - p.points3D
    return EstimatorCase(
        p.points2D, behind, p.principal_point, float(log_uniform(rng, 0.05, 50)), random_options(rng, p.focal)
    )


def e_extreme(rng):
    n = num_points(rng)
    return EstimatorCase(
        extreme_values(rng, (n, 2)),
        extreme_values(rng, (n, 3)),
        (0.0, 0.0),
        float(log_uniform(rng, 0.05, 50)),
        random_options(rng),
    )


def e_lattice(rng):
    n = num_points(rng)
    x = rng.integers(-5, 6, size=(n, 2)).astype(float)
    X = rng.integers(-2, 3, size=(n, 3)).astype(float)
    return EstimatorCase(x, X, (0.0, 0.0), float(log_uniform(rng, 0.05, 5)), random_options(rng, 5.0))


def e_nonfinite(rng):
    c = problem_case(rng, "general")
    target = c.points2D if rng.random() < 0.5 else c.points3D
    sprinkle_nonfinite(rng, target, rng.choice(len(target), size=int(rng.integers(1, 4))))
    return c


ESTIMATOR_FAMILIES: list[tuple[str, Callable]] = [
    ("general", e_general),
    ("planar", e_planar),
    ("near-planar", e_near_planar),
    ("magnitudes", e_magnitudes),
    ("minimal", e_minimal),
    ("garbage", e_garbage),
    ("near-collinear", e_near_collinear),
    ("identical", e_identical),
    ("repeated", e_repeated),
    ("behind", e_behind),
    ("extreme", e_extreme),
    ("lattice", e_lattice),
    ("nonfinite", e_nonfinite),
]
FAMILIES = {"solver": SOLVER_FAMILIES, "estimator": ESTIMATOR_FAMILIES}


@dataclass
class Plan:
    seed: int
    solver_batch: int  # problems per solver batch
    estimator_batch: int  # calls per estimator batch
    solver_batches: int
    estimator_batches: int


# --- checks -----------------------------------------------------------------------------


class BatchResult:
    """Counters and a few failure examples of one batch, each with the command that replays it."""

    def __init__(self, plan: Plan, kind: str, batch: int) -> None:
        families = FAMILIES[kind]
        self.kind, self.family, self.batch = kind, families[batch % len(families)][0], batch
        self.replay = (
            f"scripts/fuzz_native.py --seed {plan.seed} --solver-batch {plan.solver_batch} "
            f"--estimator-batch {plan.estimator_batch} --replay {kind}:{batch}"
        )
        self.counts: Counter = Counter()
        self.exceptions: Counter = Counter()
        self.examples: list[dict] = []

    def fail(self, what: str, problem: int | None = None, **detail) -> None:
        """Counts a failure; ``problem`` is the problem (solver) or call (estimator) in the batch."""
        self.counts[what] += 1
        if sum(e["failure"] == what for e in self.examples) < MAX_EXAMPLES:
            replay = self.replay if problem is None else f"{self.replay} --problem {problem}"
            self.examples.append({"failure": what, "family": self.family, "replay": replay, **detail})

    def exception(self, error: BaseException, expected: bool) -> None:
        message = re.sub(r"\b\d+\b", "N", str(error).splitlines()[0] if str(error) else "")[:70]
        self.exceptions[f"{'expected' if expected else 'UNEXPECTED'} {type(error).__name__}: {message}"] += 1

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "family": self.family,
            "batch": self.batch,
            "counts": dict(self.counts),
            "exceptions": dict(self.exceptions),
            "examples": self.examples,
        }


def check_solutions(res: BatchResult, out, x, X, truth, filtered: bool, config: str, problems: np.ndarray) -> None:
    """Validates one batch output; ``problems`` maps its problem indices to the generated batch."""
    m, n = len(out.focal), len(x)
    res.counts["solutions"] += m
    values = np.concatenate([out.R.reshape(m, 9), out.t, out.focal[:, None], out.residual[:, None]], axis=1)
    for k in np.flatnonzero(~np.all(np.isfinite(values), axis=1)):
        res.fail("nan_output", config=config, problem=int(problems[out.problem_index[k]]), row=values[k].tolist())
    finite = np.all(np.isfinite(values), axis=1)
    for k in np.flatnonzero(finite & ~(out.focal > 0)):
        res.fail("bad_focal", config=config, problem=int(problems[out.problem_index[k]]), focal=float(out.focal[k]))
    defect = rotation_defect(np.where(finite[:, None, None], out.R, np.eye(3)))
    for k in np.flatnonzero(defect > 1e-6):
        res.fail("bad_rotation", config=config, problem=int(problems[out.problem_index[k]]), defect=float(defect[k]))
    index = out.problem_index
    if m and (
        np.any(np.diff(index) < 0) or index.min() < 0 or index.max() >= n or np.bincount(index, minlength=n).max() > 10
    ):
        res.fail("bad_index", config=config)
        return
    if filtered:
        for k in np.flatnonzero(finite & ~(out.residual <= 0.01 * out.focal)):
            res.fail(
                "filter_violation",
                config=config,
                problem=int(problems[index[k]]),
                what="residual",
                residual=float(out.residual[k]),
                focal=float(out.focal[k]),
            )
        with np.errstate(all="ignore"):
            RX = np.einsum("mij,mkj->mki", out.R, X[index])
            depth = RX[..., 2] + out.t[:, None, 2]
            # Python's rounding differs from the native one: judge only clear negatives.
            scale = np.abs(RX).max(axis=(1, 2)) + np.abs(out.t).max(axis=1)
            behind = np.any(depth < -1e-9 * scale[:, None], axis=1)
        for k in np.flatnonzero(finite & behind):
            res.fail(
                "filter_violation",
                config=config,
                problem=int(problems[index[k]]),
                what="depth",
                depths=depth[k].tolist(),
            )
    elif truth is not None:
        with np.errstate(all="ignore"):
            hit = np.abs(out.focal / truth[index] - 1) < 1e-6
        res.counts["truth_found"] += len(np.unique(index[hit]))
        res.counts["truth_known"] += n


def run_solver_batch(res: BatchResult, rng: np.random.Generator, size: int, only: int | None) -> None:
    x, X, truth = dict(SOLVER_FAMILIES)[res.family](rng, size)
    problems = np.arange(size) if only is None else np.array([only])
    x, X = np.ascontiguousarray(x[problems]), np.ascontiguousarray(X[problems])
    truth = None if truth is None else truth[problems]
    res.counts["inputs"] += len(problems)
    finite = np.all(np.isfinite(x), axis=(1, 2)) & np.all(np.isfinite(X), axis=(1, 2))
    if not finite.all():
        # The batch API validates the whole batch: it must refuse it.
        try:
            solve_p35p_batch(x, X)
            res.fail("accepted_nonfinite", config="batch")
        except ValueError as error:
            res.exception(error, expected=True)
        except Exception as error:  # noqa: BLE001 - any other kind is what we count
            res.exception(error, expected=False)
            res.fail("unexpected_exception", config="batch", error=repr(error))
        for k in np.flatnonzero(~finite):
            for filt, half in SOLVER_CONFIGS:
                res.counts["solves"] += 1
                try:
                    solve_p35p(x[k], X[k], filter=filt, half=half)
                    res.fail("accepted_nonfinite", config=f"filter={filt} half={half}", problem=int(problems[k]))
                except ValueError as error:
                    res.exception(error, expected=True)
                except Exception as error:  # noqa: BLE001 - any other kind is what we count
                    res.exception(error, expected=False)
                    res.fail("unexpected_exception", problem=int(problems[k]), error=repr(error))
    keep = np.flatnonzero(finite)
    if not len(keep):
        return
    xs, Xs = np.ascontiguousarray(x[keep]), np.ascontiguousarray(X[keep])
    for filt, half in SOLVER_CONFIGS:
        config = f"filter={filt} half={half}"
        res.counts["solves"] += len(keep)
        try:
            out = solve_p35p_batch(xs, Xs, filter=filt, half=half)
        except Exception as error:  # noqa: BLE001 - finite (4,2)/(4,3) input must never raise
            res.exception(error, expected=False)
            res.fail("unexpected_exception", config=config, error=repr(error))
            continue
        check_solutions(res, out, xs, Xs, None if truth is None else truth[keep], filt, config, problems[keep])


def check_estimate(res: BatchResult, case: EstimatorCase, call: int, estimate) -> None:
    """Counts the violations of one native estimate (None: no model)."""
    if estimate is None:
        res.counts["no_model"] += 1
        return
    res.counts["estimates"] += 1
    for v in estimate_violations(
        estimate.R,
        estimate.t,
        estimate.focal,
        estimate.inlier_mask,
        estimate.num_inliers,
        points2D=case.points2D,
        points3D=case.points3D,
        principal_point=case.principal_point,
        max_error=case.max_error,
        options=case.options,
    ):
        res.fail(v.kind, problem=call, **v.detail)


def run_estimator_batch(res: BatchResult, rng: np.random.Generator, size: int, only: int | None) -> None:
    for call in range(size):
        case = dict(ESTIMATOR_FAMILIES)[res.family](rng)
        if only is not None and call != only:
            continue
        n = len(case.points2D)
        res.counts["inputs"] += 1
        res.counts["points"] += n
        finite = bool(np.all(np.isfinite(case.points2D)) and np.all(np.isfinite(case.points3D)))
        cx, cy = case.principal_point
        start = time.perf_counter()
        try:
            estimate = _core.estimate_pose_focal(
                np.ascontiguousarray(case.points2D),
                np.ascontiguousarray(case.points3D),
                cx,
                cy,
                case.options.to_native(case.max_error),
            )
        except ValueError as error:
            res.exception(error, expected=not finite)
            if finite:
                res.fail("unexpected_exception", problem=call, error=repr(error))
            continue
        except Exception as error:  # noqa: BLE001 - any other kind is what we count
            res.exception(error, expected=False)
            res.fail("unexpected_exception", problem=call, error=repr(error))
            continue
        finally:
            res.counts["max_ms"] = max(res.counts["max_ms"], round(1000 * (time.perf_counter() - start)))
        if not finite:
            res.fail("accepted_nonfinite", problem=call)
        check_estimate(res, case, call, estimate)


def run_batch(plan: Plan, kind: str, batch: int, only: int | None = None) -> BatchResult:
    res = BatchResult(plan, kind, batch)
    rng = np.random.default_rng([plan.seed, KINDS[kind], batch])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflow while generating extremes
        if kind == "solver":
            run_solver_batch(res, rng, plan.solver_batch, only)
        else:
            run_estimator_batch(res, rng, plan.estimator_batch, only)
    return res


# --- driver: workers in subprocesses ------------------------------------------------------


def all_tasks(plan: Plan) -> list[tuple[str, int]]:
    return [("solver", b) for b in range(plan.solver_batches)] + [
        ("estimator", b) for b in range(plan.estimator_batches)
    ]


def worker(plan: Plan, first_task: int) -> None:
    """Runs the plan's tasks from ``first_task`` on, reporting each on stdout."""
    faulthandler.enable()  # a segfault leaves a Python traceback on stderr
    for kind, batch in all_tasks(plan)[first_task:]:
        print(f"begin {kind} {batch}", flush=True)
        res = run_batch(plan, kind, batch)
        print(f"end {json.dumps(res.to_json())}", flush=True)


def drive(plan: Plan, args: argparse.Namespace) -> dict:
    """Runs every task in workers, restarting after the task a worker died or stalled on."""
    tasks = all_tasks(plan)
    results: list[dict] = []
    started = time.perf_counter()
    while len(results) < len(tasks):
        results_before = len(results)
        command = [
            sys.executable,
            os.path.abspath(__file__),
            "--worker",
            str(len(results)),
            "--seed",
            str(plan.seed),
            "--solver-batch",
            str(plan.solver_batch),
            "--estimator-batch",
            str(plan.estimator_batch),
            "--cases",
            str(plan.solver_batches * plan.solver_batch),
            "--estimator-calls",
            str(plan.estimator_batches * plan.estimator_batch),
        ]
        with tempfile.TemporaryFile() as stderr:
            proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=stderr, bufsize=0)
            current, hung, pending = None, False, b""
            with selectors.DefaultSelector() as selector:
                selector.register(proc.stdout, selectors.EVENT_READ)
                while True:
                    if not selector.select(timeout=args.batch_timeout):
                        hung = True
                        proc.kill()
                        break
                    # Unbuffered reads: a line must not wait in a buffer the selector cannot see.
                    chunk = os.read(proc.stdout.fileno(), 1 << 16)
                    if not chunk:
                        break
                    *lines, pending = (pending + chunk).split(b"\n")
                    for line in lines:
                        if line.startswith(b"begin "):
                            current = line.decode().split()[1:]
                        elif line.startswith(b"end "):
                            results.append(json.loads(line[4:]))
                            current = None
                            if not args.quiet and len(results) % 20 == 0:
                                print(
                                    f"  {len(results)}/{len(tasks)} batches, {time.perf_counter() - started:.0f} s",
                                    file=sys.stderr,
                                )
            proc.stdout.close()
            returncode = proc.wait()
            if current is None and returncode == 0 and not hung:
                continue
            stderr.seek(0)
            tail = stderr.read().decode(errors="replace")[-3000:]
        if current is None:
            if len(results) == results_before:
                raise RuntimeError(f"fuzz worker failed before running a batch (exit {returncode}):\n{tail}")
            continue
        kind, batch = current[0], int(current[1])
        # A signal (segfault, abort) is a crash; an exit code is a Python error or a sanitizer report.
        what = "hang" if hung else "crash" if returncode < 0 else "worker_error"
        res = BatchResult(plan, kind, batch)
        res.fail(what, returncode=returncode, stderr_tail=tail)
        results.append(res.to_json())
    return summarize(plan, results, time.perf_counter() - started)


def summarize(plan: Plan, results: list[dict], seconds: float) -> dict:
    table: dict[str, dict[str, Counter]] = {k: {name: Counter() for name, _ in FAMILIES[k]} for k in FAMILIES}
    exceptions: Counter = Counter()
    examples: list[dict] = []
    for r in results:
        counts = table[r["kind"]][r["family"]]
        max_ms = max(counts.get("max_ms", 0), r["counts"].pop("max_ms", 0))
        counts.update(r["counts"])
        if max_ms:
            counts["max_ms"] = max_ms
        exceptions.update(r["exceptions"])
        examples.extend(r["examples"])
    totals = {
        k: sum((Counter({c: v for c, v in fam.items() if c != "max_ms"}) for fam in table[k].values()), Counter())
        for k in table
    }
    for k in table:
        totals[k]["max_ms"] = max(fam.get("max_ms", 0) for fam in table[k].values())
    return {
        "seed": plan.seed,
        "seconds": round(seconds, 1),
        "plan": plan.__dict__,
        "totals": {k: dict(v) for k, v in totals.items()},
        "failures": {f: sum(totals[k][f] for k in totals) for f in FAILURES},
        "families": {k: {name: dict(c) for name, c in fams.items()} for k, fams in table.items()},
        "exceptions": dict(exceptions.most_common()),
        "examples": examples[:40],
    }


def print_report(summary: dict) -> None:
    columns = ["inputs", "solves", "solutions", "truth_found", "estimates", "no_model", "max_ms", *FAILURES]
    short = {
        "unexpected_exception": "unexp_exc",
        "accepted_nonfinite": "acc_nonfin",
        "filter_violation": "filter_viol",
        "inlier_violation": "inlier_viol",
        "truth_found": "truth%",
        "degenerate_model": "degen_model",
    }
    for kind, families in summary["families"].items():
        used = [
            c
            for c in columns
            if (any(c in fam for fam in families.values()) or c in FAILURES) and c not in NOT_APPLICABLE[kind]
        ]
        names = [short.get(c, c) for c in used]
        widths = [max(len(n) + 2, 9) for n in names]
        print(f"\n{kind}:")
        print(f"  {'family':<15}" + "".join(f"{n:>{w}}" for n, w in zip(names, widths)))
        for name, fam in [*families.items(), ("TOTAL", summary["totals"][kind])]:
            cells = []
            for c in used:
                if c == "truth_found":
                    cells.append(
                        f"{100 * fam['truth_found'] / fam['truth_known']:.3f}" if fam.get("truth_known") else "-"
                    )
                else:
                    cells.append(str(fam.get(c, 0)))
            print(f"  {name:<15}" + "".join(f"{v:>{w}}" for v, w in zip(cells, widths)))
    print("\nexceptions:")
    for what, count in summary["exceptions"].items():
        print(f"  {count:>9}  {what}")
    for e in summary["examples"][:PRINTED_EXAMPLES]:
        print(f"\nFAILURE {json.dumps(e)[:2000]}")
    if len(summary["examples"]) > PRINTED_EXAMPLES:
        print(f"\n... {len(summary['examples']) - PRINTED_EXAMPLES} more failure examples in the --json file")
    print(f"\nseed {summary['seed']}, {summary['seconds']} s; failures: {summary['failures']}")


def replay(plan: Plan, target: str, only: int | None) -> int:
    """Runs one batch (or one problem / call of it) in this process, printing its input on failure."""
    kind, batch = target.split(":")
    res = run_batch(plan, kind, int(batch), only)
    print(json.dumps(res.to_json(), indent=1))
    if only is not None:
        rng = np.random.default_rng([plan.seed, KINDS[kind], int(batch)])
        np.set_printoptions(precision=17, floatmode="unique", threshold=100000)
        if kind == "solver":
            x, X, _ = dict(SOLVER_FAMILIES)[res.family](rng, plan.solver_batch)
            print(f"points2D = np.array({x[only].tolist()!r})\npoints3D = np.array({X[only].tolist()!r})")
        else:
            for _ in range(only + 1):
                case = dict(ESTIMATOR_FAMILIES)[res.family](rng)
            print(case)
    return int(any(res.counts[f] for f in FAILURES))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="one batch per family, small batches (CI)")
    parser.add_argument("--cases", type=int, help="solver problems (default 10^6, quick 30000)")
    parser.add_argument("--estimator-calls", type=int, help="estimator calls (default 2600, quick 104)")
    parser.add_argument("--solver-batch", type=int, help="problems per solver batch")
    parser.add_argument("--estimator-batch", type=int, help="calls per estimator batch")
    parser.add_argument("--batch-timeout", type=float, help="seconds before a batch counts as hung (300, quick 60)")
    parser.add_argument("--replay", metavar="KIND:BATCH", help="run one batch in this process")
    parser.add_argument("--problem", type=int, help="with --replay: only this problem / call of the batch")
    parser.add_argument("--json", metavar="PATH", help="also write the summary here")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--worker", type=int, metavar="FIRST_TASK", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.batch_timeout = args.batch_timeout or (60.0 if args.quick else 300.0)

    solver_batch = args.solver_batch or 2000
    estimator_batch = args.estimator_batch or (8 if args.quick else 5)
    cases = args.cases or (solver_batch * len(SOLVER_FAMILIES) if args.quick else 10**6)
    calls = args.estimator_calls or estimator_batch * len(ESTIMATOR_FAMILIES) * (1 if args.quick else 40)
    plan = Plan(args.seed, solver_batch, estimator_batch, -(-cases // solver_batch), -(-calls // estimator_batch))
    if args.worker is not None:
        worker(plan, args.worker)
        return 0
    if args.replay:
        return replay(plan, args.replay, args.problem)
    summary = drive(plan, args)
    # JSON first: the table, failure examples and verdict end the output, where a log tail shows them.
    print("JSON " + json.dumps({k: v for k, v in summary.items() if k != "examples"}))
    print_report(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return int(any(summary["failures"].values()))


if __name__ == "__main__":
    sys.exit(main())
