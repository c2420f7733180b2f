#!/usr/bin/env python3
"""The drop-in's overhead: ``p35p_sfm.incremental_mapping`` against ``run_mapper`` on one database.

Both run our mapper with the same settings on the same database (a rendered synthetic scene
written as hloc writes one: OpenCV RootSIFT, mutual nearest neighbours, ``verify_matches``);
the drop-in adds the translation of pycolmap's options and writing ``OUT/<k>/`` as pycolmap
does. Stock ``pycolmap.incremental_mapping`` runs on the same database as the reference.
The three alternate, ``--rounds`` times; each figure is the median over the rounds. On a busy
machine the totals move by more than the overhead, so the drop-in's own steps (the options'
translation and the writing) are also timed alone, on run_mapper's models: ``own_steps_s``.

    scripts/bench_dropin.py [--images 40] [--rounds 5] [--out build/bench_dropin]

Prints a table and writes ``OUT/bench_dropin.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path

import pycolmap

from p35p_sfm import incremental_mapping
from p35p_sfm.dropin import mapper_config_from_options, write_models
from p35p_sfm.mapper import run_mapper
from p35p_sfm.synthetic import render_scene_images
from p35p_sfm.testing.foreign_database import hloc_style_database

OPTIONS = {"num_threads": 2, "extract_colors": False}


def _timed(run) -> tuple[float, int]:
    start = time.perf_counter()
    registered = run()
    return time.perf_counter() - start, registered


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("build/bench_dropin"))
    args = parser.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    scene = args.out / f"scene{args.images}"
    database = scene / "hloc.db"
    if not database.is_file():
        shutil.rmtree(scene, ignore_errors=True)
        render_scene_images(scene / "images", num_images=args.images, width=1024, height=768, num_points3D=600)
        hloc_style_database(database, scene / "images", max_keypoints=4000)
    config = mapper_config_from_options(OPTIONS).config
    runs = {
        "run_mapper": lambda: sum(m.num_reg_images() for m in run_mapper(database, None, config)),
        "dropin": lambda: sum(
            m.num_reg_images()
            for m in incremental_mapping(database, scene / "images", args.out / "dropin", OPTIONS).values()
        ),
        "stock": lambda: sum(
            m.num_reg_images()
            for m in pycolmap.incremental_mapping(database, scene / "images", args.out / "stock", OPTIONS).values()
        ),
    }
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    registered: dict[str, int] = {}
    for _ in range(args.rounds):
        for name, run in runs.items():
            elapsed, registered[name] = _timed(run)
            seconds[name].append(elapsed)
    median = {name: statistics.median(values) for name, values in seconds.items()}
    models = run_mapper(database, None, config)
    own = []
    for _ in range(args.rounds):
        start = time.perf_counter()
        mapper_config_from_options(OPTIONS)
        write_models(models, args.out / "own_steps")
        own.append(time.perf_counter() - start)
    own_steps = statistics.median(own)
    report = {
        "images": args.images,
        "rounds": args.rounds,
        "seconds": seconds,
        "median_s": median,
        "registered": registered,
        "dropin_over_run_mapper": median["dropin"] / median["run_mapper"],
        "stock_over_run_mapper": median["stock"] / median["run_mapper"],
        "own_steps_s": own_steps,
        "own_steps_over_run_mapper": own_steps / median["run_mapper"],
    }
    print(f"{'mapper':<12} {'median s':>9} {'registered':>11} {'/ run_mapper':>13}")
    for name in runs:
        print(f"{name:<12} {median[name]:9.2f} {registered[name]:>11} {median[name] / median['run_mapper']:13.3f}")
    print(f"the drop-in's own steps: {own_steps:.3f} s = {100 * own_steps / median['run_mapper']:.2f} % of run_mapper")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_dropin.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
