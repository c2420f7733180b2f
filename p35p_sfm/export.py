"""Outputs of a finished reconstruction: the model set on disk, coloured PLY export and
cloud-to-cloud distances through Open3D.

Open3D is imported only when one of these functions runs, so the rest of the
tool works on a machine where it cannot load (it needs the Debian library
``libusb-1.0-0``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pycolmap

from .errors import PipelineError
from .io import atomic_path

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExportConfig:
    """Settings of the point-cloud export (config section `[export]`).

    Attributes:
        write_ply: write `points.ply` beside each model.
        remove_outliers: drop points far from their neighbours (Open3D's statistical
            outlier removal) before writing.
        nb_neighbors: neighbours considered per point by the outlier removal.
        std_ratio: a point is an outlier when its mean neighbour distance exceeds the
            average by this many standard deviations.
    """

    write_ply: bool = True
    remove_outliers: bool = False
    nb_neighbors: int = 20
    std_ratio: float = 2.0

    def __post_init__(self) -> None:
        if self.nb_neighbors < 1:
            raise ValueError(f"nb_neighbors must be at least 1, got {self.nb_neighbors}")
        if not self.std_ratio > 0:
            raise ValueError(f"std_ratio must be positive, got {self.std_ratio}")


def _open3d() -> ModuleType:
    """Import open3d, or raise a PipelineError that says how to fix the machine."""
    try:
        import open3d
    except ImportError as error:
        if "libusb" in str(error):
            raise PipelineError(
                f"open3d cannot load ({error}); install the Debian package libusb-1.0-0 "
                "(apt-get install -y libusb-1.0-0)"
            ) from error
        raise PipelineError(f"open3d is not available ({error}); pip install open3d") from error
    return open3d


def reconstruction_points(reconstruction: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """The model's 3D points as ``(xyz (N, 3) float64, rgb (N, 3) uint8)``, in point-id order."""
    ids = sorted(reconstruction.point3D_ids())
    xyz = np.array([reconstruction.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([reconstruction.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    return xyz, rgb


# A header-only PLY: Open3D refuses to write a cloud without points.
_EMPTY_PLY = (
    "ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
    "property double x\nproperty double y\nproperty double z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
)


def write_point_cloud(
    reconstruction: pycolmap.Reconstruction,
    path: Path,
    *,
    config: ExportConfig | None = None,
) -> Path:
    """Write the model's 3D points with their colours to a binary PLY file and return its path.

    With ``config.remove_outliers``, Open3D's statistical outlier removal runs
    first (see :class:`ExportConfig`). The file appears complete or not at all.
    """
    config = config or ExportConfig()
    o3d = _open3d()
    path = Path(path)
    xyz, rgb = reconstruction_points(reconstruction)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    if config.remove_outliers and len(xyz) > 0:
        cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=config.nb_neighbors, std_ratio=config.std_ratio)
    with atomic_path(path) as tmp:
        if len(cloud.points) == 0:
            tmp.write_text(_EMPTY_PLY)
        elif not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
            raise PipelineError(f"Open3D could not write {path}")
    return path


def read_points(path: Path) -> np.ndarray:
    """The points (N, 3) of a point-cloud file Open3D reads (PLY, PCD, XYZ, ...)."""
    o3d = _open3d()
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"no point cloud file {path}")
    cloud = o3d.io.read_point_cloud(str(path))
    return np.asarray(cloud.points, dtype=np.float64).reshape(-1, 3)


def point_cloud_distance(points_a: np.ndarray, points_b: np.ndarray) -> dict[str, float]:
    """Distances between two clouds in the same frame (e.g. a model aligned to a reference).

    For each point of one cloud, the distance to the nearest point of the other
    (Open3D's ``compute_point_cloud_distance``). With ``a`` the reconstruction and
    ``b`` the reference, the returned figures are:

    - ``accuracy_mean`` / ``accuracy_median``: a → b (how close the model is to the truth),
    - ``completeness_mean`` / ``completeness_median``: b → a (how much of the truth is covered),
    - ``chamfer``: ``(accuracy_mean + completeness_mean) / 2``.
    """
    o3d = _open3d()
    clouds = []
    for name, points in (("points_a", points_a), ("points_b", points_b)):
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {points.shape}")
        clouds.append(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    a_to_b = np.asarray(clouds[0].compute_point_cloud_distance(clouds[1]))
    b_to_a = np.asarray(clouds[1].compute_point_cloud_distance(clouds[0]))
    return {
        "accuracy_mean": float(a_to_b.mean()),
        "accuracy_median": float(np.median(a_to_b)),
        "completeness_mean": float(b_to_a.mean()),
        "completeness_median": float(np.median(b_to_a)),
        "chamfer": float((a_to_b.mean() + b_to_a.mean()) / 2.0),
    }


def write_model_set(models: Sequence[pycolmap.Reconstruction], directory: Path, export: ExportConfig) -> None:
    """``directory/<k>/``: model k (COLMAP binary) and, if ``export.write_ply``, its coloured points.ply."""
    for k, model in enumerate(models):
        model_dir = directory / str(k)
        model_dir.mkdir()
        model.write(model_dir)
        if export.write_ply:
            try:
                write_point_cloud(model, model_dir / "points.ply", config=export)
            except PipelineError as error:  # open3d unavailable: the model itself still counts
                logger.warning("no points.ply for model %d: %s", k, error)
