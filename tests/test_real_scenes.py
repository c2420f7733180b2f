"""Mapping real photos at a reduced size: our mapper beside stock pycolmap.

Both mappers run on copies of one database per scene (SIFT at ``SIZE`` px on the CPU,
exhaustive matching) and are evaluated against the ground truth (Strecha's for fountain-P11,
the reference model for lund-door), so the only difference measured is the mapping. Scenes:

- fountain-P11 as it is (no EXIF: every focal length unknown, prior 1.2·max(w, h) = 1.34×
  the truth);
- the same with its odd-numbered images centre-cropped to half size: their focal length in
  pixels is unchanged, so their prior is 0.67× the truth, off by 2× from the full images';
- lund-door with every image digitally zoomed 3.3× (the centre 0.3 of each side resampled to
  the full size, no EXIF): every prior is 0.29× the truth, so no initial pair starts near it.

The scenes and the cropping come from ``p35p_sfm.testing.datasets``, and the database and both mapper
runs are set up as in ``scripts/bench_mapping.py``, so the test and the benchmark measure the
same thing.
"""

from __future__ import annotations

import shutil
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import cv2
import pycolmap
import pytest

from p35p_sfm.evaluate import Evaluation, evaluate_model, load_ground_truth
from p35p_sfm.events import ImageRegistered
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.testing.datasets import crop_ground_truth, write_cropped_images

pycolmap.logging.minloglevel = 2
pytestmark = pytest.mark.slow

SIZE = 400  # longest side SIFT sees: the whole file then takes 10–20 s on 2 cores
THREADS = 2


def _line(name: str, evaluation: Evaluation, centre_unit: str) -> str:
    s = evaluation.summary()

    def pair(key: str, scale: float, spec: str, unit: str) -> str:
        values = [s[f"{key}_median"], s[f"{key}_max"]]
        return " max ".join("-" if v is None else f"{scale * v:{spec}}{unit}" for v in values)

    return (
        f"{name:>6}: {evaluation.num_registered}/{evaluation.num_ground_truth} registered, "
        f"rotation median {pair('rotation_error_deg', 1, '.3f', '°')}, "
        f"centre median {pair('center_error', 1000, '.1f', centre_unit)}, "
        f"focal median {pair('focal_error', 100, '.2f', ' %')}"
    )


def _map_both(
    label: str,
    image_dir: Path,
    truth: pycolmap.Reconstruction,
    work: Path,
    *,
    allow_stock_failure: bool = False,
    centre_unit: str = " mm",
) -> SimpleNamespace:
    """One database for ``image_dir``, then ours and stock on copies of it, both evaluated.

    Features and exhaustive matching, then each mapper with seed 0 and no point colours; the
    models are sorted largest first. ``allow_stock_failure``: stock may build no model (its
    evaluation is then of an empty one); ``centre_unit`` labels the printed centre errors.
    """
    database = work / "database.db"
    extract_features(image_dir, database, FeaturesConfig(max_image_size=SIZE, num_threads=THREADS))
    match_features(database, MatchingConfig(method="exhaustive", num_threads=THREADS))
    shutil.copyfile(database, work / "ours.db")
    shutil.copyfile(database, work / "stock.db")
    events: list = []
    start = time.perf_counter()
    models = run_mapper(
        work / "ours.db", None, MapperConfig(num_threads=THREADS, extract_colors=False, seed=0), [events.append]
    )
    ours_wall = time.perf_counter() - start
    ours = sorted(models, key=lambda m: -m.num_reg_images())
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = THREADS
    options.random_seed = 0
    options.extract_colors = False
    (work / "stock_sparse").mkdir()
    start = time.perf_counter()
    models = pycolmap.incremental_mapping(work / "stock.db", image_dir, work / "stock_sparse", options)
    stock_wall = time.perf_counter() - start
    stock = sorted(models.values(), key=lambda m: -m.num_reg_images())
    assert ours, "our mapper built no model"
    assert stock or allow_stock_failure, "stock pycolmap built no model"
    result = SimpleNamespace(
        ours=evaluate_model(ours[0], truth),
        stock=evaluate_model(stock[0] if stock else pycolmap.Reconstruction(), truth),
        num_ours_models=len(ours),
        estimators=Counter(e.estimator for e in events if isinstance(e, ImageRegistered)),
    )
    print(f"\n{label} at {SIZE} px: mapping ours {ours_wall:.1f} s, stock {stock_wall:.1f} s")
    print(_line("ours", result.ours, centre_unit))
    print(_line("stock", result.stock, centre_unit))
    return result


@pytest.fixture(scope="module")
def fountain(fountain_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    return _map_both(
        "fountain-P11", fountain_dir / "images", load_ground_truth(fountain_dir), tmp_path_factory.mktemp("fountain")
    )


@pytest.fixture(scope="module")
def cropped(fountain_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    work = tmp_path_factory.mktemp("fountain-cropped")
    names = write_cropped_images(fountain_dir / "images", work / "images")
    assert len(names) == 5
    uncropped = load_ground_truth(fountain_dir)
    truth = crop_ground_truth(uncropped, names)
    # The crops' ground truth: half the size, the same focal, the principal point moved with the crop.
    # (Keep the Reconstruction alive while using one of its cameras: `image.camera` is a reference.)
    picture = cv2.imread(str(work / "images" / names[0]))
    camera = truth.find_image_with_name(names[0]).camera
    full = uncropped.find_image_with_name(names[0]).camera
    assert (camera.width, camera.height) == (picture.shape[1], picture.shape[0]) == (full.width // 2, full.height // 2)
    assert camera.focal_length_x == full.focal_length_x
    assert camera.principal_point_x == pytest.approx(full.principal_point_x - full.width // 4)
    assert camera.principal_point_y == pytest.approx(full.principal_point_y - full.height // 4)
    result = _map_both("fountain-P11, odd images cropped", work / "images", truth, work)
    result.names = names
    return result


def test_fountain_every_image_registered_by_p35p(fountain) -> None:
    assert fountain.ours.num_registered == fountain.ours.num_ground_truth == 11
    assert fountain.num_ours_models == 1
    # No EXIF: every image after the initial pair went through P3.5P, none through P3P.
    assert fountain.estimators["initial-pair"] == 2
    assert set(fountain.estimators) == {"initial-pair", "p35p"}


def test_fountain_errors_no_worse_than_stock(fountain) -> None:
    ours, stock = fountain.ours.summary(), fountain.stock.summary()
    print(
        f"\nmedian rotation error ours {ours['rotation_error_deg_median']:.3f}° / stock "
        f"{stock['rotation_error_deg_median']:.3f}°, centre ours {1000 * ours['center_error_median']:.1f} mm"
        f" / stock {1000 * stock['center_error_median']:.1f} mm"
    )
    assert fountain.stock.num_registered == 11  # otherwise the comparison says little
    assert ours["rotation_error_deg_median"] <= 1.5 * stock["rotation_error_deg_median"]
    assert ours["center_error_median"] <= 1.5 * stock["center_error_median"]
    assert ours["focal_error_median"] < 0.01


def test_cropped_images_registered_with_their_focal_length(cropped) -> None:
    assert cropped.ours.num_registered == 11
    assert set(cropped.estimators) == {"initial-pair", "p35p"}
    by_name = {row.name: row for row in cropped.ours.images}
    for row in cropped.stock.images:
        stock = "-" if row.focal_error is None else f"{100 * row.focal_error:.2f} %"
        ours = by_name[row.name]
        print(
            f"{row.name}{' (cropped)' if row.name in cropped.names else '          '}: focal error ours "
            f"{100 * ours.focal_error:.2f} %, stock {stock} (truth {row.ground_truth_focal_length:.0f} px)"
        )
    worst = max(row.focal_error for row in cropped.ours.images)
    assert worst < 0.02, f"worst focal error {100 * worst:.2f} %"


ZOOM_FRACTION = 0.3  # stock's first pair at the 0.29× guess goes astray here (benchmark: 3/12)


@pytest.fixture(scope="module")
def zoomed(lund_door_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    work = tmp_path_factory.mktemp("lund-door-zoomed")
    names = write_cropped_images(
        lund_door_dir / "images", work / "images", lambda _: True, fraction=ZOOM_FRACTION, zoom=True
    )
    assert len(names) == 12
    truth = crop_ground_truth(
        load_ground_truth(lund_door_dir / "colmap_ground_truth"), names, fraction=ZOOM_FRACTION, zoom=True
    )
    return _map_both(
        "lund-door zoomed 3.3x",
        work / "images",
        truth,
        work,
        allow_stock_failure=True,
        centre_unit="e-3 (reference units)",
    )


def test_zoomed_images_all_registered_with_their_focal_length(zoomed) -> None:
    """No image's prior is near the truth: the initial pair's focal search is what holds the model together."""
    assert zoomed.ours.num_registered == 12
    assert zoomed.num_ours_models == 1
    assert zoomed.ours.num_registered >= zoomed.stock.num_registered
    # At 400 px SIFT sees the zoomed content at 70 % of its native detail; both mappers' worst
    # focal error on milder zooms (1/0.35 to 2x, where stock registers all) is 1.7-2.4 % here.
    worst = max(row.focal_error for row in zoomed.ours.images)
    assert worst < 0.03, f"worst focal error {100 * worst:.2f} %"
    assert zoomed.ours.summary()["focal_error_median"] < 0.01
