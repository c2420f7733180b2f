"""Reading and writing what a user sees: atomic outputs, COLMAP models, PNG pictures.

Every file or model directory is produced under a temporary sibling name and
renamed into place only once complete, so an interrupted run leaves the
previous output intact. Outputs that belong together (a model set and its
report) are renamed together, with Ctrl-C held back for those few renames.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .errors import PipelineError


class AtomicOutputs:
    """Temporary paths handed out by :func:`atomic_outputs`, renamed onto their targets together."""

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path, bool]] = []  # (temporary, target, is a directory)
        self._replaced: list[Path] = []  # old directories moved aside, deleted after the commit

    def path(self, target: Path, *, directory: bool = False) -> Path:
        """A new temporary path beside ``target`` (an empty directory if ``directory``)."""
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        if directory:
            tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
        else:
            # The suffix keeps the target's extension: some writers (Open3D) pick the format from it.
            fd, name = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}", dir=target.parent)
            os.close(fd)
            tmp = Path(name)
        self._pending.append((tmp, target, directory))
        # mkstemp/mkdtemp create private files; outputs get the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod((0o777 if directory else 0o666) & ~umask)
        return tmp

    def _commit(self) -> None:
        """Rename every temporary onto its target, in the order they were handed out."""
        while self._pending:
            tmp, target, directory = self._pending[0]
            if directory and target.exists():
                # Two renames: the old directory is only removed once the new one is in place.
                old = _old_name(target)
                shutil.rmtree(old, ignore_errors=True)
                target.rename(old)
                try:
                    tmp.rename(target)
                except BaseException:
                    old.rename(target)
                    raise
                self._replaced.append(old)
            else:
                os.replace(tmp, target)
            self._pending.pop(0)

    def _discard(self) -> None:
        for tmp, _, _ in self._pending:
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
        self._pending.clear()

    def _remove_replaced(self) -> None:
        for old in self._replaced:
            shutil.rmtree(old, ignore_errors=True)
        self._replaced.clear()


@contextlib.contextmanager
def atomic_outputs() -> Iterator[AtomicOutputs]:
    """Outputs that appear together: write each into ``outputs.path(target)``; on success all are
    renamed onto their targets at once (Ctrl-C and SIGTERM wait for the renames), on any exception all
    temporaries are removed and every target is left untouched."""
    outputs = AtomicOutputs()
    try:
        yield outputs
        with _stop_signals_deferred():
            outputs._commit()
    except BaseException:
        outputs._discard()
        raise
    finally:
        outputs._remove_replaced()


@contextlib.contextmanager
def atomic_path(target: Path, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it onto ``target``.

    For ``directory=True`` the temporary path is an empty directory and an
    existing ``target`` directory is replaced only after the new one is complete.
    On any exception the temporary is removed and ``target`` is left untouched.
    """
    with atomic_outputs() as outputs:
        yield outputs.path(target, directory=directory)


def recover_interrupted(target: Path) -> None:
    """Tidy up after a writer of ``target`` that was killed (SIGKILL, power loss) mid-write.

    Restores the previous ``target`` directory if the kill fell between the two renames of a
    directory swap, and removes the stale temporaries of ``target``. Only for outputs that
    one process writes at a time (another writer's temporaries look just the same).
    """
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return
    old = _old_name(target)
    if old.is_dir():
        if target.exists():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.rename(target)
    patterns = (f".{target.name}.*.tmp", f".{target.stem}.*.tmp{target.suffix}")
    for pattern in patterns:
        for stale in parent.glob(pattern):
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)


def _old_name(target: Path) -> Path:
    return target.with_name(f".{target.name}.old")


@contextlib.contextmanager
def _stop_signals_deferred() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) or SIGTERM back until the block is done, then deliver it.

    Python runs signal handlers in the main thread only, so replacing the handlers there is
    enough, whichever thread the signal arrives on. Elsewhere (other threads) a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    stop_signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in stop_signals}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            # None: a handler installed outside Python; the default is the nearest.
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        for sig in dict.fromkeys(received):
            signal.raise_signal(sig)


def json_text(data: Any) -> str:
    """``data`` as the indented JSON our reports use."""
    return json.dumps(data, indent=2, sort_keys=False) + "\n"


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    write_text_atomic(path, json_text(data))


def load_model(path: Path) -> pycolmap.Reconstruction:
    """A COLMAP model (binary or text) from ``path``, checked for obvious corruption.

    Raises PipelineError when ``path`` is not a model directory (naming its sub-models if it
    holds several, like ``sparse/``) or when the files cannot be read.
    """
    path = Path(path)
    if not path.is_dir():
        raise PipelineError(f"model directory not found: {path}")
    if not _has_cameras(path):
        submodels = sorted(p.name for p in path.iterdir() if _has_cameras(p))
        hint = f"; it holds the models {', '.join(submodels)}: pass one of them" if submodels else ""
        raise PipelineError(f"{path} is not a COLMAP model (no cameras.bin or cameras.txt){hint}")
    missing = _missing_model_files(path)
    if missing:
        raise PipelineError(f"incomplete COLMAP model in {path}: {' and '.join(missing)} missing")
    try:
        model = pycolmap.Reconstruction(path)
    except (ValueError, RuntimeError) as error:
        raise PipelineError(f"cannot read the COLMAP model in {path}: {error}") from None
    # A truncated binary file reads as zeros rather than failing, so check what was read.
    for camera in model.cameras.values():
        params = np.asarray(camera.params)
        sane = camera.width >= 1 and camera.height >= 1 and np.all(np.isfinite(params))
        if not (sane and camera.mean_focal_length() > 0):
            raise PipelineError(f"corrupt COLMAP model in {path}: camera {camera.camera_id} is {camera}")
    for image in model.images.values():
        if image.has_pose and not np.all(np.isfinite(image.cam_from_world().matrix())):
            raise PipelineError(f"corrupt COLMAP model in {path}: image {image.name!r} has a non-finite pose")
    return model


def _has_cameras(path: Path) -> bool:
    return (path / "cameras.bin").is_file() or (path / "cameras.txt").is_file()


def _missing_model_files(path: Path) -> list[str]:
    """The files a binary or text model in ``path`` lacks ([] when one of the two is complete).

    A model needs cameras, images and points3D in one format; rigs and frames (COLMAP ≥ 3.12)
    are optional, but one without the other does not read.
    """
    reports = []
    for ext in (".bin", ".txt"):
        if not (path / f"cameras{ext}").is_file():
            continue
        missing = [f"{name}{ext}" for name in ("images", "points3D") if not (path / f"{name}{ext}").is_file()]
        rig_files = [(path / f"{name}{ext}").is_file() for name in ("rigs", "frames")]
        if any(rig_files) and not all(rig_files):
            missing.append(f"{'frames' if rig_files[0] else 'rigs'}{ext}")
        if not missing:
            return []
        reports.append(missing)
    return reports[0] if reports else []


def write_png(path: Path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB picture as a PNG at ``path``, atomically.

    Encoded by pycolmap's ``Bitmap``, never by OpenCV or Python's zlib: pycolmap carries its own
    zlib and exports its symbols, so once pycolmap is imported before anything else has loaded
    the system zlib, the system zlib's internal calls bind to pycolmap's copy and any deflate
    through it (OpenCV's PNG writer, ``zlib.compress``) aborts the process. pycolmap's encoder
    only ever calls its own copy, whatever the import order.
    """
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"a PNG picture must be (H, W, 3) RGB, got shape {rgb.shape}")
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"a PNG picture needs a .png name, got {path}")
    with atomic_path(path) as tmp:  # the temporary keeps the suffix, from which Bitmap picks the format
        if not pycolmap.Bitmap.from_array(rgb).write(str(tmp)):
            raise PipelineError(f"cannot write the picture {path}")
    return path
