"""What ``register`` reports, per image and in all."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from ..mapper import FocalReport

logger = logging.getLogger(__name__)


@dataclass
class ImageResult:
    """What happened to one new image."""

    name: str
    path: str
    registered: bool
    reason: str = ""  # why it is not registered; "" when it is
    image_id: int | None = None  # in the returned model (registered images) or the working database
    estimator: str = ""  # "p35p" (focal estimated) or "p3p" (EXIF focal trusted)
    num_matched_images: int = 0  # model images with verified matches
    num_correspondences: int = 0  # 2D-3D correspondences through the model's tracks
    num_inliers: int = 0
    #: The focal length after refinement; σ_f given the model (its poses and cameras held).
    focal: FocalReport = field(default_factory=FocalReport)
    mean_reprojection_error: float | None = None  # pixels, over the image's observations
    num_observations: int = 0  # 2D points of the image in the final model
    #: The 2D-3D correspondences the estimator saw, (N, 2) pixels and (N, 3) model coordinates
    #: (3D as they were before this image joined; for benchmarks, not written to JSON).
    points2D: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    def to_json(self) -> dict[str, Any]:
        """The fields but the correspondences, the focal report's among them."""
        fields = {}
        for f in dataclasses.fields(self):
            if f.name == "focal":
                fields.update(self.focal.to_json())
            elif f.name not in ("points2D", "points3D"):
                fields[f.name] = getattr(self, f.name)
        return fields


@dataclass
class RegisterResult:
    """The result of :func:`register_images`: per-image outcomes and the extended model."""

    reconstruction: pycolmap.Reconstruction  # a new model: the input one plus the registered images
    images: list[ImageResult]  # in the order the images were given
    num_model_images: int  # registered images of the input model
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def num_registered(self) -> int:
        return sum(image.registered for image in self.images)

    def to_json(self) -> dict[str, Any]:
        rec = self.reconstruction
        return {
            "num_images": len(self.images),
            "num_registered": self.num_registered,
            "model": {
                "num_images_before": self.num_model_images,
                "num_images_after": rec.num_reg_images(),
                "num_points3D": rec.num_points3D(),
                "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
            },
            "images": [image.to_json() for image in self.images],
            "timings": self.timings,
        }

    def format_table(self) -> str:
        """One line per image and a summary, for a terminal."""
        width = max([len("image")] + [len(image.name) for image in self.images])
        lines = [f"{'image':<{width}}  reg    inliers     focal     σ_f   σ_f/f  reproj px  reason"]
        for image in self.images:
            inliers = f"{image.num_inliers}/{image.num_correspondences}" if image.num_correspondences else "-"
            focal = f"{image.focal.focal_length:9.1f}" if image.registered and image.focal.focal_length else f"{'-':>9}"
            sigma = (
                f"{image.focal.focal_sigma:7.1f}"
                if image.registered and image.focal.focal_sigma is not None
                else f"{'-':>7}"
            )
            ratio = (
                f"{100 * image.focal.focal_sigma_ratio:6.2f}%"
                if image.registered and image.focal.focal_sigma_ratio is not None
                else f"{'-':>7}"
            )
            error = (
                f"{image.mean_reprojection_error:9.2f}" if image.mean_reprojection_error is not None else f"{'-':>9}"
            )
            reason = image.reason or ("focal poorly determined" if image.focal.focal_flagged else "")
            lines.append(
                f"{image.name:<{width}}  {'yes' if image.registered else ' no'}  {inliers:>9}  {focal}  {sigma} {ratio}"
                f"  {error}  {reason}"
            )
        rec = self.reconstruction
        lines.append(
            f"registered {self.num_registered} of {len(self.images)} images; model: "
            f"{self.num_model_images} → {rec.num_reg_images()} images, {rec.num_points3D()} points"
        )
        flagged = [image.name for image in self.images if image.registered and image.focal.focal_flagged]
        if flagged:
            lines.append(f"focal length poorly determined: {', '.join(flagged)}")
        lines.append("time: " + ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in self.timings.items()))
        return "\n".join(lines)
