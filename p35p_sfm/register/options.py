"""The settings of registration into an existing model (config section ``[register]``)."""

from __future__ import annotations

from dataclasses import dataclass

from ..mapper import EXIF_FOCAL_MODES, ExifFocal


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of registration into an existing model (config section ``[register]``)."""

    # EXIF focal of the new images: "ignore" (P3.5P, the default: a crop or a digital zoom
    # keeps the EXIF focal in mm but changes it in pixels), "soft" (P3.5P with the EXIF
    # focal as prior) or "trust" (focal fixed, calibrated pose).
    exif_focal: ExifFocal = "ignore"
    local_bundle_adjustment: bool = True  # refine each new image with its neighbours
    refine_model_cameras: bool = False  # those adjustments may refine the model images' cameras too
    refine_model_poses: bool = False  # ... and the model images' poses
    final_adjustment: bool = True  # once all have joined, the new images adjusted together, the model held
    retrieval_min_images: int = 50  # models with more registered images use retrieval
    retrieval_num_images: int = 20  # model images each new image is matched with, by retrieval
    retrieval_num_visual_words: int = 1024  # vocabulary trained on the model (time grows with it)
    association_max_error: float = 1.5  # px at SIFT's resolution: fresh keypoint ↔ model 2D point

    def __post_init__(self) -> None:
        if self.exif_focal not in EXIF_FOCAL_MODES:
            raise ValueError(f"exif_focal must be one of {EXIF_FOCAL_MODES}, got {self.exif_focal!r}")
        for name in ("retrieval_min_images", "retrieval_num_images", "retrieval_num_visual_words"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.association_max_error > 0:
            raise ValueError(f"association_max_error must be positive, got {self.association_max_error}")
