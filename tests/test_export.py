"""Point-cloud export and distances through Open3D."""

from __future__ import annotations

import builtins
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm import export
from p35p_sfm.errors import PipelineError
from p35p_sfm.export import ExportConfig, point_cloud_distance, read_points, write_point_cloud

o3d = pytest.importorskip("open3d")


def coloured_model(num_points: int = 200, seed: int = 0) -> pycolmap.Reconstruction:
    """A model of points on a unit sphere with random colours (no images needed)."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    xyz = rng.normal(size=(num_points, 3))
    xyz /= np.linalg.norm(xyz, axis=1, keepdims=True)
    for point, color in zip(xyz, rng.integers(0, 256, size=(num_points, 3), dtype=np.uint8)):
        rec.add_point3D(point, pycolmap.Track(), color)
    return rec


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    cloud = o3d.io.read_point_cloud(str(path))
    return np.asarray(cloud.points), np.round(np.asarray(cloud.colors) * 255).astype(np.uint8)


def test_ply_round_trip_with_colours(tmp_path: Path) -> None:
    rec = coloured_model()
    path = write_point_cloud(rec, tmp_path / "sparse" / "0" / "points.ply")
    assert path == tmp_path / "sparse" / "0" / "points.ply"
    assert list(path.parent.iterdir()) == [path]  # no temporary left behind
    xyz, rgb = read_ply(path)
    expected_xyz, expected_rgb = export.reconstruction_points(rec)
    np.testing.assert_allclose(xyz, expected_xyz)
    np.testing.assert_array_equal(rgb, expected_rgb)
    np.testing.assert_allclose(read_points(path), expected_xyz)


def test_outlier_removal_drops_injected_outliers(tmp_path: Path) -> None:
    rec = coloured_model(num_points=300)
    far = np.array([[30.0, 0, 0], [0, -40.0, 0], [0, 0, 50.0], [25.0, 25.0, 25.0]])
    for point in far:
        rec.add_point3D(point, pycolmap.Track(), np.array([255, 0, 0], np.uint8))
    kept, _ = read_ply(write_point_cloud(rec, tmp_path / "all.ply"))
    assert len(kept) == 304
    config = ExportConfig(remove_outliers=True)
    cleaned, _ = read_ply(write_point_cloud(rec, tmp_path / "clean.ply", config=config))
    assert 290 <= len(cleaned) <= 300
    assert np.linalg.norm(cleaned, axis=1).max() < 1.5


def test_empty_model_gives_a_readable_empty_ply(tmp_path: Path) -> None:
    path = write_point_cloud(pycolmap.Reconstruction(), tmp_path / "empty.ply")
    assert len(read_points(path)) == 0
    assert len(read_ply(path)[0]) == 0


def test_distances_of_shifted_and_partial_clouds() -> None:
    grid = np.stack(np.meshgrid(*[np.arange(10.0)] * 3), axis=-1).reshape(-1, 3)  # spacing 1
    shifted = point_cloud_distance(grid, grid + [0.1, 0.0, 0.0])
    for key in ("accuracy_mean", "accuracy_median", "completeness_mean", "completeness_median", "chamfer"):
        assert shifted[key] == pytest.approx(0.1)
    # Half the reference reconstructed, exactly: perfectly accurate, incomplete.
    half = grid[grid[:, 0] < 5]
    partial = point_cloud_distance(half, grid)
    assert partial["accuracy_mean"] == 0.0
    # Distance 0 for the reconstructed half, 1 to 5 for the other.
    assert partial["completeness_median"] == pytest.approx(0.5)
    assert partial["completeness_mean"] == pytest.approx((1 + 2 + 3 + 4 + 5) / 10)
    assert partial["chamfer"] == pytest.approx(partial["completeness_mean"] / 2)
    with pytest.raises(ValueError):
        point_cloud_distance(np.zeros((0, 3)), grid)


def test_missing_libusb_gives_a_clear_message(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "open3d")
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(PipelineError, match="libusb-1.0-0"):
        write_point_cloud(coloured_model(), Path("unused.ply"))


def test_import_does_not_load_open3d() -> None:
    code = "import sys, p35p_sfm.export; assert 'open3d' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])
