"""The ``p35p-sfm`` command: reconstruct, register, evaluate, view, demo, features, matching.

All argument parsing lives here (as COLMAP keeps its command lines in ``exe/``); the steps
are plain library functions. On a terminal, progress bars and log lines share stderr through
:class:`TqdmLogHandler`, so a log line never cuts through a bar; where stderr is not a terminal
(a log file, a pipe, CI) there are no bars, only a progress line now and then (:class:`Progress`).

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
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tqdm import tqdm

from .config import Config, load_config
from .errors import PipelineError
from .events import Event, ImageRegistered, ModelFinished

logger = logging.getLogger("p35p_sfm")


class TqdmLogHandler(logging.Handler):
    """Writes log records with ``tqdm.write``, which clears the open bars, prints the line and
    redraws them: plain stderr writes would land in the middle of a bar."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must never raise (logging.Handler's own rule)
            self.handleError(record)


def run_cli(body: Callable[[], None], log_handler: logging.Handler | None = None) -> int:
    """Run a command's ``body`` and return its exit code: 0, or 1 after printing a PipelineError.

    Logging goes to ``log_handler`` (default: stderr) at INFO level; COLMAP's own log is limited
    to errors, since our warnings already name each skipped file and its INFO stream would bury
    them.
    """
    import pycolmap

    handlers = [log_handler] if log_handler is not None else None
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s", handlers=handlers)
    pycolmap.logging.minloglevel = 2
    try:
        body()
    except PipelineError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` and repeatable ``--set section.key=value`` to ``parser``."""
    group = parser.add_argument_group("configuration")
    group.add_argument("--config", type=Path, metavar="FILE", help="TOML settings (see configs/default.toml)")
    group.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one setting, e.g. --set features.max_image_size=800 (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """The Config described by the arguments ``add_config_arguments`` added."""
    return load_config(args.config, args.overrides)


#: Where stderr is not a terminal: seconds between progress lines (at least), and a line when done.
PROGRESS_LINE_SECONDS = 15.0


def stderr_is_terminal() -> bool:
    """Whether stderr is a terminal (progress bars) rather than a log file, a pipe or CI."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


class Progress:
    """Progress of one step, in images: a tqdm bar on a terminal. Elsewhere an INFO line
    (``features: 40/120 images``) every :data:`PROGRESS_LINE_SECONDS` and one at the end, since a
    bar's carriage-return frames and the log lines would run together into one line in a file.

    Args:
        desc: the step, first on the bar or line.
        total: images the step expects.
    """

    def __init__(self, desc: str, total: int) -> None:
        self.desc = desc
        self.total = total
        self.done = 0
        self._note = ""
        self._bar = tqdm(total=total, desc=desc, unit="image", leave=False) if stderr_is_terminal() else None
        self._shown = 0  # ``done`` at the last line
        self._shown_at = time.monotonic()

    def set(self, done: int, **postfix: str) -> None:
        """``done`` images so far; ``postfix`` (e.g. ``focal="1200"``) is shown beside the count."""
        self.done = done
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(done - self._bar.n)
            return
        self._note = ", ".join(f"{key} {value}" for key, value in postfix.items())
        if time.monotonic() - self._shown_at >= PROGRESS_LINE_SECONDS:
            self._line()

    def close(self) -> None:
        """Remove the bar, or write the last line (unless nothing changed since the one before)."""
        if self._bar is not None:
            self._bar.close()
        elif self.done != self._shown:
            self._line()

    def _line(self) -> None:
        note = f" ({self._note})" if self._note else ""
        logger.info("%s: %d/%d images%s", self.desc, self.done, self.total, note)
        self._shown, self._shown_at = self.done, time.monotonic()


class RegistrationProgress:
    """Observer showing the registered images of each model as a :class:`Progress`."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.progress: Progress | None = None

    def __call__(self, event: Event) -> None:
        if isinstance(event, ImageRegistered):
            if self.progress is None:
                self.progress = Progress("registering", self.total)
            self.progress.set(self.progress.done + 1, focal=f"{event.focal_length:.0f}")
        elif isinstance(event, ModelFinished) and self.progress is not None:
            self.progress.close()
            self.progress = None


def _feature_progress() -> Callable[[int, int], None]:
    shown: dict[str, Progress] = {}

    def update(done: int, total: int) -> None:
        if "progress" not in shown:
            shown["progress"] = Progress("features", total)
        shown["progress"].set(done)
        if done >= total:
            shown["progress"].close()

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


def _parallel_config(args: argparse.Namespace) -> Config:
    """The config with the fan-out flags (--backend, --ray-address, --workers) as overrides."""
    for flag, key in (("backend", "backend"), ("ray_address", "address"), ("workers", "workers")):
        if getattr(args, flag, None) is not None:
            args.overrides.append(f"parallel.{key}={getattr(args, flag)}")
    return _with_shortcuts(args)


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
    from .pipeline import format_summary, reconstruct

    config = _parallel_config(args)
    image_dir = Path(args.image_dir)
    database = Path(args.database or Path(args.output_dir) / "database.db")
    # The same candidate list feature extraction starts from: the bar's total.
    num_images = len(list_images(image_dir, database)) if image_dir.is_dir() else 0
    observers = _observers(config, image_dir, num_images)
    try:
        summary = reconstruct(
            args.image_dir,
            args.output_dir,
            config,
            database_path=args.database,
            observers=observers,
            progress=_feature_progress(),
        )
    except BaseException as error:
        _close(observers, error)
        raise
    _close(observers)
    print(format_summary(summary))


def _register_command(args: argparse.Namespace) -> None:
    from .register import expand_images, register_into

    config = _with_shortcuts(args)
    observers = _observers(config, None, len(expand_images(args.images)))
    try:
        result = register_into(
            args.model_dir,
            args.images,
            args.output,
            database_path=args.database,
            model_image_dir=args.model_images,
            config=config.register,
            features=config.features,
            matching=config.matching,
            mapper=config.mapper,
            export=config.export,
            observers=observers,
        )
    except BaseException as error:
        _close(observers, error)
        raise
    _close(observers)
    print(result.format_table())
    print(f"output: {args.output}")


def _demo_command(args: argparse.Namespace) -> None:
    from .evaluate import evaluate_model
    from .io import atomic_outputs, load_model, write_json_atomic
    from .pipeline import format_summary, reconstruct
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


def _features_command(args: argparse.Namespace) -> None:
    from .parallel import extract_features_parallel

    config = _parallel_config(args)
    names = extract_features_parallel(
        args.image_dir, args.database, config.features, config.parallel, progress=_feature_progress()
    )
    print(f"{len(names)} images with features in {args.database}")


def _matching_command(args: argparse.Namespace) -> None:
    import pycolmap

    from .parallel import match_features_parallel

    config = _parallel_config(args)
    match_features_parallel(args.database, config.matching, config.parallel, args.image_dir)
    with pycolmap.Database.open(args.database) as db:
        print(f"{db.num_verified_image_pairs()} verified image pairs in {args.database}")


def _evaluate_command(args: argparse.Namespace) -> None:
    from .evaluate import evaluate_model, load_ground_truth, point_cloud_errors
    from .io import load_model, write_json_atomic

    model = load_model(args.model_dir)
    truth = load_ground_truth(args.ground_truth)
    evaluation = evaluate_model(model, truth)
    print(evaluation.format_table())
    report = evaluation.to_json()
    if args.reference_points is not None:
        from .export import read_points

        distances = point_cloud_errors(model, evaluation, read_points(args.reference_points))
        print("point cloud (ground-truth units): " + ", ".join(f"{k} {v:.4g}" for k, v in distances.items()))
        report["point_cloud"] = distances
    if args.picture is not None:
        if evaluation.sim3 is None:
            raise PipelineError("cannot draw the picture: fewer than 3 registered images to align")
        from .plots import plot_evaluation

        print(f"picture: {plot_evaluation(model, truth, evaluation.sim3, args.picture)}")
    if args.json is not None:
        write_json_atomic(args.json, report)


def _view_command(args: argparse.Namespace) -> None:
    from .io import load_model
    from .viz.options import RerunConfig
    from .viz.rerun_recorder import record_model

    reconstruction = load_model(args.model_dir)
    if args.images is not None:
        if not args.images.is_dir():
            raise PipelineError(f"image folder not found: {args.images}")
        names = [reconstruction.images[i].name for i in reconstruction.reg_image_ids()]
        missing = sorted(name for name in names if not (args.images / name).is_file())
        if missing:
            logger.warning(
                "%d of %d model images are not in %s (e.g. %s): their cameras are shown without a picture",
                len(missing),
                len(names),
                args.images,
                missing[0],
            )
    try:
        config = RerunConfig(max_points=args.max_points, image_max_size=args.image_max_size, spawn=args.spawn)
    except ValueError as error:
        raise PipelineError(f"invalid option: {error}") from None
    written = record_model(reconstruction, args.images, args.rrd, config)
    logger.info(
        "wrote %s (%d images, %d points)", written, reconstruction.num_reg_images(), reconstruction.num_points3D()
    )


def _mapper_command(args: argparse.Namespace) -> None:
    from .dropin import incremental_mapping, options_from_colmap_flags

    flags = {}
    tokens = list(args.mapper_flags)
    while tokens:
        flag = tokens.pop(0)
        if not flag.startswith("--Mapper.") or not tokens:
            raise PipelineError(f"expected --Mapper.KEY VALUE, got {flag!r}")
        flags[flag[len("--Mapper.") :]] = tokens.pop(0)
    try:
        options = options_from_colmap_flags(flags)
    except ValueError as error:
        raise PipelineError(str(error)) from None
    if args.image_list_path is not None:
        if not args.image_list_path.is_file():
            raise PipelineError(f"image list not found: {args.image_list_path}")
        options["image_names"] = [
            line.strip() for line in args.image_list_path.read_text().splitlines() if line.strip()
        ]
    config = config_from_args(args)
    try:
        models = incremental_mapping(
            args.database_path,
            args.image_path,
            args.output_path,
            options,
            input_path=args.input_path,
            config=config.mapper,
        )
    except ValueError as error:
        raise PipelineError(str(error)) from None
    if not models:
        raise PipelineError(f"no model could be built from {args.database_path}")
    for index, model in models.items():
        print(
            f"model {index}: {model.num_reg_images()} images, {model.num_points3D()} points -> {args.output_path / str(index)}"
        )


_COMMANDS: dict[str, Callable[[argparse.Namespace], None]] = {
    "reconstruct": _reconstruct_command,
    "mapper": _mapper_command,
    "register": _register_command,
    "demo": _demo_command,
    "evaluate": _evaluate_command,
    "view": _view_command,
    "features": _features_command,
    "matching": _matching_command,
}


def _add_mapper_arguments(mapper: argparse.ArgumentParser) -> None:
    """``colmap mapper``'s path flags; its ``--Mapper.KEY VALUE`` flags are read by the command."""
    mapper.add_argument("--database_path", type=Path, required=True, help="COLMAP database (any tool's; only read)")
    mapper.add_argument("--image_path", type=Path, required=True, help="the images (for point colours)")
    mapper.add_argument("--output_path", type=Path, required=True, help="models are written to OUTPUT_PATH/<k>/")
    mapper.add_argument("--input_path", type=Path, help="a model of this database to continue (only read)")
    mapper.add_argument("--image_list_path", type=Path, help="map only the images named in this file, one a line")
    add_config_arguments(mapper)


def _add_view_arguments(view: argparse.ArgumentParser) -> None:
    """The arguments of ``view``: a COLMAP model into a rerun recording."""
    from .viz.options import RerunConfig

    view.add_argument("model_dir", type=Path, help="COLMAP model (cameras/images/points3D)")
    view.add_argument("--rrd", type=Path, required=True, metavar="FILE.rrd", help="recording to write")
    view.add_argument("--images", type=Path, metavar="DIR", help="image directory (pictures in the recording)")
    view.add_argument(
        "--max-points",
        type=int,
        default=RerunConfig.max_points,
        metavar="N",
        help="3D points kept, a random subset beyond (default %(default)s)",
    )
    view.add_argument(
        "--image-max-size",
        type=int,
        default=RerunConfig.image_max_size,
        metavar="PX",
        help="longest side of the image copies, 0: full size (default %(default)s)",
    )
    view.add_argument("--spawn", action="store_true", help="also open a rerun viewer")


def build_parser() -> argparse.ArgumentParser:
    """The ``p35p-sfm`` argument parser, one sub-command per entry of ``_COMMANDS``."""
    parser = argparse.ArgumentParser(
        prog="p35p-sfm", description="Structure from motion for photos of unknown focal length."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    rec = sub.add_parser("reconstruct", help="images → COLMAP models (P3.5P registration)")
    rec.add_argument("image_dir", type=Path, help="folder of images")
    rec.add_argument("output_dir", type=Path, help="output folder (database.db, sparse/<k>/, summary.json)")
    rec.add_argument("--database", type=Path, help="use this feature/match database instead of OUT/database.db")

    _add_mapper_arguments(
        sub.add_parser(
            "mapper",
            help="map an existing COLMAP database, flags as `colmap mapper` spells them",
            description="colmap mapper's command line with our mapper: --Mapper.KEY VALUE as COLMAP spells it "
            "(docs/pycolmap-and-hloc.md lists what each does here); --set mapper.KEY=VALUE for our own settings.",
        )
    )

    reg = sub.add_parser("register", help="place new photos of unknown focal into an existing model")
    reg.add_argument("model_dir", type=Path, help="COLMAP model directory, binary or text (only read)")
    reg.add_argument("images", type=Path, nargs="+", help="new images (a folder stands for its files)")
    reg.add_argument(
        "--output", "-o", type=Path, required=True, help="output folder (sparse/0, register.json, database.db)"
    )
    reg.add_argument("--database", type=Path, help="the model's feature/match database (only read)")
    reg.add_argument(
        "--model-images", type=Path, metavar="DIR", help="the model's images, for features the database lacks"
    )

    demo = sub.add_parser("demo", help="reconstruct a built-in synthetic scene and evaluate it")
    demo.add_argument("output_dir", type=Path, nargs="?", default=Path("demo-output"))
    demo.add_argument("--num-images", type=int, default=8)
    demo.add_argument("--seed", type=int, default=0)
    for p in (rec, reg, demo):
        p.add_argument("--max-image-size", type=int, help="shortcut for --set features.max_image_size=N")
        p.add_argument("--rerun", type=Path, metavar="FILE.rrd", help="write a rerun recording of the process")
        p.add_argument("--spawn", action="store_true", help="also open the rerun viewer (needs a display)")
        add_config_arguments(p)

    ev = sub.add_parser("evaluate", help="evaluate a model against ground truth")
    ev.add_argument("model_dir", type=Path, help="COLMAP model directory (e.g. OUT/sparse/0)")
    ev.add_argument(
        "--ground-truth", type=Path, required=True, help="COLMAP model or Strecha gt_dense_cameras/ directory"
    )
    ev.add_argument(
        "--reference-points",
        type=Path,
        metavar="PLY",
        help="reference point cloud in the ground-truth frame: adds accuracy / completeness / Chamfer",
    )
    ev.add_argument("--picture", type=Path, metavar="PNG", help="draw camera centres and focal errors here")
    ev.add_argument("--json", type=Path, metavar="OUT", help="also write the evaluation as JSON")

    _add_view_arguments(sub.add_parser("view", help="turn a COLMAP model into a rerun recording"))

    feat = sub.add_parser("features", help="this step alone: images → SIFT features in a database")
    feat.add_argument("image_dir", type=Path, help="folder of images")
    feat.add_argument("database", type=Path, help="COLMAP database to create or extend")
    match = sub.add_parser("matching", help="this step alone: match and verify the pairs of a database")
    match.add_argument("database", type=Path, help="COLMAP database with features")
    match.add_argument(
        "--image-dir", type=Path, help="the images (their EXIF times help tell a video from a collection)"
    )
    for p in (feat, match):
        add_config_arguments(p)
    for p in (rec, feat, match):
        group = p.add_argument_group("fan-out (shortcuts for --set parallel.KEY=VALUE)")
        group.add_argument("--backend", choices=("local", "ray"), help="run features and matching here or as Ray tasks")
        group.add_argument(
            "--ray-address",
            metavar="ADDR",
            help='Ray cluster to join ("auto" or host:port); default: an embedded Ray on this machine',
        )
        group.add_argument("--workers", type=int, metavar="N", help="Ray tasks running at a time")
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
        parser = build_parser()
        # `mapper` takes COLMAP's open set of --Mapper.KEY VALUE flags; they are read by its command.
        args, extra = parser.parse_known_args(argv)
        if extra and args.command != "mapper":
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.mapper_flags = extra
        return run_cli(lambda: _COMMANDS[args.command](args), log_handler=TqdmLogHandler())
    except KeyboardInterrupt as stop:
        print("\ninterrupted; outputs written so far are intact", file=sys.stderr)
        return 128 + signal.SIGTERM if isinstance(stop, _Terminated) else 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_sigterm if previous_sigterm is not None else signal.SIG_DFL)


if __name__ == "__main__":
    sys.exit(main())
