"""Which model images each new image is matched against (all, or the most similar by retrieval),
and the matching with geometric verification of those pairs."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from ..matching import MatchingConfig
from .results import RegisterConfig

logger = logging.getLogger(__name__)


def retrieve_candidates(
    working: Path,
    model_ids: Sequence[int],
    new_ids: Sequence[int],
    config: RegisterConfig,
    num_threads: int,
    scratch_dir: Path,
) -> dict[int, list[int]]:
    """The most similar model images of each new image, by a visual index trained on the model."""
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(working) as db:
        per_image = [db.read_descriptors(i).data for i in model_ids]
    training = np.concatenate([d[d.any(axis=1)] for d in per_image]).astype(np.float32)
    # About 50 training descriptors per word: enough for k-means, whose time grows with both.
    num_words = max(16, min(config.retrieval_num_visual_words, len(training) // 50))
    if len(training) > 50 * num_words:
        training = training[rng.choice(len(training), 50 * num_words, replace=False)]
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = num_words
    build.num_iterations = 10
    build.num_rounds = 1
    build.num_threads = num_threads
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, training))
    index_path = scratch_dir / "visual_index.bin"
    index.write(index_path)
    logger.info("visual index of %d words trained on %d model descriptors", index.num_visual_words(), len(training))

    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = index_path
    # The database also holds the other new images: ask for enough to keep the wanted number.
    options.num_images = config.retrieval_num_images + len(new_ids)
    options.num_threads = num_threads
    model = set(model_ids)
    candidates: dict[int, list[int]] = {i: [] for i in new_ids}
    with pycolmap.Database.open(working) as db:
        generator = pycolmap.VocabTreePairGenerator(options, db, list(new_ids))
        for id1, id2 in generator.all_pairs():
            for query, other in ((id1, id2), (id2, id1)):
                if query in candidates and other in model and len(candidates[query]) < config.retrieval_num_images:
                    if other not in candidates[query]:
                        candidates[query].append(other)
    for query, found in candidates.items():
        logger.info("image %d: %d candidates by retrieval (ids %s)", query, len(found), found)
    return candidates


def match_pairs(working: Path, pairs: Sequence[tuple[str, str]], matching: MatchingConfig, scratch_dir: Path) -> None:
    """Match and verify the given image pairs (by name) on the CPU."""
    # pycolmap reads the pair list as whitespace-separated names: images whose names hold
    # whitespace are renamed in the working database while it matches, then named back.
    spaced = {name for pair in pairs for name in pair if any(c.isspace() for c in name)}
    images: dict[str, pycolmap.Image] = {}
    aliases: dict[str, str] = {}
    if spaced:
        with pycolmap.Database.open(working) as db:
            images = {image.name: image for image in db.read_all_images()}
            aliases = {name: f"p35p-alias-{images[name].image_id}" for name in spaced}
            _rename_images(db, images, aliases)
    pairs_path = scratch_dir / "pairs.txt"
    pairs_path.write_text("".join(f"{aliases.get(a, a)} {aliases.get(b, b)}\n" for a, b in pairs))
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = matching.num_threads
    options.use_gpu = False
    try:
        pycolmap.match_image_pairs(
            working,
            options,
            pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
            pycolmap.TwoViewGeometryOptions(),
            device=pycolmap.Device.cpu,
        )
    finally:
        if aliases:
            with pycolmap.Database.open(working) as db:
                _rename_images(db, {alias: images[name] for name, alias in aliases.items()},
                               {alias: name for name, alias in aliases.items()})


def _rename_images(db: pycolmap.Database, images: dict[str, pycolmap.Image], new_names: dict[str, str]) -> None:
    """Give the database images ``images[old]`` the names ``new_names[old]``."""
    for old, new in new_names.items():
        image = images[old]
        image.name = new
        db.update_image(image)
