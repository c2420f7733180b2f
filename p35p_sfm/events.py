"""What the mapper and the registration report while they work.

The pipeline never imports a viewer or a progress bar: it calls the observers
it was given with one of these events. An observer is any callable taking an
event; a run with no observers is the plain library call.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pycolmap


@dataclass(frozen=True)
class ImageRegistered:
    """An image joined the model (the model already holds its pose and inlier observations)."""

    reconstruction: pycolmap.Reconstruction
    image_id: int
    points2D: np.ndarray  # (N, 2) pixel positions of the 2D-3D matches tried
    inlier_mask: np.ndarray  # (N,) bool, which of them were inliers
    focal_length: float
    estimator: str  # "p35p" (unknown focal), "p3p" (trusted focal), "structure-less" or "initial-pair"


@dataclass(frozen=True)
class BundleAdjusted:
    """A bundle adjustment finished; the model holds the adjusted state."""

    reconstruction: pycolmap.Reconstruction
    scope: Literal["local", "global"]


@dataclass(frozen=True)
class PointsFiltered:
    reconstruction: pycolmap.Reconstruction
    num_filtered: int


@dataclass(frozen=True)
class ModelFinished:
    """One model is complete (a scene may split into several)."""

    reconstruction: pycolmap.Reconstruction
    model_index: int
    #: σ of each refined camera's focal length (pixels, by camera id), from the covariance
    #: of the final adjustment (:func:`p35p_sfm.mapper.focal_sigmas`); empty when not computed.
    focal_sigmas: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelsJoined:
    """Two finished models were tried for joining into one (``mapper.merge``)."""

    #: The joined model; None when the two were left apart (``report["reason"]`` says why).
    reconstruction: pycolmap.Reconstruction | None
    model_indices: tuple[int, int]  # ModelFinished.model_index of the two; the joined model keeps the first
    report: dict[str, Any] = field(default_factory=dict)  # JoinReport.to_dict(): correspondences, inliers, Sim(3)


@dataclass(frozen=True)
class UnregisteredRetried:
    """The images no model held were tried once more against a joined model (``mapper.merge``)."""

    reconstruction: pycolmap.Reconstruction
    model_index: int  # ModelFinished.model_index of the joined model
    tried: tuple[str, ...]  # image names
    registered: tuple[str, ...]  # those now in the model


Event = ImageRegistered | BundleAdjusted | PointsFiltered | ModelFinished | ModelsJoined | UnregisteredRetried
Observer = Callable[[Event], None]


def notify(observers: Iterable[Observer], event: Event) -> None:
    """Deliver one event to every observer, in order."""
    for observer in observers:
        observer(event)
