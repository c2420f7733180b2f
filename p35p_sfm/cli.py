"""The ``p35p-sfm`` command: reconstruct, register, evaluate, view, demo.

Exit codes: 0 success, 1 a problem with the input or settings (the message
says which), 130 interrupted (Ctrl-C), 143 stopped by SIGTERM. Outputs are
written atomically, so an interrupted run leaves earlier results intact.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Callable, Sequence

from tqdm import tqdm

from .config import Config, add_config_arguments, config_from_args
from .errors import run_cli
from .events import Event, ImageRegistered, ModelFinished
from .register import add_arguments as add_register_arguments

logger = logging.getLogger("p35p_sfm")


class RegistrationProgress:
    """Observer drawing one progress bar of registered images per model."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.bar: tqdm | None = None

    def __call__(self, event: Event) -> None:
        if isinstance(event, ImageRegistered):
            if self.bar is None:
                self.bar = tqdm(total=self.total, desc="registering", unit="image", leave=False)
            self.bar.update(1)
            self.bar.set_postfix(focal=f"{event.focal_length:.0f}", refresh=False)
        elif isinstance(event, ModelFinished) and self.bar is not None:
            self.bar.close()
            self.bar = None


def _feature_progress() -> Callable[[int, int], None]:
    bar: dict[str, tqdm] = {}

    def update(done: int, total: int) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, desc="features", unit="image", leave=False)
        bar["bar"].n = done
        bar["bar"].refresh()
        if done >= total:
            bar["bar"].close()

    return update


def _with_shortcuts(args: argparse.Namespace) -> Config:
    """The config from --config/--set, with the convenience flags as further overrides."""
    if getattr(args, "max_image_size", None) is not None:
        args.overrides.append(f"features.max_image_size={args.max_image_size}")
    if getattr(args, "rerun", None) is not None:
        args.overrides.append(f"rerun.path={args.rerun}")
    if getattr(args, "spawn", False):
        args.overrides.append("rerun.spawn=true")
    return config_from_args(args)


def _observers(config: Config, image_dir: Path | None, num_images: int) -> list:
    observers: list = [RegistrationProgress(num_images)]
    if config.rerun.path:
        from .viz.rerun_recorder import RerunRecorder

        observers.append(RerunRecorder(config.rerun, image_dir=image_dir))
    return observers


def _close(observers: list, error: BaseException | None = None) -> None:
    """Finish the observers; after an ``error`` (or Ctrl-C) a recorder discards its file, so
    that a failed or interrupted run does not replace the recording of an earlier one."""
    for observer in observers:
        if error is not None and hasattr(observer, "__exit__"):
            observer.__exit__(type(error), error, error.__traceback__)
            continue
        close = getattr(observer, "close", None)
        if close is not None:
            close()


def _reconstruct_command(args: argparse.Namespace) -> None:
    from .features import list_images
    from .reconstruct import format_summary, reconstruct

    config = _with_shortcuts(args)
    image_dir = Path(args.image_dir)
    database = Path(args.database or Path(args.output_dir) / "database.db")
    # The same candidate list feature extraction starts from: the bar's total.
    num_images = len(list_images(image_dir, database)) if image_dir.is_dir() else 0
    observers = _observers(config, image_dir, num_images)
    try:
        summary = reconstruct(
            args.image_dir, args.output_dir, config, database_path=args.database,
            observers=observers, progress=_feature_progress(),
        )
    except BaseException as error:
        _close(observers, error)
        raise
    _close(observers)
    print(format_summary(summary))


def _register_command(args: argparse.Namespace) -> None:
    from .register import expand_images, run

    config = _with_shortcuts(args)
    observers = _observers(config, None, len(expand_images(args.images)))
    try:
        run(args, config, observers)
    except BaseException as error:
        _close(observers, error)
        raise
    _close(observers)


def _demo_command(args: argparse.Namespace) -> None:
    from .evaluate import evaluate_model, load_model
    from .io import atomic_outputs, write_json_atomic
    from .reconstruct import format_summary, reconstruct
    from .synthetic import render_scene_images

    config = _with_shortcuts(args)
    out = Path(args.output_dir)
    image_dir = out / "images"
    with atomic_outputs() as outputs:
        truth = render_scene_images(outputs.path(image_dir, directory=True), num_images=args.num_images, seed=args.seed)
        truth.write(outputs.path(out / "ground_truth", directory=True))
    observers = _observers(config, image_dir, args.num_images)
    try:
        summary = reconstruct(image_dir, out, config, observers=observers, progress=_feature_progress())
    except BaseException as error:
        _close(observers, error)
        raise
    _close(observers)
    print(format_summary(summary))
    model = load_model(out / "sparse" / "0")
    evaluation = evaluate_model(model, truth)
    print("\nagainst the synthetic ground truth (model 0):")
    print(evaluation.format_table())
    write_json_atomic(out / "evaluation.json", evaluation.to_json())
    if evaluation.sim3 is not None:
        from .plots import plot_evaluation

        print(f"picture: {plot_evaluation(model, truth, evaluation.sim3, out / 'evaluation.png')}")


def _forward(module: str) -> Callable[[Sequence[str]], int]:
    def run(argv: Sequence[str]) -> int:
        import importlib

        return importlib.import_module(f".{module}", __package__).main(argv)

    return run


# Steps with a main() of their own: `p35p-sfm NAME ...` hands the rest of the line to it.
_FORWARDED = {
    "features": "features",
    "matching": "matching",
    "evaluate": "evaluate",
    "view": "viz.rerun_recorder",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="p35p-sfm", description="Structure from motion for photos of unknown focal length.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    rec = sub.add_parser("reconstruct", help="images → COLMAP models (P3.5P registration)")
    rec.add_argument("image_dir", type=Path, help="folder of images")
    rec.add_argument("output_dir", type=Path, help="output folder (database.db, sparse/<k>/, summary.json)")
    rec.add_argument("--database", type=Path, help="use this feature/match database instead of OUT/database.db")
    reg = sub.add_parser("register", help="place new photos of unknown focal into an existing model")
    add_register_arguments(reg)
    demo = sub.add_parser("demo", help="reconstruct a built-in synthetic scene and evaluate it")
    demo.add_argument("output_dir", type=Path, nargs="?", default=Path("demo-output"))
    demo.add_argument("--num-images", type=int, default=8)
    demo.add_argument("--seed", type=int, default=0)
    for p in (rec, reg, demo):
        p.add_argument("--max-image-size", type=int, help="shortcut for --set features.max_image_size=N")
        p.add_argument("--rerun", type=Path, metavar="FILE.rrd", help="write a rerun recording of the process")
        p.add_argument("--spawn", action="store_true", help="also open the rerun viewer (needs a display)")
        add_config_arguments(p)
    for name in _FORWARDED:
        sub.add_parser(name, help=f"see `p35p-sfm {name} --help`", add_help=False)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where a Ctrl-C would be, so that it stops a run the same clean way."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise _Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_sigterm = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        if argv and argv[0] in _FORWARDED:
            return _forward(_FORWARDED[argv[0]])(argv[1:])
        args = build_parser().parse_args(argv)
        command = {"reconstruct": _reconstruct_command, "register": _register_command, "demo": _demo_command}[
            args.command
        ]
        return run_cli(lambda: command(args))
    except KeyboardInterrupt as stop:
        print("\ninterrupted; outputs written so far are intact", file=sys.stderr)
        return 128 + signal.SIGTERM if isinstance(stop, _Terminated) else 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_sigterm if previous_sigterm is not None else signal.SIG_DFL)


if __name__ == "__main__":
    sys.exit(main())
