"""Evaluation of a reconstruction against ground truth, both as ``pycolmap.Reconstruction``.

Images are matched by name. The figures: how many ground-truth images are registered, the
relative rotation error over all pairs of registered images (independent of any alignment),
the camera-centre error after a robust similarity (Sim3) fit of the model's centres onto the
ground truth's (in ground-truth units), and the relative error of each image's focal length
(compared in pixels: a model of cropped images keeps the ground truth's focal).

Ground truth is read from a COLMAP model directory (binary or text) or from a Strecha-format
``gt_dense_cameras/`` directory (one ``NAME.camera`` text file per image).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .errors import PipelineError
from .geometry import rotation_angle_deg
from .io import load_model

logger = logging.getLogger(__name__)

# RANSAC inlier threshold of the Sim3 fit, as a fraction of the ground-truth camera spread:
# loose enough for any sane reconstruction, tight enough to ignore a badly misplaced camera.
_SIM3_INLIER_FRACTION = 0.1


@dataclass(frozen=True)
class ImageEvaluation:
    """Errors of one ground-truth image (None where it is not registered or not measurable)."""

    name: str
    registered: bool
    rotation_error_deg: float | None  # median relative rotation error of the pairs with this image
    center_error: float | None  # after the Sim3 fit, ground-truth units
    focal_length: float | None  # model's mean focal length, pixels
    ground_truth_focal_length: float  # mean of the ground truth's fx and fy, pixels
    focal_error: float | None  # |f - f_gt| / f_gt


@dataclass(eq=False)
class Evaluation:
    """Result of :func:`evaluate_model`: per-image rows, pairwise errors and the fitted Sim3."""

    images: list[ImageEvaluation]  # one per ground-truth image with a pose, sorted by name
    pair_rotation_errors_deg: np.ndarray  # all pairs of registered images
    sim3: pycolmap.Sim3d | None  # ground_truth_from_model; None below three registered images
    num_model_images_not_in_ground_truth: int

    @property
    def num_registered(self) -> int:
        return sum(row.registered for row in self.images)

    @property
    def num_ground_truth(self) -> int:
        return len(self.images)

    def summary(self) -> dict[str, float | None]:
        """Median and max of each error (None when there is nothing to measure)."""
        columns = {
            "rotation_error_deg": self.pair_rotation_errors_deg.tolist(),
            "center_error": [row.center_error for row in self.images],
            "focal_error": [row.focal_error for row in self.images],
        }
        result: dict[str, float | None] = {}
        for name, values in columns.items():
            present = [value for value in values if value is not None]
            result[f"{name}_median"] = float(np.median(present)) if present else None
            result[f"{name}_max"] = float(np.max(present)) if present else None
        return result

    def to_json(self) -> dict[str, Any]:
        """Plain data for ``json.dump``: counts, summary, Sim3 and per-image rows."""
        sim3 = None
        if self.sim3 is not None:
            sim3 = {
                "scale": float(self.sim3.scale),
                "rotation_xyzw": self.sim3.rotation.quat.tolist(),
                "translation": np.asarray(self.sim3.translation).tolist(),
            }
        return {
            "num_registered": self.num_registered,
            "num_ground_truth": self.num_ground_truth,
            "num_pairs": int(self.pair_rotation_errors_deg.size),
            "num_model_images_not_in_ground_truth": self.num_model_images_not_in_ground_truth,
            **self.summary(),
            "ground_truth_from_model": sim3,
            "images": [dataclasses.asdict(row) for row in self.images],
        }

    def format_table(self) -> str:
        """Per-image rows and a summary, for a terminal."""
        width = max([len("image")] + [len(row.name) for row in self.images])
        lines = [f"{'image':<{width}}  reg  rot err °  centre err      focal   GT focal  focal err %"]
        for row in self.images:
            lines.append(
                f"{row.name:<{width}}  {'yes' if row.registered else ' no'}"
                f"  {_fmt(row.rotation_error_deg, '9.3f')}  {_fmt(row.center_error, '10.4g')}"
                f"  {_fmt(row.focal_length, '9.1f')}  {row.ground_truth_focal_length:9.1f}"
                f"  {_fmt(_percent(row.focal_error), '11.2f')}"
            )
        stats = self.summary()
        lines += [
            "",
            f"registered: {self.num_registered}/{self.num_ground_truth}",
            f"relative rotation error: median {_fmt(stats['rotation_error_deg_median'], '.3f')}°,"
            f" max {_fmt(stats['rotation_error_deg_max'], '.3f')}° ({self.pair_rotation_errors_deg.size} pairs)",
            f"camera-centre error after Sim3 (ground-truth units): median"
            f" {_fmt(stats['center_error_median'], '.4g')}, max {_fmt(stats['center_error_max'], '.4g')}",
            f"focal error: median {_fmt(_percent(stats['focal_error_median']), '.2f')} %,"
            f" max {_fmt(_percent(stats['focal_error_max']), '.2f')} %",
        ]
        if self.num_model_images_not_in_ground_truth:
            lines.append(f"{self.num_model_images_not_in_ground_truth} model images have no ground truth")
        return "\n".join(lines)


def _fmt(value: float | None, spec: str) -> str:
    if value is None:
        return "-".rjust(int(spec.split(".")[0] or 0))
    return format(value, spec)


def _percent(value: float | None) -> float | None:
    return None if value is None else 100 * value


def evaluate_model(model: pycolmap.Reconstruction, ground_truth: pycolmap.Reconstruction) -> Evaluation:
    """Compare ``model`` with ``ground_truth``; images are matched by name.

    Only images with a pose count: a ground-truth image is registered when the model has a
    pose for an image of the same name. The Sim3 maps model coordinates onto ground truth.
    """
    truth = {image.name: image for image in ground_truth.images.values() if image.has_pose}
    posed = {image.name: image for image in model.images.values() if image.has_pose}
    names = sorted(truth)
    registered = [name for name in names if name in posed]

    pair_errors = _pair_rotation_errors([posed[n] for n in registered], [truth[n] for n in registered])
    per_image_rotation = {}
    if len(registered) > 1:
        for i, name in enumerate(registered):
            per_image_rotation[name] = float(np.median(np.delete(pair_errors[i], i)))
    model_centers = np.array([posed[n].projection_center() for n in registered]).reshape(-1, 3)
    truth_centers = np.array([truth[n].projection_center() for n in registered]).reshape(-1, 3)
    sim3 = _fit_sim3(model_centers, truth_centers)
    center_errors = {}
    if sim3 is not None:
        aligned = model_centers @ sim3.matrix()[:, :3].T + sim3.matrix()[:, 3]
        center_errors = dict(zip(registered, np.linalg.norm(aligned - truth_centers, axis=1).tolist()))

    rows = []
    for name in names:
        truth_focal = truth[name].camera.mean_focal_length()
        focal = posed[name].camera.mean_focal_length() if name in posed else None
        rows.append(
            ImageEvaluation(
                name=name,
                registered=name in posed,
                rotation_error_deg=per_image_rotation.get(name),
                center_error=center_errors.get(name),
                focal_length=focal,
                ground_truth_focal_length=truth_focal,
                focal_error=None if focal is None else abs(focal - truth_focal) / truth_focal,
            )
        )
    unmatched = sum(image.name not in truth for image in model.images.values())
    return Evaluation(rows, pair_errors[np.triu_indices(len(registered), 1)], sim3, unmatched)


def pose_errors(
    cam_from_world: pycolmap.Rigid3d, truth: pycolmap.Image, truth_from_model: pycolmap.Sim3d
) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre error (ground-truth units) of one model pose.

    ``cam_from_world`` is in the model's frame, mapped onto the ground truth's by
    ``truth_from_model`` (e.g. :attr:`Evaluation.sim3` of the model before the image joined,
    so the image cannot pull the alignment). Unlike the per-image rows of
    :func:`evaluate_model` (median relative rotation error over the pairs with the image),
    the rotation error here is absolute, through the given Sim3.
    """
    matrix = truth_from_model.matrix()
    scaled_rotation = matrix[:, :3]
    rotation_in_truth = cam_from_world.rotation.matrix() @ (scaled_rotation / truth_from_model.scale).T
    centre_in_truth = (
        scaled_rotation @ (-cam_from_world.rotation.matrix().T @ cam_from_world.translation) + matrix[:, 3]
    )
    angle = float(rotation_angle_deg(rotation_in_truth, truth.cam_from_world().rotation.matrix()))
    return angle, float(np.linalg.norm(centre_in_truth - truth.projection_center()))


def _pair_rotation_errors(model: list[pycolmap.Image], truth: list[pycolmap.Image]) -> np.ndarray:
    """Matrix of angles (deg) between model and true relative rotations, over all image pairs.

    With D_i = R_i(model)ᵀ R_i(true), the error of pair (i, j) is the angle of D_j D_iᵀ.
    """
    if not model:
        return np.zeros((0, 0))
    d = np.stack([_rotation(m).T @ _rotation(t) for m, t in zip(model, truth)])
    return rotation_angle_deg(d[:, None], d[None, :])


def _rotation(image: pycolmap.Image) -> np.ndarray:
    # Text models store quaternions to 6 digits, a norm off by 1e-6: enough to show as 0.03°.
    quat = image.cam_from_world().rotation.quat
    return pycolmap.Rotation3d(quat / np.linalg.norm(quat)).matrix()


def _fit_sim3(source: np.ndarray, target: np.ndarray) -> pycolmap.Sim3d | None:
    """Robust target_from_source similarity from matching points; None below three points."""
    if len(source) < 3:
        return None
    spread = float(np.median(np.linalg.norm(target - target.mean(axis=0), axis=1)))
    options = pycolmap.RANSACOptions()
    options.max_error = max(_SIM3_INLIER_FRACTION * spread, 1e-12)
    options.random_seed = 0  # the same model gives the same figures
    result = pycolmap.estimate_sim3d_robust(source, target, options)
    if result is not None:
        return result["tgt_from_src"]
    # Degenerate for RANSAC (e.g. all cameras on a line): a least-squares fit may still work.
    return pycolmap.estimate_sim3d(source, target)


def load_ground_truth(path: Path) -> pycolmap.Reconstruction:
    """Ground truth from a COLMAP model directory or a Strecha ``gt_dense_cameras/`` directory.

    A scene directory holding ``gt_dense_cameras/`` is accepted too. Strecha cameras become
    PINHOLE cameras (fx, fy, cx, cy), named after their file minus ``.camera``, with
    cam_from_world = [Rᵀ | −Rᵀ C]. Raises PipelineError for missing or malformed files.
    """
    path = Path(path)
    if not path.is_dir():
        raise PipelineError(f"ground truth not found: {path} (expected a directory)")
    if (path / "gt_dense_cameras").is_dir():
        path = path / "gt_dense_cameras"
    camera_files = sorted(path.glob("*.camera"))
    if camera_files:
        return _read_strecha(camera_files)
    return load_model(path)


def _read_strecha(files: list[Path]) -> pycolmap.Reconstruction:
    reconstruction = pycolmap.Reconstruction()
    for camera_id, file in enumerate(files, start=1):
        K, R, C, width, height = _read_strecha_camera(file)
        params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        camera = pycolmap.Camera(camera_id=camera_id, model="PINHOLE", width=width, height=height, params=params)
        reconstruction.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=file.name.removesuffix(".camera"), camera_id=camera_id, image_id=camera_id)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ C))
    return reconstruction


def _read_strecha_camera(file: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """K, R (camera-to-world), C (centre), width, height of one Strecha ``.camera`` file."""
    try:
        numbers = np.array(file.read_text().split(), dtype=float)
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise PipelineError(f"cannot read camera file {file}: {error}") from None
    # K (3×3), distortion (3), R (3×3), C (3), width and height.
    if numbers.size != 26 or not np.all(np.isfinite(numbers)):
        raise PipelineError(f"malformed camera file {file}: expected 26 numbers, got {numbers.size}")
    K, distortion = numbers[:9].reshape(3, 3), numbers[9:12]
    R, C, (width, height) = numbers[12:21].reshape(3, 3), numbers[21:24], numbers[24:26]
    size_ok = width >= 1 and height >= 1 and width == int(width) and height == int(height)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and size_ok):
        raise PipelineError(f"malformed camera file {file}: bad intrinsics or image size")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise PipelineError(f"malformed camera file {file}: R is not a rotation")
    if np.any(distortion != 0):
        logger.warning("%s: distortion %s ignored (evaluation uses poses and focal lengths only)", file, distortion)
    # Re-orthonormalise: the files round to 6 decimals, the quaternion conversion assumes a rotation.
    u, _, vt = np.linalg.svd(R)
    return K, u @ vt, C, int(width), int(height)


def point_cloud_errors(
    model: pycolmap.Reconstruction, evaluation: Evaluation, reference: np.ndarray
) -> dict[str, float]:
    """Accuracy / completeness / Chamfer distance of the model's points, mapped into the
    ground-truth frame by ``evaluation.sim3``, against ``reference`` points (N, 3), in
    ground-truth units."""
    from .export import point_cloud_distance, reconstruction_points

    if evaluation.sim3 is None:
        raise PipelineError("cannot compare point clouds: fewer than 3 registered images to align the model with")
    xyz, _ = reconstruction_points(model)
    if len(xyz) == 0:
        raise PipelineError("the model has no 3D points to compare")
    sim3 = evaluation.sim3
    aligned = sim3.scale * xyz @ sim3.rotation.matrix().T + np.asarray(sim3.translation)
    return point_cloud_distance(aligned, reference)
