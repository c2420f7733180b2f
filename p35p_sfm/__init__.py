"""p35p_sfm: structure from motion for photos of unknown focal length.

The heart is Wu's P3.5P minimal solver (CVPR 2015) in a native core, with a
LO-RANSAC pose + focal estimator around it; the pipeline builds on pycolmap.

The public API is re-exported here lazily, so that importing one pipeline
module does not import every other one (nor the native core).
"""

from __future__ import annotations

import importlib

# Before anything can import pycolmap: pycolmap exports its own copy of zlib's symbols, and a
# system zlib loaded after it binds its internal calls to that copy, so that the first deflate
# (an OpenCV PNG, zlib.compress) aborts the process. Loaded first, the system zlib binds to
# itself. When the user imported pycolmap before us this is too late; our own outputs then
# still work because they never deflate through the system zlib (see io.write_png).
import zlib  # noqa: F401
from typing import Any

__version__ = "0.1.0"

# Public name -> the module defining it.
_EXPORTS = {
    name: ".geometry"
    for name in (
        "P35PBatchSolutions",
        "P35PSolution",
        "P35PStatus",
        "PoseFocalEstimate",
        "RansacOptions",
        "camera_from_estimate",
        "estimate_pose_focal",
        "focal_bounds_from_field_of_view",
        "solve_p35p",
        "solve_p35p_batch",
        "p35p_status",
    )
}
_EXPORTS.update(
    {
        "incremental_mapping": ".dropin",
        "register_images": ".register",
        "run_mapper": ".mapper",
        "reconstruct": ".pipeline",
    }
)

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
