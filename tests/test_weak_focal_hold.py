"""The mapper's hold on weakly determined focal lengths, on a scene like internet photos (digital
zooms among plain views) with exact ground truth, where focal lengths go wrong without it.

lund-door's far variant, seed 2 (``p35p_sfm.testing.datasets.far_warps``): DSC_0002, DSC_0003
and DSC_0004 are replaced by narrow central crops resampled to full size (digital zooms of
3.0×, 3.9× and 4.2×), the other nine stay as they are; EXIF is not used. SIFT at ``SIZE`` px,
exhaustive matching, our mapper with seed 0, as ``scripts/bench_mapping.py --scenes
lund-door-far --seeds 2 --max-image-size 400`` does, but on one thread, where a run repeats
to the bit.

Measured 2026-12-18 (benchmark, two threads): stock pycolmap ends with a worst focal error of
13.5 %; our mapper without holding weakly determined focal lengths in local bundle adjustment
(``focal_weak_sigma_ratio`` off) 12.5 %; our mapper as configured 1.9 %. The bound is the target for
such scenes, 3 %; the second test keeps the scene one that needs the hold (if the mapper without
it ever passes here, the scene no longer tests anything).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from types import SimpleNamespace

import pycolmap
import pytest

from p35p_sfm.evaluate import evaluate_model, load_ground_truth
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.testing.datasets import far_warps, write_warped_images

pycolmap.logging.minloglevel = 2
pytestmark = pytest.mark.slow

SIZE = 400  # longest side SIFT sees
THREADS = 1  # repeatable
SEED = 2  # far_warps(lund-door, 2): DSC_0002, DSC_0003, DSC_0004
FOCAL_ERROR_MAX = 0.03  # the target for internet-like scenes
CONFIG = MapperConfig(num_threads=THREADS, extract_colors=False, seed=0)
WITHOUT_HOLD = dataclasses.replace(CONFIG, focal_weak_sigma_ratio=100.0)  # no P3.5P focal is ever held


@pytest.fixture(scope="module")
def far_scene(lund_door_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    work = tmp_path_factory.mktemp("lund-door-far")
    reference = load_ground_truth(lund_door_dir / "colmap_ground_truth")
    warps = far_warps(reference, SEED)
    assert sorted(warps) == ["DSC_0002.JPG", "DSC_0003.JPG", "DSC_0004.JPG"]
    truth = write_warped_images(lund_door_dir / "images", work / "images", reference, warps)
    database = work / "database.db"
    extract_features(
        work / "images", database, FeaturesConfig(max_image_size=SIZE, num_threads=THREADS, use_exif_focal=False)
    )
    match_features(database, MatchingConfig(method="exhaustive", num_threads=THREADS))
    shutil.rmtree(work / "images")  # 12 full-size JPEGs; the database is enough
    return SimpleNamespace(database=database, truth=truth, warps=warps)


def _map(scene: SimpleNamespace, config: MapperConfig) -> tuple[list[pycolmap.Reconstruction], dict]:
    models = sorted(run_mapper(scene.database, None, config), key=lambda m: -m.num_reg_images())
    assert models, "our mapper built no model"
    evaluation = evaluate_model(models[0], scene.truth)
    for row in evaluation.images:
        focal = (
            "-" if row.focal_error is None else f"{100 * (row.focal_length / row.ground_truth_focal_length - 1):+.2f} %"
        )
        print(f"{row.name}{' (far)' if row.name in scene.warps else '      '}: focal {focal}")
    return models, {"registered": evaluation.num_registered, **evaluation.summary()}


def test_far_views_registered_in_one_model_with_focal_within_target(far_scene: SimpleNamespace) -> None:
    models, stats = _map(far_scene, CONFIG)
    assert len(models) == 1
    assert stats["registered"] == 12
    assert stats["focal_error_max"] <= FOCAL_ERROR_MAX, f"worst focal error {100 * stats['focal_error_max']:.2f} %"


def test_without_the_hold_the_far_views_go_wrong(far_scene: SimpleNamespace) -> None:
    _, stats = _map(far_scene, WITHOUT_HOLD)
    assert stats["focal_error_max"] > FOCAL_ERROR_MAX, (
        f"worst focal error {100 * stats['focal_error_max']:.2f} % without the hold: the scene no longer needs it"
    )
