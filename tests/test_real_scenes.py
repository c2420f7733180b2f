"""Mapping real photos: fountain-P11 at a reduced size, our mapper beside stock pycolmap.

Both mappers run on copies of one database per scene (SIFT at ``SIZE`` px on the CPU,
exhaustive matching) and are evaluated against the Strecha ground truth, so the only
difference measured is the mapping. Two scenes:

- fountain-P11 as it is (no EXIF: every focal length unknown, prior 1.2·max(w, h) = 1.34×
  the truth);
- the same with its odd-numbered images centre-cropped to half size: their focal length in
  pixels is unchanged, so their prior is 0.67× the truth, off by 2× from the full images'.

The scene definitions, the cropping and the mapper runs are those of
``scripts/bench_mapping.py``, so the test and the benchmark measure the same thing.
"""

from __future__ import annotations

import importlib.util
import shutil
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import cv2
import pycolmap
import pytest

from p35p_sfm.evaluate import Evaluation, evaluate_model, load_ground_truth
from p35p_sfm.events import ImageRegistered

pycolmap.logging.minloglevel = 2
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SIZE = 400  # longest side SIFT sees: about 0.7 s per image on this machine
THREADS = 2


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_mapping", ROOT / "scripts" / "bench_mapping.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load_bench()
FOUNTAIN = bench.data_root() / "fountain-P11"


def _line(name: str, evaluation: Evaluation) -> str:
    s = evaluation.summary()
    return (
        f"{name:>6}: {evaluation.num_registered}/{evaluation.num_ground_truth} registered, "
        f"rotation median {s['rotation_error_deg_median']:.3f}° max {s['rotation_error_deg_max']:.3f}°, "
        f"centre median {1000 * s['center_error_median']:.1f} mm max {1000 * s['center_error_max']:.1f} mm, "
        f"focal median {100 * s['focal_error_median']:.2f} % max {100 * s['focal_error_max']:.2f} %"
    )


def _map_both(label: str, image_dir: Path, truth: pycolmap.Reconstruction, work: Path) -> SimpleNamespace:
    """One database for ``image_dir``, then ours and stock on copies of it, both evaluated."""
    database = work / "database.db"
    bench.build_database(image_dir, database, SIZE, THREADS)
    shutil.copyfile(database, work / "ours.db")
    shutil.copyfile(database, work / "stock.db")
    events: list = []
    ours, ours_wall, _ = bench.run_ours(work / "ours.db", THREADS, observers=[events.append])
    stock, stock_wall, _ = bench.run_stock(work / "stock.db", image_dir, work / "stock_sparse", THREADS)
    assert ours, "our mapper built no model"
    assert stock, "stock pycolmap built no model"
    result = SimpleNamespace(
        ours=evaluate_model(ours[0], truth),
        stock=evaluate_model(stock[0], truth),
        num_ours_models=len(ours),
        estimators=Counter(e.estimator for e in events if isinstance(e, ImageRegistered)),
    )
    print(f"\n{label} at {SIZE} px: mapping ours {ours_wall:.1f} s, stock {stock_wall:.1f} s")
    print(_line("ours", result.ours))
    print(_line("stock", result.stock))
    return result


@pytest.fixture(scope="module")
def fountain_images() -> Path:
    images = FOUNTAIN / "images"
    if not images.is_dir() or not (FOUNTAIN / "gt_dense_cameras").is_dir():
        pytest.skip(f"fountain-P11 not found: looked for {images} and {FOUNTAIN / 'gt_dense_cameras'} "
                    "(set P35P_DATA to the datasets folder)")
    return images


@pytest.fixture(scope="module")
def fountain(fountain_images: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    return _map_both("fountain-P11", fountain_images, load_ground_truth(FOUNTAIN), tmp_path_factory.mktemp("fountain"))


@pytest.fixture(scope="module")
def cropped(fountain_images: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    work = tmp_path_factory.mktemp("fountain-cropped")
    names = bench.write_cropped_images(fountain_images, work / "images")
    assert len(names) == 5
    uncropped = load_ground_truth(FOUNTAIN)
    truth = bench.crop_ground_truth(uncropped, names)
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
