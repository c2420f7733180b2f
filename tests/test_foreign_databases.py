"""Our mapper on databases written as hloc writes them from the sacre-coeur photos.

Ten internet photos, each with its own focal length, put into a database the way hloc does it
(:mod:`p35p_sfm.testing.foreign_database`: OpenCV RootSIFT, mutual nearest neighbours, no
descriptors, ``pycolmap.verify_matches`` with hloc's RANSAC, seeded here). With 4 000
keypoints and a ratio of 0.8 the verified matches are few (about 70 a pair): there the mapper
used to keep a first model of three images whose thin initial pair the others could not
register into, and to start the next model from a planar pair calibrated on a few dozen
tracks (docs/log/foreign-databases.md). The scene has no ground truth: focal lengths are
compared with the global mapper's on our own database (``scripts/bench_mapping.py``'s
reference for sacre-coeur; the three mappers agree within 1.5 % there).
"""

from __future__ import annotations

import statistics
from pathlib import Path

import pycolmap
import pytest

from p35p_sfm import incremental_mapping
from p35p_sfm.events import ImageRegistered
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.testing.datasets import SACRE_COEUR, find_scene
from p35p_sfm.testing.foreign_database import HLOC_VERIFICATION, hloc_style_matches, write_hloc_database

pycolmap.logging.minloglevel = 2
pytestmark = pytest.mark.slow

#: Focal lengths (px) of the global mapper on our database of sacre-coeur at 1600 px.
REFERENCE_FOCAL = {
    "02928139_3448003521.jpg": 1248.3,
    "03903474_1471484089.jpg": 800.5,
    "10265353_3838484249.jpg": 873.3,
    "17295357_9106075285.jpg": 2035.8,
    "32809961_8274055477.jpg": 858.2,
    "44120379_8371960244.jpg": 858.4,
    "51091044_3486849416.jpg": 2695.8,
    "60584745_2207571072.jpg": 1077.5,
    "71295362_4051449754.jpg": 2818.0,
    "93341989_396310999.jpg": 2818.9,
}


def _images(dataset_root: Path) -> Path:
    folder = find_scene(SACRE_COEUR, dataset_root)
    if folder is None:
        pytest.skip(f"{SACRE_COEUR} not found: looked for {dataset_root / SACRE_COEUR / 'images'} (set P35P_DATA)")
    return folder / "images"


def _database(path: Path, images: Path, max_keypoints: int, ratio: float) -> Path:
    keypoints, matches = hloc_style_matches(images, max_keypoints=max_keypoints, ratio=ratio)
    verification = {"ransac": {**HLOC_VERIFICATION["ransac"], "random_seed": 0}}
    write_hloc_database(path, images, keypoints, matches, verification_options=verification)
    return path


def _focal_errors(model: pycolmap.Reconstruction) -> list[float]:
    return [
        abs(model.images[i].camera.mean_focal_length() / REFERENCE_FOCAL[model.images[i].name] - 1)
        for i in model.reg_image_ids()
    ]


def _names(model: pycolmap.Reconstruction) -> set[str]:
    return {model.images[i].name for i in model.reg_image_ids()}


def test_thin_hloc_database_gives_one_sound_model(dataset_root, tmp_path) -> None:
    images = _images(dataset_root)
    database = _database(tmp_path / "thin.db", images, max_keypoints=4000, ratio=0.8)
    # One thread: the run is repeatable.
    models = run_mapper(database, None, MapperConfig(num_threads=1, extract_colors=False))
    sizes = [m.num_reg_images() for m in models]
    # Before: models of 3 + 4 (or 3 + 7) images, the largest with focal errors of 79-123 %.
    assert sizes[0] == max(sizes) >= 9, f"models of {sizes} images"
    errors = _focal_errors(models[0])
    assert statistics.median(errors) < 0.10, f"focal errors {sorted(round(100 * e, 1) for e in errors)} %"


def test_thinnest_hloc_database_grows_through_structure_less_registration(dataset_root, tmp_path) -> None:
    # 3 000 keypoints, ratio 0.8 (bench_mapping's hloc-thin, verification seed 0): most images
    # see 30-50 triangulated points of their several hundred matches to the registered images.
    images = _images(dataset_root)
    database = _database(tmp_path / "thinnest.db", images, max_keypoints=3000, ratio=0.8)
    estimators: list[str] = []

    def observer(event) -> None:
        if isinstance(event, ImageRegistered):
            estimators.append(event.estimator)

    models = run_mapper(database, None, MapperConfig(num_threads=1, extract_colors=False), [observer])
    # Without the fallback (structure_less_fallback=false): a largest model of 4 images, focal
    # errors up to 233 %; stock pycolmap registers all ten only through its own fallback.
    assert "structure-less" in estimators
    largest = max(models, key=lambda m: m.num_reg_images())
    assert largest.num_reg_images() == 10, f"models of {[m.num_reg_images() for m in models]} images"
    errors = _focal_errors(largest)
    assert statistics.median(errors) < 0.10, f"focal errors {sorted(round(100 * e, 1) for e in errors)} %"


def test_dropin_on_hloc_database_registers_what_pycolmap_registers(dataset_root, tmp_path) -> None:
    images = _images(dataset_root)
    database = _database(tmp_path / "hloc.db", images, max_keypoints=4000, ratio=0.85)
    options = {"num_threads": 1, "random_seed": 0, "extract_colors": False}
    stock = pycolmap.incremental_mapping(
        database, images, tmp_path / "stock", pycolmap.IncrementalPipelineOptions(options)
    )
    ours = incremental_mapping(database, images, tmp_path / "ours", options)
    # What `p35p-sfm reconstruct --database` runs on it.
    direct = run_mapper(database, None, MapperConfig(num_threads=1, extract_colors=False))
    largest = max(ours.values(), key=lambda m: m.num_reg_images())
    stock_largest = max(stock.values(), key=lambda m: m.num_reg_images())
    assert _names(stock_largest) <= _names(largest)
    assert sorted(p.name for p in (tmp_path / "ours" / "0").iterdir()) == sorted(
        p.name for p in (tmp_path / "stock" / "0").iterdir()
    )
    direct_largest = max(direct, key=lambda m: m.num_reg_images())
    assert _names(direct_largest) <= _names(largest)
    assert statistics.median(_focal_errors(largest)) <= statistics.median(_focal_errors(direct_largest)) + 1e-6
    assert max(_focal_errors(largest)) < 0.10
