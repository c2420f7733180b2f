"""Atomic output: nothing a user sees is ever half-written.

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
from pathlib import Path
from typing import Any, Iterator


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
