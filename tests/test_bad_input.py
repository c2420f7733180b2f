"""Bad input through the CLI, and nothing lost when a run is killed.

Bad input (to reconstruct / register / evaluate / view / the config): unusable files are
skipped with a warning naming them and the rest reconstructs; odd but valid images (grayscale,
16-bit, CMYK, EXIF-rotated, huge, duplicated) are handled; photos of another scene end in a
model of their own or unregistered; a broken model directory or config is an error naming the
missing piece or the key.

Nothing lost: ``p35p-sfm reconstruct`` is stopped with SIGINT and SIGKILL during features,
matching, mapping and writing (a small driver pauses the run inside each stage, so the signal
lands there every time); the previous run's ``sparse/`` and ``summary.json`` stay
byte-identical, and the same command run again goes on from the database and completes.

The scenes are rendered (640×480, SIFT at full size, two threads); the whole file takes
about a minute and a half on two cores.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

import p35p_sfm
from p35p_sfm.cli import main
from p35p_sfm.config import Config
from p35p_sfm.errors import PipelineError
from p35p_sfm.io import atomic_outputs, load_model, recover_interrupted
from p35p_sfm.synthetic import render_scene_images

ROOT = Path(__file__).resolve().parents[1]
# SIFT at the images' own size (640×480), two threads: other jobs share the machine.
SETTINGS = ["--max-image-size", "640", "--set", "features.num_threads=2", "--set", "matching.num_threads=2"]
HAS_REGISTER_SECTION = hasattr(Config(), "register")

try:
    from PIL import Image as PILImage  # not a dependency of ours (matplotlib brings it): CMYK and EXIF
except ImportError:  # pragma: no cover
    PILImage = None


def _render(directory: Path, num_images: int, seed: int) -> list[Path]:
    """A rendered scene of ``num_images`` 640×480 PNGs (150 points: patches SIFT matches well at this size)."""
    render_scene_images(directory, num_images=num_images, width=640, height=480, num_points3D=150, seed=seed)
    return sorted(directory.glob("*.png"))


@contextlib.contextmanager
def _logged() -> Iterator[list[logging.LogRecord]]:
    """The records of the ``p35p_sfm`` loggers (INFO and up) while the block runs."""
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.INFO)
    handler.emit = records.append  # type: ignore[method-assign]
    logger = logging.getLogger("p35p_sfm")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield records
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _warnings(records: list[logging.LogRecord]) -> list[str]:
    return [r.getMessage() for r in records if r.levelno >= logging.WARNING]


def _hashes(*paths: Path) -> dict[str, str]:
    """sha256 of every file below ``paths`` (files or directories), by path."""
    files = sorted(f for p in paths for f in ([p] if p.is_file() else p.rglob("*")) if f.is_file())
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def _registered_names(model_dir: Path) -> set[str]:
    model = load_model(model_dir)
    return {model.images[i].name for i in model.reg_image_ids()}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six rendered images of one scene."""
    directory = tmp_path_factory.mktemp("scene") / "images"
    _render(directory, 6, seed=0)
    return directory


@pytest.fixture(scope="module")
def previous_run(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete reconstruction of ``scene``: database.db, sparse/0, summary.json."""
    out = tmp_path_factory.mktemp("previous") / "out"
    assert main(["reconstruct", str(scene), str(out), *SETTINGS]) == 0
    assert json.loads((out / "summary.json").read_text())["num_registered"] == 6
    return out


# =========================================================================== bad images

BAD_FILES = {  # name → what is wrong with it (the warning must name the file)
    "x_truncated.jpg": "not a readable image",
    "x_truncated.png": "not a readable image",
    "x_corrupt.jpg": "not a readable image",
    "x_empty.jpg": "empty file",
    "x_tiny.png": "too small",
    "x_notes.txt": "not a readable image",
}


@pytest.fixture(scope="module")
def mixed_run(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One folder holding every kind of odd image, reconstructed once.

    Good ones (all of the same scene): two plain PNGs, a grayscale PNG, a 16-bit PNG, a CMYK
    JPEG, a JPEG with EXIF orientation 6 (pixels stored unrotated), and byte copies of two of
    them. Bad ones: see BAD_FILES.
    """
    base = tmp_path_factory.mktemp("mixed")
    images, out = base / "images", base / "out"
    images.mkdir()
    src = sorted(scene.glob("*.png"))
    shutil.copy(src[0], images / "a_plain.png")
    shutil.copy(src[1], images / "b_plain.png")
    bgr = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in src]
    assert cv2.imwrite(str(images / "c_gray.png"), cv2.cvtColor(bgr[2], cv2.COLOR_BGR2GRAY))
    assert cv2.imwrite(str(images / "d_16bit.png"), bgr[3].astype(np.uint16) * 257)
    if PILImage is not None:
        PILImage.open(src[4]).convert("CMYK").save(images / "e_cmyk.jpg", quality=95)
        exif = PILImage.Exif()
        exif[0x0112] = 6  # Orientation: rotate 90° clockwise to display
        PILImage.open(src[5]).convert("RGB").save(images / "f_exif_rotated.jpg", quality=95, exif=exif)
    else:  # pragma: no cover
        shutil.copy(src[4], images / "e_plain.png")
        shutil.copy(src[5], images / "f_plain.png")
    shutil.copy(images / "a_plain.png", images / "g_copy_of_a.png")
    shutil.copy(images / "c_gray.png", images / "h_copy_of_c.png")
    jpeg = cv2.imencode(".jpg", bgr[0])[1].tobytes()
    png = cv2.imencode(".png", bgr[0])[1].tobytes()
    (images / "x_truncated.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    (images / "x_truncated.png").write_bytes(png[: len(png) // 2])
    noise = np.random.default_rng(0).integers(0, 256, 20_000, dtype=np.uint8).tobytes()
    (images / "x_corrupt.jpg").write_bytes(jpeg[:300] + noise)
    (images / "x_empty.jpg").write_bytes(b"")
    assert cv2.imwrite(str(images / "x_tiny.png"), bgr[0][:16, :16])
    (images / "x_notes.txt").write_text("a note left in the photo folder\n")

    with _logged() as records:
        code = main(["reconstruct", str(images), str(out), *SETTINGS])
    summary = json.loads((out / "summary.json").read_text()) if code == 0 else None
    return {"code": code, "warnings": _warnings(records), "summary": summary, "out": out, "images": images}


def test_unusable_files_are_skipped_with_a_warning_naming_each(mixed_run: dict) -> None:
    assert mixed_run["code"] == 0
    for name, reason in BAD_FILES.items():
        named = [w for w in mixed_run["warnings"] if name in w]
        assert named, f"no warning names {name}: {mixed_run['warnings']}"
        assert reason in named[0]
    # They are listed in the summary too, and never reach the database.
    assert mixed_run["summary"]["skipped"] == sorted(BAD_FILES)
    with pycolmap.Database.open(mixed_run["out"] / "database.db") as db:
        assert not {image.name for image in db.read_all_images()} & set(BAD_FILES)


def test_the_rest_reconstructs_including_gray_16bit_cmyk_exif(mixed_run: dict) -> None:
    summary = mixed_run["summary"]
    good = sorted(p.name for p in mixed_run["images"].iterdir() if p.name not in BAD_FILES)
    assert len(good) == 8
    assert summary["num_images"] == 8
    assert len(summary["models"]) == 1
    assert sorted(image["name"] for image in summary["models"][0]["images"]) == good
    assert summary["unregistered"] == []


@pytest.mark.skipif(PILImage is None, reason="Pillow is needed to write EXIF tags")
def test_exif_orientation_is_ignored_like_colmap(mixed_run: dict) -> None:
    """pycolmap reads pixels as stored and ignores the EXIF Orientation tag: the camera of the
    rotated JPEG is 640×480 (not 480×640) and its pose is that of the stored picture."""
    model = load_model(mixed_run["out"] / "sparse" / "0")
    image = model.find_image_with_name("f_exif_rotated.jpg")
    camera = model.cameras[image.camera_id]
    assert (camera.width, camera.height) == (640, 480)
    # Same scene as the plain images: it shares many points with them.
    assert image.num_points3D > 20


def test_byte_copies_get_the_pose_of_their_original(mixed_run: dict) -> None:
    model = load_model(mixed_run["out"] / "sparse" / "0")
    for copy, original in (("g_copy_of_a.png", "a_plain.png"), ("h_copy_of_c.png", "c_gray.png")):
        a, b = model.find_image_with_name(copy), model.find_image_with_name(original)
        angle = np.degrees(a.cam_from_world().rotation.angle_to(b.cam_from_world().rotation))
        spread = np.ptp([model.images[i].projection_center() for i in model.reg_image_ids()], axis=0).max()
        assert angle < 0.5
        assert np.linalg.norm(a.projection_center() - b.projection_center()) < 0.01 * spread
        focal_a = model.cameras[a.camera_id].mean_focal_length()
        focal_b = model.cameras[b.camera_id].mean_focal_length()
        assert abs(focal_a / focal_b - 1) < 0.02


def test_two_unrelated_scenes_and_a_stray_photo(scene: Path, tmp_path: Path) -> None:
    """Scene A (6 images), scene B (4), one photo of scene C: no model mixes scenes; the stray is unregistered."""
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    for path in sorted(scene.glob("*.png")):
        shutil.copy(path, images / f"A_{path.name}")
    for seed, prefix, count in ((1, "B", 4), (2, "C", 1)):
        for path in _render(tmp_path / prefix, count, seed=seed):
            shutil.copy(path, images / f"{prefix}_{path.name}")
    assert main(["reconstruct", str(images), str(out), *SETTINGS]) == 0
    summary = json.loads((out / "summary.json").read_text())
    scenes_of_models = []
    for model in summary["models"]:
        scenes_of_models.append({image["name"][0] for image in model["images"]})
    assert all(len(scenes) == 1 for scenes in scenes_of_models), scenes_of_models
    registered = {image["name"] for model in summary["models"] for image in model["images"]}
    assert {f"A_{p.name}" for p in scene.glob("*.png")} <= registered
    assert [name for name in summary["unregistered"] if name.startswith("C_")] == ["C_camera000001_frame000000.png"]
    assert set(summary["unregistered"]) | registered == {p.name for p in images.iterdir()}
    # Each model on disk is one of the scenes.
    for k, scenes in enumerate(scenes_of_models):
        assert {name[0] for name in _registered_names(out / "sparse" / str(k))} == scenes


def test_huge_image_is_downscaled_for_sift(scene: Path, previous_run: Path, tmp_path: Path) -> None:
    """A 12000×8000 JPEG (96 Mpixel) among five 640×480 images: SIFT sees it at max_image_size,
    its keypoints are in full-size pixels, and the run stays far below what SIFT at full size
    would take (several GB). In a subprocess, to measure its peak memory."""
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    src = sorted(scene.glob("*.png"))
    for path in src[:5]:
        shutil.copy(path, images / path.name)
    # The sixth image upscaled 18.75× and cropped to 12000×8000 (still a centred pinhole view).
    big = cv2.resize(cv2.imread(str(src[5])), (12000, 9000), interpolation=cv2.INTER_LINEAR)[500:8500]
    assert cv2.imwrite(str(images / "huge.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    del big
    proc = _run_cli(["reconstruct", str(images), str(out), *SETTINGS])
    assert proc.returncode == 0, proc.stderr[-3000:]
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # the largest child so far
    assert peak_kb < 2_500_000, f"peak memory {peak_kb / 1e6:.1f} GB"
    summary = json.loads((out / "summary.json").read_text())
    entry = [image for model in summary["models"] for image in model["images"] if image["name"] == "huge.jpg"]
    assert entry or "huge.jpg" in summary["unregistered"]
    with pycolmap.Database.open(out / "database.db") as db:
        image = next(image for image in db.read_all_images() if image.name == "huge.jpg")
        camera = db.read_camera(image.camera_id)
        keypoints = db.read_keypoints(image.image_id)
    assert (camera.width, camera.height) == (12000, 8000)
    assert 100 < len(keypoints) <= 8192
    assert keypoints[:, 0].max() > 6000  # full-size pixel coordinates
    if entry:
        # Registered: its focal is the sixth image's times 18.75, in full-size pixels.
        sixth = next(
            i
            for i in json.loads((previous_run / "summary.json").read_text())["models"][0]["images"]
            if i["name"] == src[5].name
        )
        assert abs(entry[0]["focal_length"] / (18.75 * sixth["focal_length"]) - 1) < 0.05


# =========================================================================== model directories


@pytest.fixture
def broken_models(previous_run: Path, tmp_path: Path) -> dict[str, Path]:
    """Copies of the previous run's model: binary without points3D.bin, text, text without images.txt."""
    binary = previous_run / "sparse" / "0"
    models = {}
    models["no_points3D"] = shutil.copytree(binary, tmp_path / "no_points3D")
    (models["no_points3D"] / "points3D.bin").unlink()
    models["text"] = tmp_path / "text"
    models["text"].mkdir()
    pycolmap.Reconstruction(binary).write_text(models["text"])
    models["text_no_images"] = shutil.copytree(models["text"], tmp_path / "text_no_images")
    (models["text_no_images"] / "images.txt").unlink()
    return models


@pytest.mark.parametrize("broken, missing", [("no_points3D", "points3D.bin"), ("text_no_images", "images.txt")])
def test_incomplete_model_is_an_error_naming_the_missing_file(
    broken_models: dict[str, Path], previous_run: Path, tmp_path: Path, broken: str, missing: str, capsys
) -> None:
    model_dir = broken_models[broken]
    commands = {
        "evaluate": ["evaluate", str(model_dir), "--ground-truth", str(previous_run / "sparse" / "0")],
        "view": ["view", str(model_dir), "--rrd", str(tmp_path / "model.rrd")],
        # register reads the model before anything else: the error comes first, Config or not.
        "register": ["register", str(model_dir), str(previous_run / "sparse"), "--output", str(tmp_path / "reg")],
    }
    for name, argv in commands.items():
        assert main(argv) == 1, name
        err = capsys.readouterr().err
        assert f"{missing} missing" in err and str(model_dir) in err, (name, err)
        assert "Traceback" not in err
    assert not (tmp_path / "model.rrd").exists() and not (tmp_path / "reg").exists()
    # Evaluating against such a ground truth names it too.
    assert main(["evaluate", str(previous_run / "sparse" / "0"), "--ground-truth", str(model_dir)]) == 1
    assert f"{missing} missing" in capsys.readouterr().err


def test_register_never_replaces_a_model_or_a_reconstruction(previous_run: Path, tmp_path: Path, capsys) -> None:
    """`register` replaces OUT/sparse as a whole: an input model below it, or a reconstruction
    in OUT (its other models, its summary), is refused before any work, and left byte-identical."""
    model_dir = previous_run / "sparse" / "0"
    other = tmp_path / "other"
    shutil.copytree(model_dir, other / "sparse" / "1")  # the input model as OUT/sparse/1
    cases = {
        "input model below OUT/sparse": (other / "sparse" / "1", other, "would overwrite the input model"),
        "OUT holds a reconstruction": (other / "sparse" / "1", previous_run, "holds a reconstruction"),
    }
    for case, (model, out, message) in cases.items():
        before = _hashes(model, out)
        argv = ["register", str(model), str(previous_run.parent), "--output", str(out)]
        assert main(argv) == 1, case
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (case, err)
        assert _hashes(model, out) == before, case


def test_text_model_works_for_evaluate_and_view(
    broken_models: dict[str, Path], previous_run: Path, tmp_path: Path
) -> None:
    text = broken_models["text"]
    report = tmp_path / "eval.json"
    assert (
        main(["evaluate", str(text), "--ground-truth", str(previous_run / "sparse" / "0"), "--json", str(report)]) == 0
    )
    evaluation = json.loads(report.read_text())
    assert evaluation["num_registered"] == 6 and evaluation["rotation_error_deg_max"] < 0.01
    assert main(["view", str(text), "--rrd", str(tmp_path / "text.rrd")]) == 0
    assert (tmp_path / "text.rrd").stat().st_size > 1000


def _leave_one_out(model_dir: Path, left_out: str) -> pycolmap.Reconstruction:
    model = load_model(model_dir)
    model.deregister_frame(model.find_image_with_name(left_out).frame_id)
    return model


@pytest.mark.parametrize("new_name", [None, "photo with  spaces.png"])
def test_register_works_from_a_text_model(
    broken_models: dict[str, Path], scene: Path, tmp_path: Path, new_name: str | None
) -> None:
    """register_images on a text model without its image (the API: the CLI's [register] section
    may not exist yet); also under a new name with whitespace (pycolmap's pair lists split names
    on it)."""
    from p35p_sfm.features import FeaturesConfig
    from p35p_sfm.register import register_images, write_outputs

    left_out = sorted(scene.glob("*.png"))[5]
    new = left_out
    if new_name is not None:
        new = tmp_path / "new" / new_name
        new.parent.mkdir()
        shutil.copyfile(left_out, new)
    text = tmp_path / "text_minus_one"
    text.mkdir()
    _leave_one_out(broken_models["text"], left_out.name).write_text(text)
    before = _hashes(text)
    result = register_images(
        load_model(text), None, [new], model_image_dir=scene, features=FeaturesConfig(max_image_size=640, num_threads=2)
    )
    assert result.images[0].registered, result.images[0].reason
    write_outputs(result, tmp_path / "out")
    expected = {p.name for p in scene.glob("*.png")} - {left_out.name} | {new.name}
    assert _registered_names(tmp_path / "out" / "sparse" / "0") == expected
    assert _hashes(text) == before  # the input model is left byte-identical


@pytest.mark.skipif(not HAS_REGISTER_SECTION, reason="Config has no [register] section yet")
def test_register_command_from_a_text_model_with_bad_new_images(
    broken_models: dict[str, Path], scene: Path, tmp_path: Path
) -> None:
    """`p35p-sfm register` from a text model: the left-out image registers; a truncated JPEG, an
    empty file and a photo of another scene are reported not registered, with a reason each."""
    new = sorted(scene.glob("*.png"))[5]
    text = tmp_path / "text_minus_one"
    text.mkdir()
    _leave_one_out(broken_models["text"], new.name).write_text(text)
    before = _hashes(text)
    bad = tmp_path / "bad"
    bad.mkdir()
    jpeg = cv2.imencode(".jpg", cv2.imread(str(new)))[1].tobytes()
    (bad / "truncated.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    (bad / "empty.jpg").write_bytes(b"")
    stray = _render(tmp_path / "other_scene", 1, seed=2)[0]
    argv = [
        "register",
        str(text),
        str(new),
        str(bad),
        str(stray),
        "--output",
        str(tmp_path / "out"),
        "--model-images",
        str(scene),
        *SETTINGS,
    ]
    with _logged() as records:
        assert main(argv) == 0
    report = {image["name"]: image for image in json.loads((tmp_path / "out" / "register.json").read_text())["images"]}
    assert report[new.name]["registered"], report[new.name]["reason"]
    for name in ("truncated.jpg", "empty.jpg", stray.name):
        assert not report[name]["registered"] and report[name]["reason"], report[name]
    warnings = _warnings(records)
    assert any("truncated.jpg" in w for w in warnings) and any("empty.jpg" in w for w in warnings)
    assert _registered_names(tmp_path / "out" / "sparse" / "0") == {p.name for p in scene.glob("*.png")}
    assert _hashes(text) == before


def test_model_images_missing_on_disk(previous_run: Path, scene: Path, tmp_path: Path, capsys) -> None:
    """evaluate needs no images; view warns (or fails for a missing folder); register fails naming them."""
    from p35p_sfm.register import register_images

    model_dir = previous_run / "sparse" / "0"
    elsewhere = tmp_path / "moved"
    elsewhere.mkdir()
    assert main(["evaluate", str(model_dir), "--ground-truth", str(model_dir)]) == 0
    capsys.readouterr()

    with _logged() as records:
        assert main(["view", str(model_dir), "--rrd", str(tmp_path / "a.rrd"), "--images", str(elsewhere)]) == 0
    assert any("6 of 6 model images are not in" in w and str(elsewhere) in w for w in _warnings(records))
    assert main(["view", str(model_dir), "--rrd", str(tmp_path / "b.rrd"), "--images", str(tmp_path / "nowhere")]) == 1
    assert f"image folder not found: {tmp_path / 'nowhere'}" in capsys.readouterr().err
    assert not (tmp_path / "b.rrd").exists()

    new = sorted(scene.glob("*.png"))[5]
    model = _leave_one_out(model_dir, new.name)
    with pytest.raises(PipelineError, match=r"5 of the model's 5 images are not in .*moved \(e\.g\. camera"):
        register_images(model, None, [new], model_image_dir=elsewhere)
    if HAS_REGISTER_SECTION:  # the same through the command (the model holds all six images here)
        renamed = shutil.copy(new, tmp_path / "new.png")
        argv = ["register", str(model_dir), str(renamed), "--output", str(tmp_path / "reg"), *SETTINGS]
        assert main([*argv, "--model-images", str(elsewhere)]) == 1
        assert f"6 of the model's 6 images are not in {elsewhere}" in capsys.readouterr().err
        assert main([*argv, "--model-images", str(tmp_path / "nowhere")]) == 1
        assert f"model image folder not found: {tmp_path / 'nowhere'}" in capsys.readouterr().err
        assert not (tmp_path / "reg").exists()


# =========================================================================== config


def test_config_errors_name_the_key_before_any_work(scene: Path, tmp_path: Path, capsys) -> None:
    """Complements test_cli: unknown key and section in a file, wrong types on the command line,
    for reconstruct and register; nothing is created, not even for a missing image folder."""
    out = tmp_path / "out"
    bad_files = {
        "[features]\nmax_image_sise = 800\n": ("features.max_image_sise", "did you mean 'max_image_size'"),
        "[feature]\nmax_image_size = 800\n": ("unknown section [feature]", "did you mean 'features'"),
        "[mapper]\nmultiple_models = 'yes'\n": ("mapper.multiple_models", "true or false"),
        "[features]\nmax_image_size = 0\n": ("max_image_size must be at least 1", "[features]"),
        "[features\n": ("cannot read config file", ""),
    }
    for text, expected in bad_files.items():
        config = tmp_path / "bad.toml"
        config.write_text(text)
        for argv in (
            ["reconstruct", str(scene), str(out), "--config", str(config)],
            ["reconstruct", str(tmp_path / "no_images"), str(out), "--config", str(config)],
            ["register", str(tmp_path / "no_model"), str(scene), "--output", str(out), "--config", str(config)],
        ):
            assert main(argv) == 1, (text, argv)
            err = capsys.readouterr().err
            assert all(part in err for part in expected), (text, err)
            assert "not found" not in err  # the config is checked before the folders
    for override, expected in (
        ("features.max_image_size=big", "features.max_image_size must be an integer"),
        ("matching.method=fastest", "matching.method must be one of"),
        ("features.camera_model=NO_SUCH_MODEL", "camera_model 'NO_SUCH_MODEL'"),
        ("mapper.seed=1.5", "mapper.seed"),
        ("features=1", "not of the form section.key=value"),
    ):
        assert main(["reconstruct", str(scene), str(out), "--set", override]) == 1, override
        assert expected in capsys.readouterr().err, override
    assert not out.exists()
    assert [p.name for p in scene.iterdir() if not p.name.endswith(".png")] == []


# =========================================================================== nothing lost

DRIVER = r'''
"""Runs `p35p-sfm ARGS`, pausing inside the stage named by P35P_TEST_PAUSE_AT (after the given
call returned) with a marker file touched, so that a test can send a signal right there."""
import os
import sys
import time
from pathlib import Path

import pycolmap

import p35p_sfm.export
import p35p_sfm.pipeline

stage = os.environ.get("P35P_TEST_PAUSE_AT", "")
marker = Path(os.environ.get("P35P_TEST_MARKER", "/nonexistent"))


def pause_after(owner, name):
    real = getattr(owner, name)

    def paused(*args, **kwargs):
        result = real(*args, **kwargs)
        marker.touch()
        time.sleep(300)
        return result

    setattr(owner, name, paused)


# features: the first chunk of images (4 with one thread) has its features in the database.
# matching: all pairs matched and verified, the step not returned yet.
# mapping: the models are built in memory, nothing written.
# writing: model 0 and its points.ply are in the temporary sparse directory.
hooks = {
    "features": (pycolmap, "extract_features"),
    "matching": (pycolmap, "verify_matches"),
    "mapping": (p35p_sfm.pipeline, "run_mapper"),
    "writing": (p35p_sfm.export, "write_point_cloud"),
}
if stage:
    pause_after(*hooks[stage])

from p35p_sfm.cli import main

sys.exit(main(sys.argv[1:]))
'''


# Subprocesses import the p35p_sfm this test imported (installed, or the source tree with
# its built core), and start there: `python -m` puts the working directory first on sys.path.
PACKAGE_PARENT = Path(p35p_sfm.__file__).resolve().parents[1]


def _interruptible() -> None:
    """Run in each child before exec: Ctrl-C at its default. A test run started in the background
    by a non-interactive shell ignores SIGINT, and children inherit an ignored signal, so the
    CLI under test would never see the Ctrl-C these tests send."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(PACKAGE_PARENT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _run_cli(argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        preexec_fn=_interruptible,
        args=[sys.executable, "-m", "p35p_sfm.cli", *argv],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=PACKAGE_PARENT,
    )


def _interrupt_at(stage: str, signum: int, argv: list[str], work: Path) -> subprocess.CompletedProcess:
    """Run the CLI through the driver, wait until it pauses inside ``stage``, send ``signum``."""
    driver = work / "driver.py"
    driver.write_text(DRIVER)
    marker = work / f"paused-{stage}"
    marker.unlink(missing_ok=True)
    env = {**_env(), "P35P_TEST_PAUSE_AT": stage, "P35P_TEST_MARKER": str(marker)}
    proc = subprocess.Popen(
        preexec_fn=_interruptible,
        args=[sys.executable, str(driver), *argv],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=PACKAGE_PARENT,
    )
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            if proc.poll() is not None:
                out, err = proc.communicate()
                pytest.fail(f"the run ended (exit {proc.returncode}) before reaching {stage}:\n{err[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"the run did not reach {stage} in 120 s")
            time.sleep(0.02)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _stale_temporaries(out: Path) -> list[str]:
    return sorted(
        p.name for p in out.iterdir() if p.name.startswith(".") and (".tmp" in p.name or p.name.endswith(".old"))
    )


def _images_with_features(database: Path) -> int:
    with pycolmap.Database.open(database) as db:
        return sum(
            db.exists_keypoints(i.image_id) and db.num_keypoints_for_image(i.image_id) > 0 for i in db.read_all_images()
        )


@pytest.mark.parametrize(
    "signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"]
)
def test_killed_at_every_stage_previous_output_intact_then_resumes(
    signum: int, scene: Path, previous_run: Path, tmp_path: Path
) -> None:
    """The previous run's sparse/ and summary.json are in OUT (its database is not: the work is
    redone). The run is killed in features, matching, mapping and writing, one run after the
    other; each time the previous output is byte-identical and readable, and each run goes on
    from the database the killed ones left. Finally the same command completes."""
    out = tmp_path / "out"
    out.mkdir()
    shutil.copytree(previous_run / "sparse", out / "sparse")
    shutil.copy(previous_run / "summary.json", out / "summary.json")
    previous = _hashes(out / "sparse", out / "summary.json")
    # One feature thread: features come in chunks of 4 images, so the first kill falls mid-way.
    argv = ["reconstruct", str(scene), str(out), *SETTINGS, "--set", "features.num_threads=1"]
    features_before = []
    for stage in ("features", "matching", "mapping", "writing"):
        proc = _interrupt_at(stage, signum, argv, tmp_path)
        if signum != signal.SIGKILL:
            expected = 128 + signal.SIGTERM if signum == signal.SIGTERM else 130
            assert proc.returncode == expected, (stage, proc.stderr[-3000:])
            assert "interrupted; outputs written so far are intact" in proc.stderr
            assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
            assert _stale_temporaries(out) == [], stage
        else:
            assert proc.returncode == -signal.SIGKILL
        assert _hashes(out / "sparse", out / "summary.json") == previous, f"previous output changed at {stage}"
        assert _registered_names(out / "sparse" / "0") == {p.name for p in scene.glob("*.png")}
        assert json.loads((out / "summary.json").read_text())["num_registered"] == 6
        features_before.append(_images_with_features(out / "database.db"))
    # Features of the first chunk survived the first kill; the later runs extracted the rest.
    assert features_before == [4, 6, 6, 6]
    if signum == signal.SIGKILL:
        assert _stale_temporaries(out)  # the killed writer left its temporary sparse/ behind

    with _logged() as records:
        assert main(argv) == 0
    messages = [r.getMessage() for r in records]
    assert any("reusing features of 6 images" in m for m in messages), messages
    assert any("all 15 image pairs already matched" in m for m in messages), messages
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_registered"] == 6 and summary["timings"]["features"] < 5
    assert _registered_names(out / "sparse" / "0") == {p.name for p in scene.glob("*.png")}
    assert (out / "sparse" / "0" / "points.ply").is_file()
    assert _stale_temporaries(out) == []  # tidied up after the killed writer


def test_ctrl_c_in_a_first_run_keeps_the_features_done(scene: Path, tmp_path: Path) -> None:
    """A new output folder interrupted during features keeps its database (and nothing else);
    the same command then reuses those features. (A run stopped before any image has features,
    or failing for bad input, leaves no folder behind: test_cli.)"""
    out = tmp_path / "fresh"
    argv = ["reconstruct", str(scene), str(out), *SETTINGS, "--set", "features.num_threads=1"]
    proc = _interrupt_at("features", signal.SIGINT, argv, tmp_path)
    assert proc.returncode == 130 and "Traceback" not in proc.stderr
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith("database.db")) == []
    assert _images_with_features(out / "database.db") == 4
    with _logged() as records:
        assert main(argv) == 0
    assert any("reusing features of 4 images" in r.getMessage() for r in records)


def test_ctrl_c_inside_native_feature_extraction(scene: Path, previous_run: Path, tmp_path: Path) -> None:
    """A real SIGINT while pycolmap extracts features (C++ threads, no pause hook): the run stops
    with the message and exit code 130, no traceback; the previous output is intact;
    a --rerun recording of the earlier run is not replaced by a partial one."""
    out = tmp_path / "out"
    shutil.copytree(previous_run, out)
    (out / "database.db").unlink()  # so that features are extracted again
    (out / "run.rrd").write_bytes(b"the recording of an earlier run")
    previous = _hashes(out / "sparse", out / "summary.json", out / "run.rrd")
    argv = ["reconstruct", str(scene), str(out), *SETTINGS, "--rerun", str(out / "run.rrd")]
    proc = subprocess.Popen(
        preexec_fn=_interruptible,
        args=[sys.executable, "-m", "p35p_sfm.cli", *argv],
        env=_env(),
        cwd=PACKAGE_PARENT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "database.db").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(0.5)  # into the extraction
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)  # guards against a hang only
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted; outputs written so far are intact" in err
    assert "Traceback" not in err
    assert _hashes(out / "sparse", out / "summary.json", out / "run.rrd") == previous
    assert _stale_temporaries(out) == []


def test_sigkill_inside_native_feature_extraction_then_resume(scene: Path, tmp_path: Path) -> None:
    """SIGKILL at an arbitrary moment of pycolmap's extraction (perhaps mid-transaction): the
    SQLite database stays usable and the same command completes, reusing what was stored."""
    out = tmp_path / "out"
    argv = ["reconstruct", str(scene), str(out), *SETTINGS]
    proc = subprocess.Popen(
        preexec_fn=_interruptible,
        args=[sys.executable, "-m", "p35p_sfm.cli", *argv],
        env=_env(),
        cwd=PACKAGE_PARENT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "database.db").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(1.0)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.kill()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (out / "sparse").exists() and not (out / "summary.json").exists()
    assert main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["num_registered"] == 6


def test_ctrl_c_during_the_final_renames_is_held_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT arriving while a model set and its summary are renamed into place waits until
    both are: the pair is always consistent. Then the KeyboardInterrupt comes."""
    (tmp_path / "sparse").mkdir()
    (tmp_path / "sparse" / "old").write_text("old")
    (tmp_path / "summary.json").write_text("old")
    real_rename = Path.rename

    def rename_and_interrupt(self: Path, target: Path) -> Path:
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C right in the middle of the commit
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename_and_interrupt)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # see _interruptible
    with pytest.raises(KeyboardInterrupt):
        with atomic_outputs() as outputs:
            (outputs.path(tmp_path / "sparse", directory=True) / "new").write_text("new")
            outputs.path(tmp_path / "summary.json").write_text("new")
    monkeypatch.undo()
    signal.signal(signal.SIGINT, previous)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse", "summary.json"]
    assert (tmp_path / "sparse" / "new").read_text() == "new" and (tmp_path / "summary.json").read_text() == "new"


def test_recovery_after_a_kill_between_the_two_renames(tmp_path: Path) -> None:
    """SIGKILL after `sparse → .sparse.old` but before `.sparse.X.tmp → sparse`: the next run puts
    the previous sparse/ back before anything else, and drops the stale temporaries."""
    (tmp_path / ".sparse.old").mkdir()
    (tmp_path / ".sparse.old" / "cameras.bin").write_text("previous")
    (tmp_path / ".sparse.abc123.tmp").mkdir()
    (tmp_path / ".summary.xyz789.tmp.json").write_text("{")
    recover_interrupted(tmp_path / "sparse")
    recover_interrupted(tmp_path / "summary.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]
    assert (tmp_path / "sparse" / "cameras.bin").read_text() == "previous"


def test_every_output_goes_through_atomic_writes() -> None:
    """No module of the package writes a user-visible file directly: writes go through p35p_sfm.io
    (temporaries, scratch directories and the SQLite database excepted, each listed here)."""
    import re

    allowed = {  # (module, how the line starts)
        ("working_database.py", "shutil.copyfile(database_path, copy)"),  # into the scratch directory
        ("working_database.py", "shutil.copyfile(wal, "),  # into the scratch directory
        ("matching.py", "index.write(path)"),  # a vocabulary in the scratch directory
        ("matching.py", "pairs_path.write_text("),  # scratch directory
        ("parallel.py", "shutil.copyfile(snapshot, database)"),  # a task's scratch database
        # A cluster's models and cluster.json go into a scratch folder renamed into place whole.
        ("parallel.py", '(scratch / "cluster.json").write_text('),
        ("parallel.py", "model.write(scratch / "),
        ("pipeline.py", "shutil.copyfile(database_path, copy)"),  # the mapper's scratch database
        ("foreign_database.py", "pairs_path.write_text("),  # scratch directory
        ("cli.py", "tqdm.write("),  # a log line to stderr
    }
    writes = re.compile(
        r"\.write_text\(|\.write_bytes\(|open\([^)]*['\"][wa]|\.savefig\(|imwrite\(|np\.save|"
        r"copyfile\(|copytree\(|\.write\(|write_point_cloud\(|\.write_text_atomic"
    )
    found = set()
    for path in sorted((ROOT / "p35p_sfm").rglob("*.py")):
        if path.name == "io.py":
            continue
        for line in path.read_text().splitlines():
            code = line.split("#")[0].strip()
            if writes.search(code) and not code.startswith(("def ", "from ", "import ")):
                found.add((path.name, code))
    # Each remaining write is into a path handed out by atomic_path / atomic_outputs.
    into_temporaries = {
        (name, code)
        for name, code in found
        if re.search(r"\b(tmp|outputs\.path\(|model_dir)\b", code) or "write_point_cloud(model, model_dir" in code
    }
    unexplained = {
        (name, code)
        for name, code in found - into_temporaries
        if not any(name == module and code.startswith(start) for module, start in allowed)
    }
    assert unexplained == set(), sorted(unexplained)
