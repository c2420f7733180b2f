"""Bulk reads of a model's observations.

pycolmap 4.2.1 has no array accessor for an image's 2D points; reading them one index at a
time costs ~5 µs each (11 000 points: 54 ms an image). ``Image.get_observation_points2D`` and
``get_observation_point2D_idxs`` return just the observed ones, in the same order, in a few
hundred microseconds: everything here but :func:`points2D_xy` (all of them) reads through those.
The package reads 2D and 3D point positions through this module.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pycolmap


def _point3D_ids(points: list[pycolmap.Point2D]) -> np.ndarray:
    return np.array([p.point3D_id for p in points], dtype=np.uint64)


def _xy(points: list[pycolmap.Point2D]) -> np.ndarray:
    return np.array([p.xy for p in points], dtype=np.float64).reshape(-1, 2)


def points2D_xy(image: pycolmap.Image) -> np.ndarray:
    """(N, 2) positions (pixels) of all the image's 2D points, by index (one at a time: slow)."""
    return _xy(image.points2D)


def points3D_xyz(rec: pycolmap.Reconstruction, point3D_ids: np.ndarray) -> np.ndarray:
    """(N, 3) positions of the given 3D points of ``rec``."""
    points3D = rec.points3D
    return np.array([points3D[int(i)].xyz for i in point3D_ids], dtype=np.float64).reshape(-1, 3)


def observed_point3D_ids(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray]:
    """``(point2D_idxs, point3D_ids)`` of the image's 2D points that have a 3D point."""
    idxs = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
    return idxs, _point3D_ids(image.get_observation_points2D())


def observed_xy(image: pycolmap.Image) -> np.ndarray:
    """(N, 2) positions (pixels) of the image's 2D points that have a 3D point."""
    return _xy(image.get_observation_points2D())


def observations(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(point2D_idxs, point3D_ids, xy)`` of the image's 2D points that have a 3D point (reading
    ``xy`` costs as much again as the ids: :func:`observed_point3D_ids` where it is not needed)."""
    idxs = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
    points = image.get_observation_points2D()
    return idxs, _point3D_ids(points), _xy(points)


def point3D_id_lookup(image: pycolmap.Image) -> np.ndarray:
    """point3D_id of each 2D point of ``image`` by index (``INVALID_POINT3D_ID`` where none)."""
    lookup = np.full(image.num_points2D(), pycolmap.INVALID_POINT3D_ID, dtype=np.uint64)
    idxs, point3D_ids = observed_point3D_ids(image)
    lookup[idxs] = point3D_ids
    return lookup


def reprojection_errors(
    rec: pycolmap.Reconstruction, image_id: int, xyz_of: Mapping[int, np.ndarray] | None = None
) -> np.ndarray:
    """(N, 2) projection minus observation (pixels) of each observation of a registered image.

    ``xyz_of``: point positions by id, when the caller reads many images (one pass over the
    points, :func:`point_positions`); else each point is read from ``rec``.
    """
    image = rec.images[image_id]
    _, point3D_ids, xy = observations(image)
    if xyz_of is None:
        xyz = points3D_xyz(rec, point3D_ids)
    else:
        xyz = np.array([xyz_of[int(i)] for i in point3D_ids]).reshape(-1, 3)
    pose = image.cam_from_world()
    projected = image.camera.img_from_cam(xyz @ pose.rotation.matrix().T + pose.translation)
    return np.asarray(projected).reshape(-1, 2) - xy


def point_positions(rec: pycolmap.Reconstruction) -> dict[int, np.ndarray]:
    """Every 3D point's position by id, in one pass."""
    return {point3D_id: point.xyz for point3D_id, point in rec.points3D.items()}
