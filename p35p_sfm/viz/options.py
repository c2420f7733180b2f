"""Settings of the rerun recordings (config section ``[rerun]``), importing no rerun: the config
loader and every step can name them without paying for rerun-sdk's import."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RerunConfig:
    """Settings of a rerun recording.

    Attributes:
        path: the ``.rrd`` file to write; None writes no file (only useful with ``spawn``).
        max_points: most 3D points logged per snapshot (a stable random subset beyond it).
        image_max_size: longest side, in pixels, of the image copies in the recording;
            0 keeps full resolution.
        points_interval: log the point cloud every this many registrations (and always
            after a global bundle adjustment and when a model is finished).
        spawn: also stream to a rerun viewer started on this machine (needs a display).
        application_id: the rerun application id.
    """

    path: Path | None = None
    max_points: int = 50_000
    image_max_size: int = 320
    points_interval: int = 1
    spawn: bool = False
    application_id: str = "p35p_sfm"

    def __post_init__(self) -> None:
        for name, low in (("max_points", 0), ("image_max_size", 0), ("points_interval", 1)):
            if getattr(self, name) < low:
                raise ValueError(f"{name} must be at least {low}, got {getattr(self, name)}")
