"""Random pose + focal problems with known truth, for tests, benchmarks and fuzzing.

Minimal problems follow the paper's Sec. 5.2: points uniform in the camera-frame
box [-2,2]×[-2,2]×[4,8] (coplanar: one common depth, then a random rotation
about the centroid), focal uniform in [200, 2000], then a random similarity to
the world frame. Robust problems fill a 1920×1080-like image with N matches,
Gaussian pixel noise and a share of outliers, for general, planar and
near-planar scenes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Scene = Literal["general", "planar", "near-planar", "triangulated-planar"]


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) rotations, uniform on SO(3) (normalised Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


@dataclass
class MinimalProblems:
    """N minimal problems (4 points each) with their true cameras (principal point 0)."""

    points2D: np.ndarray  # (N, 4, 2)
    points3D: np.ndarray  # (N, 4, 3) world frame
    R: np.ndarray  # (N, 3, 3) cam_from_world
    t: np.ndarray  # (N, 3)
    focal: np.ndarray  # (N,)


def _to_world(rng: np.random.Generator, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply a random similarity to camera-frame points (N, K, 3); return world points and cam_from_world."""
    n = X_cam.shape[0]
    Q = random_rotations(rng, n)
    scale = np.exp(rng.uniform(np.log(0.1), np.log(10.0), size=n))
    shift = rng.uniform(-10, 10, size=(n, 3))
    X_world = scale[:, None, None] * np.einsum("nij,nkj->nki", Q, X_cam) + shift[:, None, :]
    # X_world = s Q X_cam + T  =>  s X_cam = Qᵀ X_world - Qᵀ T (same projections).
    R = np.transpose(Q, (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, shift)
    return X_world, R, t


def make_minimal_problems(
    rng: np.random.Generator,
    n: int,
    *,
    coplanar: bool = False,
    focal_range: tuple[float, float] = (200.0, 2000.0),
) -> MinimalProblems:
    """The paper's synthetic minimal problems, noise-free."""
    X_cam = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n, 4, 3))
    if coplanar:
        X_cam[:, :, 2] = rng.uniform(4, 8, size=(n, 1))
        centroid = X_cam.mean(axis=1, keepdims=True)
        X_cam = np.einsum("nij,nkj->nki", random_rotations(rng, n), X_cam - centroid) + centroid
    focal = rng.uniform(*focal_range, size=n)
    points2D = focal[:, None, None] * X_cam[:, :, :2] / X_cam[:, :, 2:3]
    X_world, R, t = _to_world(rng, X_cam)
    return MinimalProblems(points2D, X_world, R, t, focal)


def make_tilted_plane_problems(
    rng: np.random.Generator,
    n: int,
    tilt_deg: tuple[float, float],
    *,
    focal_range: tuple[float, float] = (200.0, 2000.0),
) -> MinimalProblems:
    """Noise-free minimal problems on a plane whose tilt is uniform in ``tilt_deg``.

    The tilt is the angle between the plane's normal and the camera's optical axis (0: the
    plane seen head-on, where the focal is not observable). As Sec. 5.2 of the paper: points
    uniform in [-2,2]×[-2,2] at a common depth in [4, 8], then the plane turned about its
    centroid by the tilt, about a random axis perpendicular to the optical axis.
    """
    lo, hi = tilt_deg
    if not 0.0 <= lo <= hi < 90.0:
        raise ValueError(f"tilt_deg must satisfy 0 <= low <= high < 90, got {tilt_deg}")
    X_cam = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n, 4, 3))
    X_cam[:, :, 2] = X_cam[:, :1, 2]
    centroid = X_cam.mean(axis=1, keepdims=True)
    tilt = np.radians(rng.uniform(lo, hi, size=n))
    azimuth = rng.uniform(0, 2 * np.pi, size=n)
    axis = np.stack([np.cos(azimuth), np.sin(azimuth), np.zeros(n)], axis=1)
    # Rodrigues' formula for the rotation by `tilt` about `axis`.
    K = np.zeros((n, 3, 3))
    K[:, 0, 2], K[:, 1, 2] = axis[:, 1], -axis[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -axis[:, 1], axis[:, 0]
    turn = np.eye(3) + np.sin(tilt)[:, None, None] * K + (1 - np.cos(tilt))[:, None, None] * (K @ K)
    X_cam = np.einsum("nij,nkj->nki", turn, X_cam - centroid) + centroid
    focal = rng.uniform(*focal_range, size=n)
    points2D = focal[:, None, None] * X_cam[:, :, :2] / X_cam[:, :, 2:3]
    X_world, R, t = _to_world(rng, X_cam)
    return MinimalProblems(points2D, X_world, R, t, focal)


@dataclass
class PoseFocalProblem:
    """Many 2D-3D matches of one camera, with noise and outliers, and the truth."""

    points2D: np.ndarray  # (N, 2) pixels
    points3D: np.ndarray  # (N, 3)
    principal_point: tuple[float, float]
    R: np.ndarray  # true cam_from_world
    t: np.ndarray
    focal: float
    is_inlier: np.ndarray  # (N,) bool, the matches that are not outliers


def make_pose_focal_problem(
    rng: np.random.Generator,
    num_points: int,
    *,
    outlier_ratio: float = 0.0,
    noise_px: float = 0.0,
    scene: Scene = "general",
    plane_noise: float = 1e-3,
    width: int = 1920,
    height: int = 1080,
    fov_deg: tuple[float, float] = (30.0, 90.0),
    tilt_deg: tuple[float, float] = (15.0, 40.0),
) -> PoseFocalProblem:
    """A camera with a horizontal field of view in ``fov_deg`` seeing ``num_points`` matches.

    ``general``: depths 4–8 in a box filling the image. ``planar``: points on one
    plane at depth ~6 whose normal is tilted from the optical axis by an angle in
    ``tilt_deg`` (a plane seen head-on does not determine the focal length at all:
    its image only fixes focal/distance). ``near-planar``: the same plane with 3D
    noise of ``plane_noise`` times the scene extent, the points seen where they are
    (a relief on the plane). ``triangulated-planar``: the points seen on the plane,
    their 3D coordinates off by that noise (a facade's triangulated structure: the
    3D error is not in the image).
    """
    fov = np.radians(rng.uniform(*fov_deg))
    focal = 0.5 * width / np.tan(fov / 2)
    cx, cy = width / 2.0, height / 2.0
    # Pixels spread over the image, then back-projected to a depth.
    u = rng.uniform(0, width, size=num_points)
    v = rng.uniform(0, height, size=num_points)
    rays = np.stack([(u - cx) / focal, (v - cy) / focal, np.ones(num_points)], axis=1)
    if scene == "general":
        depth = rng.uniform(4, 8, size=num_points)
    else:
        # Plane n·X = d with normal tilted from the optical axis.
        tilt = np.radians(rng.uniform(*tilt_deg))
        azimuth = rng.uniform(0, 2 * np.pi)
        normal = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        depth = 6.0 / (rays @ normal)
    X_cam = rays * depth[:, None]
    structure_error = np.zeros_like(X_cam)
    if scene in ("near-planar", "triangulated-planar"):
        extent = np.linalg.norm(X_cam.max(axis=0) - X_cam.min(axis=0))
        structure_error = rng.normal(scale=plane_noise * extent, size=X_cam.shape)
    if scene == "near-planar":
        X_cam = X_cam + structure_error
    points2D = focal * X_cam[:, :2] / X_cam[:, 2:3] + [cx, cy]
    if scene == "triangulated-planar":
        X_cam = X_cam + structure_error
    points2D = points2D + rng.normal(scale=noise_px, size=points2D.shape)
    is_inlier = np.ones(num_points, dtype=bool)
    num_outliers = int(round(outlier_ratio * num_points))
    if num_outliers:
        bad = rng.choice(num_points, size=num_outliers, replace=False)
        points2D[bad] = rng.uniform([0, 0], [width, height], size=(num_outliers, 2))
        is_inlier[bad] = False
    X_world, R, t = _to_world(rng, X_cam[None])
    return PoseFocalProblem(points2D, X_world[0], (cx, cy), R[0], t[0], float(focal), is_inlier)
