"""COLMAP databases as other tools write them, for tests and benchmarks of the drop-in mapper.

:func:`write_hloc_database` mirrors hloc's ``reconstruction.main`` import steps (its
``create_empty_db``, ``import_images``, ``import_features``, ``import_matches`` and
``estimation_and_geometric_verification``): keypoints only (no descriptors) moved to COLMAP's
+0.5 pixel origin, raw matches, then ``pycolmap.verify_matches`` with hloc's RANSAC settings, or
the matches written directly as two-view inliers (``skip_geometric_verification``).
:func:`opencv_sift_features` and :func:`mutual_nearest_neighbours` stand in for hloc's
extractor and matcher (OpenCV SIFT with RootSIFT descriptors, mutual nearest neighbours with a
ratio test), so that a test needs no hloc.
"""

from __future__ import annotations

import itertools
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

#: hloc's geometric verification (``triangulation.estimation_and_geometric_verification``).
HLOC_VERIFICATION = {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1}}


def opencv_sift_features(
    image_dir: Path, names: Sequence[str], *, max_keypoints: int = 8000, max_image_size: int = 1600, root: bool = True
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """OpenCV SIFT per image: (N, 2) keypoints in hloc's convention (pixel centres at integers, in
    the full image) and (N, 128) descriptors (RootSIFT when ``root``)."""
    sift = cv2.SIFT_create(nfeatures=max_keypoints)
    features = {}
    for name in names:
        gray = cv2.imread(str(Path(image_dir) / name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise ValueError(f"cannot read image {name} in {image_dir}")
        scale = min(1.0, max_image_size / max(gray.shape))
        small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else gray
        points, descriptors = sift.detectAndCompute(small, None)
        xy = np.array([p.pt for p in points], dtype=np.float64).reshape(-1, 2)
        xy = (xy + 0.5) / scale - 0.5  # back to the full image's pixels
        descriptors = np.zeros((0, 128), np.float32) if descriptors is None else descriptors.astype(np.float32)
        if root and len(descriptors):
            descriptors = np.sqrt(descriptors / np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-12))
        features[name] = (xy, descriptors)
    return features


def mutual_nearest_neighbours(descriptors0: np.ndarray, descriptors1: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """(M, 2) indices of mutual nearest neighbours that pass the distance ratio test.

    OpenCV's brute-force matcher, both ways: no N0 × N1 distance matrix in Python (1.5 GB
    of temporaries at 8 000 keypoints).
    """
    if len(descriptors0) < 2 or len(descriptors1) < 2:
        return np.zeros((0, 2), np.uint32)
    d0, d1 = np.ascontiguousarray(descriptors0, np.float32), np.ascontiguousarray(descriptors1, np.float32)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(d0, d1, k=2)
    backward = matcher.match(d1, d0)
    back = np.full(len(d1), -1, np.int64)
    for match in backward:
        back[match.queryIdx] = match.trainIdx
    pairs = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in forward
        if len(m) == 2 and m[0].distance <= ratio * m[1].distance and back[m[0].trainIdx] == m[0].queryIdx
    ]
    return np.array(pairs, np.uint32).reshape(-1, 2)


def write_hloc_database(
    database_path: Path,
    image_dir: Path,
    keypoints: Mapping[str, np.ndarray],
    matches: Mapping[tuple[str, str], np.ndarray],
    *,
    camera_mode: pycolmap.CameraMode = pycolmap.CameraMode.AUTO,
    image_options: dict[str, Any] | None = None,
    skip_geometric_verification: bool = False,
    verification_options: dict[str, Any] | None = None,
) -> dict[str, int]:
    """A new database at ``database_path`` written as hloc writes one; image ids by name.

    ``keypoints``: (N, 2) per image name, hloc's convention (+0.5 is added here);
    ``matches``: (M, 2) keypoint indices per image-name pair. Images are imported from
    ``image_dir`` with ``camera_mode`` (``pycolmap.import_images``), only those named in
    ``keypoints``.
    """
    database_path = Path(database_path)
    if database_path.exists():
        raise FileExistsError(f"{database_path} exists: hloc starts from an empty database")
    pycolmap.Database.open(database_path).close()
    names = sorted(keypoints)
    pycolmap.import_images(database_path, image_dir, camera_mode, image_names=names, options=image_options or {})
    with pycolmap.Database.open(database_path) as database:
        image_ids = {image.name: image.image_id for image in database.read_all_images()}
        for name in names:
            database.write_keypoints(image_ids[name], np.asarray(keypoints[name], np.float32) + 0.5)
        for (name0, name1), pair_matches in matches.items():
            pair_matches = np.asarray(pair_matches, np.uint32).reshape(-1, 2)
            database.write_matches(image_ids[name0], image_ids[name1], pair_matches)
            if skip_geometric_verification:
                geometry = pycolmap.TwoViewGeometry(inlier_matches=pair_matches)
                database.write_two_view_geometry(image_ids[name0], image_ids[name1], geometry)
    if not skip_geometric_verification:
        with tempfile.TemporaryDirectory(prefix="p35p-pairs-") as scratch:
            pairs_path = Path(scratch) / "pairs.txt"
            pairs_path.write_text("".join(f"{a} {b}\n" for a, b in matches))
            pycolmap.verify_matches(database_path, pairs_path, options=verification_options or HLOC_VERIFICATION)
    return image_ids


def hloc_style_database(
    database_path: Path,
    image_dir: Path,
    names: Sequence[str] | None = None,
    *,
    max_keypoints: int = 8000,
    max_image_size: int = 1600,
    ratio: float = 0.85,
    root: bool = True,
    **options: Any,
) -> dict[str, int]:
    """OpenCV SIFT (RootSIFT when ``root``) + mutual nearest neighbours over every pair, written
    by :func:`write_hloc_database` (``options`` go to it); image ids by name."""
    keypoints, matches = hloc_style_matches(
        image_dir, names, max_keypoints=max_keypoints, max_image_size=max_image_size, ratio=ratio, root=root
    )
    return write_hloc_database(database_path, image_dir, keypoints, matches, **options)


def hloc_style_matches(
    image_dir: Path,
    names: Sequence[str] | None = None,
    *,
    max_keypoints: int = 8000,
    max_image_size: int = 1600,
    ratio: float = 0.85,
    root: bool = True,
) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray]]:
    """The keypoints (by image name) and raw matches (by name pair, every pair) that
    :func:`hloc_style_database` writes: computed once, they make databases that differ only in
    their verification (:func:`write_hloc_database` with a seeded ``verification_options``)."""
    names = sorted(names if names is not None else (p.name for p in Path(image_dir).iterdir() if p.is_file()))
    features = opencv_sift_features(
        image_dir, names, max_keypoints=max_keypoints, max_image_size=max_image_size, root=root
    )
    matches = {
        (a, b): mutual_nearest_neighbours(features[a][1], features[b][1], ratio)
        for a, b in itertools.combinations(names, 2)
    }
    return {name: xy for name, (xy, _) in features.items()}, matches
