"""Shared fixtures: the public scenes of the datasets folder (see :mod:`p35p_sfm.testing.datasets`).

Each fixture skips the tests using it, saying where it looked, when its data is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from p35p_sfm.testing.datasets import FOUNTAIN, LUND_DOOR, data_root, find_scene

_HINT = "(set P35P_DATA to the datasets folder)"


def _scene(root: Path, name: str, require: tuple[str, ...]) -> Path:
    folder = find_scene(name, root, require=require)
    if folder is None:
        looked = " and ".join(str(root / name / entry) for entry in require)
        pytest.skip(f"{name} not found: looked for {looked} {_HINT}")
    return folder


@pytest.fixture(scope="session")
def dataset_root() -> Path:
    """The datasets folder (``$P35P_DATA`` or ``../shared/datasets``)."""
    root = data_root(Path(__file__).resolve().parents[1])
    if not root.is_dir():
        pytest.skip(f"datasets folder not found: looked for {root} {_HINT}")
    return root


@pytest.fixture(scope="session")
def fountain_dir(dataset_root: Path) -> Path:
    """fountain-P11: ``images/`` and its ground truth ``gt_dense_cameras/``."""
    return _scene(dataset_root, FOUNTAIN, ("images", "gt_dense_cameras"))


@pytest.fixture(scope="session")
def lund_door_dir(dataset_root: Path) -> Path:
    """lund-door: ``images/``."""
    return _scene(dataset_root, LUND_DOOR, ("images",))
