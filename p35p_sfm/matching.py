"""Feature matching: SIFT matches and their geometric verification for image pairs in the database.

Which pairs: all of them for small sets; beyond ``exhaustive_max_images``, the most similar
images of each image by vocabulary-tree retrieval (a vocabulary trained on the collection's own
descriptors, or a given one), or neighbours in name order when the images are evidently a
sequence (video frames) or sequential matching is asked for. Pairs already matched and verified
are kept; when all of them are, the step does nothing.
"""

from __future__ import annotations

import glob
import hashlib
import logging
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap

from .errors import PipelineError
from .features import keypoint_counts
from .io import atomic_path

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatchingConfig:
    """Settings of matching (config section ``[matching]``)."""

    method: Literal["auto", "exhaustive", "sequential", "vocabtree"] = "auto"
    exhaustive_max_images: int = 100  # "auto" matches all pairs up to this many images
    sequential_overlap: int = 10  # sequential: each image is matched with this many successors
    sequential_quadratic_overlap: bool = True  # sequential: also successors at distances 2^k
    vocabtree_num_images: int = 30  # vocabtree: each image is matched with this many most similar ones
    vocabtree_num_visual_words: int = 4096  # vocabulary trained on the collection (at most)
    vocabtree_path: str = ""  # a vocabulary file (pycolmap VisualIndex) to use instead; "": train one
    num_threads: int = -1  # -1: all cores (the results do not depend on the count)
    seed: int = 0  # RANSAC seed of the geometric verification (repeatable per pair); -1: random

    def __post_init__(self) -> None:
        for name in ("exhaustive_max_images", "sequential_overlap", "vocabtree_num_images"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.vocabtree_num_visual_words < 16:
            raise ValueError(f"vocabtree_num_visual_words must be at least 16, got {self.vocabtree_num_visual_words}")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or at least 1, got {self.num_threads}")
        if self.seed < -1:
            raise ValueError(f"seed must be -1 (random) or 0 or more, got {self.seed}")


Method = Literal["exhaustive", "sequential", "vocabtree"]


def matching_method(
    config: MatchingConfig, names: Sequence[str] | int, times: Sequence[str | None] | None = None
) -> Method:
    """The method ``config`` asks for, with "auto" resolved for the images ``names``.

    "auto": exhaustive up to ``config.exhaustive_max_images`` images; beyond, sequential when the
    images are evidently a sequence (:func:`looks_like_sequence`, with their EXIF ``times`` in
    name order if known), else vocabulary-tree retrieval. An image count alone never gives
    sequential.
    """
    if config.method != "auto":
        return config.method
    num_images = names if isinstance(names, int) else len(names)
    if num_images <= config.exhaustive_max_images:
        return "exhaustive"
    if not isinstance(names, int) and looks_like_sequence(names, times):
        return "sequential"
    return "vocabtree"


_FRAME_NUMBER = re.compile(r"^(.*?)(\d+)(\D*)$")


def looks_like_sequence(names: Sequence[str], times: Sequence[str | None] | None = None) -> bool:
    """Whether ``names`` look like the frames of one video: one prefix and suffix around a frame
    number that grows by the same step from name to name (in name order), and — where EXIF
    times are known (``times``, aligned with ``names``) — times that never go back.

    Photos from phones (``IMG_0412.jpg``, ``PXL_…``; gaps in the numbers, several prefixes) and
    random names are not a sequence.
    """
    ordered = sorted(range(len(names)), key=lambda k: names[k])
    parts = [_FRAME_NUMBER.match(Path(names[k]).as_posix()) for k in ordered]
    if len(names) < 3 or any(part is None for part in parts):
        return False
    if len({(part.group(1), part.group(3)) for part in parts}) != 1:
        return False
    steps = np.diff([int(part.group(2)) for part in parts])
    if steps[0] <= 0 or np.any(steps != steps[0]):
        return False
    if times is not None:
        known = [times[k] for k in ordered if times[k]]
        if any(later < earlier for earlier, later in zip(known, known[1:])):
            return False
    return True


def exif_times(image_dir: Path, names: Sequence[str]) -> list[str | None]:
    """The EXIF DateTimeOriginal (else DateTime) of each image, ``None`` where unknown.

    Read with Pillow when it is installed; without it every time is unknown.
    """
    try:
        from PIL import Image
    except ImportError:
        return [None] * len(names)
    times: list[str | None] = []
    for name in names:
        try:
            with Image.open(Path(image_dir) / name) as image:
                exif = image.getexif()
                value = exif.get_ifd(0x8769).get(0x9003) or exif.get(0x0132)
        except Exception:  # noqa: BLE001 - unreadable or no EXIF: unknown
            value = None
        times.append(str(value) if value else None)
    return times


def train_visual_index(
    descriptors: Sequence[np.ndarray], num_visual_words: int, path: Path, seed: int = 0
) -> pycolmap.VisualIndex:
    """Train a vocabulary (pycolmap ``VisualIndex``) on SIFT ``descriptors`` (one array per image),
    write it to ``path`` and return it.

    About 50 training descriptors per word, at most ``num_visual_words`` words: enough for
    k-means, whose time grows with both; a fixed subsample (``seed``) and one thread keep it
    repeatable.
    """
    rng = np.random.default_rng(seed)
    training = np.concatenate([d[d.any(axis=1)] for d in descriptors]).astype(np.float32)
    num_words = max(16, min(num_visual_words, len(training) // 50))
    if len(training) > 50 * num_words:
        training = training[rng.choice(len(training), 50 * num_words, replace=False)]
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = num_words
    build.num_iterations = 10
    build.num_rounds = 1
    # One thread: on two, pycolmap's k-means gives another vocabulary each run, and no faster (docs/scaling.md).
    build.num_threads = 1
    pycolmap.set_random_seed(seed)  # k-means' initial centres
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, training))
    index.write(path)
    logger.info("visual index of %d words trained on %d descriptors", index.num_visual_words(), len(training))
    return index


def collection_vocabulary(database_path: Path, config: MatchingConfig, scratch_dir: Path) -> Path:
    """The vocabulary trained on the database's descriptors, kept beside the database.

    Stored as ``<database name>.vocabulary-<key>.bin``, the key a hash of every image's name and
    descriptors and of the training settings: the matching step and a later ``reconstruct``
    (which checks that every pair is matched) then retrieve with one vocabulary, so they plan
    the same pairs, and the second does not train again (minutes at a few hundred images). A
    vocabulary of other features is replaced. Where the database's folder cannot be written,
    the vocabulary is trained into ``scratch_dir`` instead (training is seeded: the same
    descriptors give the same vocabulary).
    """
    digest = hashlib.sha256(f"v2 {config.vocabtree_num_visual_words}".encode())  # v2: trained on one thread
    descriptors = []
    with pycolmap.Database.open(database_path) as db:
        for image in sorted(db.read_all_images(), key=lambda image: image.image_id):
            if db.exists_descriptors(image.image_id):
                data = np.ascontiguousarray(db.read_descriptors(image.image_id).data)
                digest.update(image.name.encode() + b"\0" + data.tobytes())
                descriptors.append(data)
    path = _beside(database_path, "vocabulary", digest.hexdigest()[:16], ".bin")
    if path.is_file():
        logger.info("reusing the visual index %s", path)
        return path
    trained = Path(scratch_dir) / "vocabulary.bin"
    train_visual_index(descriptors, config.vocabtree_num_visual_words, trained)
    if not _keep_beside(path, lambda tmp: shutil.copyfile(trained, tmp)):
        return trained
    return path


def _beside(database_path: Path, kind: str, key: str, suffix: str) -> Path:
    """``<database name>.<kind>-<key><suffix>`` in the database's folder: a file derived from it."""
    return database_path.with_name(f"{database_path.name}.{kind}-{key}{suffix}")


def _keep_beside(path: Path, write: Callable[[Path], None]) -> bool:
    """Write a :func:`_beside` file atomically with ``write(tmp)`` and remove those of the same
    kind with other keys (stale). False, with a warning, where the folder cannot be written."""
    try:
        with atomic_path(path) as tmp:  # whole or absent, never half written
            write(tmp)
    except OSError as error:
        logger.warning("cannot keep %s beside the database (%s): using it for this run only", path.name, error)
        return False
    stem = path.name[: path.name.rindex("-") + 1]
    for stale in path.parent.glob(f"{glob.escape(stem)}*{path.suffix}"):  # the name may hold [ or *
        if stale != path:
            stale.unlink(missing_ok=True)
    return True


def match_features(database_path: Path, config: MatchingConfig, image_dir: Path | None = None) -> None:
    """Match and geometrically verify the image pairs of the database at ``database_path`` (CPU).

    ``image_dir`` (the photos) lets "auto" read EXIF times to tell a video from a collection.
    Does nothing when every pair the method would produce is already matched and verified.
    Raises PipelineError when the database is missing or has fewer than two images with features.
    """
    database_path = Path(database_path)
    with tempfile.TemporaryDirectory(prefix="p35p-matching-") as scratch:
        _, missing = plan_missing_pairs(database_path, config, Path(scratch), image_dir)
        if not missing:
            return
        # Through match_pairs, as the Ray shards: its result does not depend on the batching.
        with pycolmap.Database.open(database_path) as db:
            names = {image.image_id: image.name for image in db.read_all_images()}
        match_pairs(database_path, [(names[a], names[b]) for a, b in missing], config, Path(scratch))
    with pycolmap.Database.open(database_path) as db:
        if db.num_verified_image_pairs() == 0:
            logger.warning("no image pair of %s passed geometric verification", database_path)


def feature_matching_options(config: MatchingConfig) -> pycolmap.FeatureMatchingOptions:
    """pycolmap's matching options for ``config``, on the CPU."""
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = config.num_threads
    options.use_gpu = False
    return options


def two_view_geometry_options(config: MatchingConfig) -> pycolmap.TwoViewGeometryOptions:
    """pycolmap's verification options for ``config``: its RANSAC seeded, so that a pair verifies
    the same way whichever process or batch it is matched in."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = config.seed
    return options


def _vocabtree_options(config: MatchingConfig, vocabulary: str) -> pycolmap.VocabTreePairingOptions:
    options = pycolmap.VocabTreePairingOptions()
    options.num_images = config.vocabtree_num_images + 1  # the image itself is its best match
    # One thread: pycolmap 4.2.1's concurrent vocabulary-tree queries do not always return the
    # same neighbours (docs/scaling.md), and the plan must not vary between runs, steps or
    # backends. The Ray backend splits the queries among its workers instead.
    options.num_threads = 1
    options.vocab_tree_path = vocabulary
    return options


Pairing = pycolmap.ExhaustivePairingOptions | pycolmap.SequentialPairingOptions | pycolmap.VocabTreePairingOptions


Retriever = Callable[[MatchingConfig, list[int]], list[tuple[int, int]]]
"""``retrieve(config, image_ids)``: the pairs :func:`retrieve_pairs` finds for the database's
images ``image_ids`` (all of them), ``config.vocabtree_path`` naming the vocabulary; run where
the caller chooses (the Ray backend: in shards of query images, as tasks)."""


def plan_pairs(
    database_path: Path,
    config: MatchingConfig,
    scratch_dir: Path,
    image_dir: Path | None = None,
    retrieve: Retriever | None = None,
) -> tuple[Method, list[tuple[int, int]]]:
    """The method and the image id pairs it matches in the database (each pair once, smaller id
    first, sorted).

    Retrieval uses the collection's vocabulary (:func:`collection_vocabulary`, trained once and
    kept beside the database), runs through ``retrieve`` (default: :func:`retrieve_pairs` here),
    and what it retrieved is kept beside the database too (:func:`_kept_plan`), so that planning
    again reads it. Raises PipelineError when the database is missing or has fewer than two
    images with features.
    """
    database_path = Path(database_path)
    if not database_path.is_file():
        raise PipelineError(f"database not found: {database_path} (extract features first)")
    counts = keypoint_counts(database_path)
    with_features = sorted(name for name, count in counts.items() if count > 0)
    if len(with_features) < 2:
        raise PipelineError(
            f"{database_path} has {len(with_features)} image(s) with features: matching needs two or more"
        )
    times = exif_times(image_dir, with_features) if image_dir is not None else None
    method = matching_method(config, with_features, times)
    pairing = _pairing_options(config, method, database_path, scratch_dir)
    with pycolmap.Database.open(database_path) as db:
        images = db.read_all_images()
        if method != "vocabtree":
            generator = {
                "exhaustive": pycolmap.ExhaustivePairGenerator,
                "sequential": pycolmap.SequentialPairGenerator,
            }[method](pairing, db)
            return method, _canonical(generator.all_pairs())
    kept = None
    if not config.vocabtree_path:
        kept = _kept_plan(database_path, images, pairing)
        pairs = _read_plan(kept, {image.image_id for image in images}) if kept.is_file() else None
        if pairs is not None:
            logger.info("reusing the retrieval plan %s", kept)
            return method, pairs
    with_vocabulary = replace(config, vocabtree_path=str(pairing.vocab_tree_path))
    if retrieve is None:
        pairs = retrieve_pairs(database_path, with_vocabulary)
    else:
        pairs = _canonical(retrieve(with_vocabulary, sorted(image.image_id for image in images)))
    if kept is not None:
        _keep_beside(kept, lambda tmp: tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs)))
    return method, pairs


def retrieve_pairs(
    database_path: Path, config: MatchingConfig, image_ids: Sequence[int] | None = None
) -> list[tuple[int, int]]:
    """The pairs vocabulary-tree retrieval finds for the images ``image_ids`` of the database
    (None: every image) among all its images, with the vocabulary ``config.vocabtree_path``;
    each pair once, smaller id first, sorted.

    An image's neighbours do not depend on which other images are queried with it (the index
    holds every image either way), so shards of query images give the whole plan between them.
    """
    if not config.vocabtree_path:
        raise ValueError("retrieve_pairs needs config.vocabtree_path (a trained vocabulary)")
    if image_ids is not None and not image_ids:
        return []  # (pycolmap reads no query images as all of them)
    options = _vocabtree_options(config, config.vocabtree_path)
    with pycolmap.Database.open(database_path) as db:
        generator = pycolmap.VocabTreePairGenerator(options, db, list(image_ids or []))
        return _canonical(generator.all_pairs())


def _canonical(pairs: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    """Each pair once, smaller id first, sorted: a generator's own order varies with its threads."""
    return sorted({(min(a, b), max(a, b)) for a, b in pairs if a != b})


def _kept_plan(database_path: Path, images: Sequence[pycolmap.Image], pairing: Pairing) -> Path:
    """Where the retrieval plan of the database holding ``images`` is kept beside it.

    Retrieval is the one costly plan (~25 s at 300 images: its queries run on one thread), and a
    ``reconstruct`` after ``matching`` plans again to find the pairs still missing. Kept only
    with the collection's own vocabulary, whose file name (in ``pairing``) is a hash of every
    image's name and descriptors; the key adds the image ids and names and every pairing option.
    """
    options = pairing.todict()
    # The vocabulary by its content key, not its path: a copied or renamed database keeps its plan.
    options["vocab_tree_path"] = Path(options["vocab_tree_path"]).name.rsplit("-", 1)[-1]
    digest = hashlib.sha256(b"v1")
    digest.update(repr(sorted((k, str(v)) for k, v in options.items())).encode())
    for image in sorted(images, key=lambda image: image.image_id):
        digest.update(f"{image.image_id} {image.name}\0".encode())
    return _beside(database_path, "pairs", digest.hexdigest()[:16], ".txt")


def _read_plan(path: Path, ids: set[int]) -> list[tuple[int, int]] | None:
    """The pairs of a kept plan, or None (with a warning) when the file is not one of this database."""
    try:
        pairs = [tuple(int(v) for v in line.split()) for line in path.read_text().splitlines()]
    except (OSError, ValueError) as error:
        logger.warning("ignoring the kept plan %s: %s", path, error)
        return None
    if not all(len(pair) == 2 and pair[0] < pair[1] and pair[0] in ids and pair[1] in ids for pair in pairs):
        logger.warning("ignoring the kept plan %s: it names pairs this database does not have", path)
        return None
    return sorted(pairs)  # type: ignore[arg-type]


def plan_missing_pairs(
    database_path: Path,
    config: MatchingConfig,
    scratch_dir: Path,
    image_dir: Path | None = None,
    retrieve: Retriever | None = None,
) -> tuple[Method, list[tuple[int, int]]]:
    """:func:`plan_pairs`, keeping only the pairs whose matches or two-view geometry the database
    lacks (logged)."""
    method, pairs = plan_pairs(database_path, config, scratch_dir, image_dir, retrieve)
    with pycolmap.Database.open(database_path) as db:
        missing = [pair for pair in pairs if not (db.exists_matches(*pair) and db.exists_two_view_geometry(*pair))]
    if missing:
        logger.info("matching %d of %d image pairs (%s)", len(missing), len(pairs), method)
    else:
        logger.info("all %d image pairs already matched in %s", len(pairs), database_path)
    return method, missing


def _pairing_options(config: MatchingConfig, method: Method, database_path: Path, scratch_dir: Path) -> Pairing:
    if method == "exhaustive":
        return pycolmap.ExhaustivePairingOptions()
    if method == "vocabtree":
        return _vocabtree_options(
            config, config.vocabtree_path or str(collection_vocabulary(database_path, config, scratch_dir))
        )
    options = pycolmap.SequentialPairingOptions()
    options.overlap = config.sequential_overlap
    options.quadratic_overlap = config.sequential_quadratic_overlap
    options.num_threads = config.num_threads
    return options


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
    aliased = [(aliases.get(a, a), aliases.get(b, b)) for a, b in pairs]
    pairs_path = scratch_dir / "pairs.txt"
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in aliased))
    try:
        # Matched, put in a canonical order, then verified: the order in which pycolmap's matcher
        # lists a pair's matches, and which image it takes first, depend on what else its batch
        # held, and the seeded verification samples by position. So a pair verifies the same
        # way in one local batch as in any Ray shard.
        options = feature_matching_options(matching)
        options.skip_geometric_verification = True
        pycolmap.match_image_pairs(
            working,
            options,
            pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
            two_view_geometry_options(matching),
            device=pycolmap.Device.cpu,
        )
        canonical = _sort_matches(working, aliased)
        pairs_path.write_text("".join(f"{a} {b}\n" for a, b in canonical))
        pycolmap.verify_matches(working, pairs_path, two_view_geometry_options(matching))
    finally:
        if aliases:
            with pycolmap.Database.open(working) as db:
                _rename_images(
                    db,
                    {alias: images[name] for name, alias in aliases.items()},
                    {alias: name for name, alias in aliases.items()},
                )


def _sort_matches(working: Path, pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """Rewrite the matches of ``pairs`` (names) sorted by keypoint index in the image of smaller id;
    returns the pairs in that orientation."""
    canonical = []
    with pycolmap.Database.open(working) as db:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        for pair in pairs:
            a, b = sorted(pair, key=ids.__getitem__)
            canonical.append((a, b))
            if not db.exists_matches(ids[a], ids[b]):
                continue
            matches = np.asarray(db.read_matches(ids[a], ids[b]))
            order = np.lexsort((matches[:, 1], matches[:, 0]))
            if not np.array_equal(order, np.arange(len(order))):
                db.delete_matches(ids[a], ids[b])
                db.write_matches(ids[a], ids[b], np.ascontiguousarray(matches[order]))
    return canonical


def _rename_images(db: pycolmap.Database, images: dict[str, pycolmap.Image], new_names: dict[str, str]) -> None:
    """Give the database images ``images[old]`` the names ``new_names[old]``."""
    for old, new in new_names.items():
        image = images[old]
        image.name = new
        db.update_image(image)
