"""Viewers of the reconstruction: rerun recordings of the incremental process and of models.

Re-exported lazily, so that ``python -m p35p_sfm.viz.rerun_recorder`` does not import
the module twice and importing the package does not import rerun.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["RerunConfig", "RerunRecorder", "record_model"]


_MODULES = {"RerunConfig": ".options", "RerunRecorder": ".rerun_recorder", "record_model": ".rerun_recorder"}


def __getattr__(name: str) -> Any:
    if name in _MODULES:
        return getattr(importlib.import_module(_MODULES[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
