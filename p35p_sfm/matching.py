"""Feature matching: SIFT matches and their geometric verification for image pairs in the database.

All pairs are matched for small sets, neighbours in name order for large or video-like ones.
Pairs already matched and verified are kept; when all of them are, the step does nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pycolmap

from .errors import PipelineError
from .features import keypoint_counts

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatchingConfig:
    """Settings of matching (config section ``[matching]``)."""

    method: Literal["auto", "exhaustive", "sequential"] = "auto"
    exhaustive_max_images: int = 100  # "auto" matches all pairs up to this many images, else sequential
    sequential_overlap: int = 10  # sequential: each image is matched with this many successors
    sequential_quadratic_overlap: bool = True  # sequential: also successors at distances 2^k
    num_threads: int = -1  # -1: all cores

    def __post_init__(self) -> None:
        for name in ("exhaustive_max_images", "sequential_overlap"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or at least 1, got {self.num_threads}")


def matching_method(config: MatchingConfig, num_images: int) -> Literal["exhaustive", "sequential"]:
    """The method ``config`` asks for, with "auto" resolved for ``num_images`` images."""
    if config.method != "auto":
        return config.method
    return "exhaustive" if num_images <= config.exhaustive_max_images else "sequential"


def match_features(database_path: Path, config: MatchingConfig) -> None:
    """Match and geometrically verify the image pairs of the database at ``database_path`` (CPU).

    Does nothing when every pair the method would produce is already matched and verified.
    Raises PipelineError when the database is missing or has fewer than two images with features.
    """
    database_path = Path(database_path)
    if not database_path.is_file():
        raise PipelineError(f"database not found: {database_path} (extract features first)")
    num_with_features = sum(count > 0 for count in keypoint_counts(database_path).values())
    if num_with_features < 2:
        raise PipelineError(
            f"{database_path} has {num_with_features} image(s) with features: matching needs two or more"
        )
    with pycolmap.Database.open(database_path) as db:
        method = matching_method(config, db.num_images())
        pairing = _pairing_options(config, method)
        generator = (
            pycolmap.ExhaustivePairGenerator(pairing, db)
            if method == "exhaustive"
            else pycolmap.SequentialPairGenerator(pairing, db)
        )
        pairs = generator.all_pairs()
        missing = sum(not (db.exists_matches(*pair) and db.exists_two_view_geometry(*pair)) for pair in pairs)
    if not missing:
        logger.info("all %d image pairs already matched in %s", len(pairs), database_path)
        return

    logger.info("matching %d of %d image pairs (%s)", missing, len(pairs), method)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    matching.use_gpu = False
    match = pycolmap.match_exhaustive if method == "exhaustive" else pycolmap.match_sequential
    # pycolmap itself skips the pairs already in the database, so only the missing ones are matched.
    match(database_path, matching, pairing, pycolmap.TwoViewGeometryOptions(), device=pycolmap.Device.cpu)

    with pycolmap.Database.open(database_path) as db:
        if db.num_verified_image_pairs() == 0:
            logger.warning("no image pair of %s passed geometric verification", database_path)


def _pairing_options(
    config: MatchingConfig, method: Literal["exhaustive", "sequential"]
) -> pycolmap.ExhaustivePairingOptions | pycolmap.SequentialPairingOptions:
    if method == "exhaustive":
        return pycolmap.ExhaustivePairingOptions()
    options = pycolmap.SequentialPairingOptions()
    options.overlap = config.sequential_overlap
    options.quadratic_overlap = config.sequential_quadratic_overlap
    options.num_threads = config.num_threads
    return options
