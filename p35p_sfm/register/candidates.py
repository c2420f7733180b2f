"""The model images each new image is matched against, for models too large to match all of
them: the most similar, by retrieval. The matching itself is :func:`p35p_sfm.matching.match_pairs`."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import pycolmap

from ..matching import train_visual_index
from .options import RegisterConfig

logger = logging.getLogger(__name__)


def retrieve_candidates(
    working: Path,
    model_ids: Sequence[int],
    new_ids: Sequence[int],
    config: RegisterConfig,
    scratch_dir: Path,
) -> dict[int, list[int]]:
    """The most similar model images of each new image, by a visual index trained on the model."""
    with pycolmap.Database.open(working) as db:
        per_image = [db.read_descriptors(i).data for i in model_ids]
    index_path = scratch_dir / "visual_index.bin"
    train_visual_index(per_image, config.retrieval_num_visual_words, index_path)

    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = index_path
    # The database also holds the other new images: ask for enough to keep the wanted number.
    options.num_images = config.retrieval_num_images + len(new_ids)
    options.num_threads = 1  # repeatable: see matching._vocabtree_options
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
