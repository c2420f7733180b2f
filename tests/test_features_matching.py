"""Feature extraction and matching on small rendered scenes (pycolmap's synthetic images)."""

from __future__ import annotations

import logging
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from p35p_sfm import matching
from p35p_sfm.cli import main as cli_main
from p35p_sfm.errors import PipelineError
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.matching import MatchingConfig, match_features

FEATURES = FeaturesConfig(num_threads=2)
MATCHING = MatchingConfig(num_threads=2)
WIDTH, HEIGHT = 480, 360


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six 480×360 PNG renderings of one synthetic scene (SIFT finds ~550 features in each)."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 6
    options.num_points3D = 200
    options.camera_width, options.camera_height = WIDTH, HEIGHT
    options.camera_params = [600.0, WIDTH / 2, HEIGHT / 2, 0.0]
    folder = tmp_path_factory.mktemp("rendered")
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), pycolmap.synthesize_dataset(options), folder)
    return folder


def copy_images(source: Path, target: Path, count: int | None = None) -> list[str]:
    target.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in source.iterdir())[:count]
    for name in names:
        shutil.copy(source / name, target / name)
    return names


def database_counts(database: Path) -> tuple[int, int, int]:
    with pycolmap.Database.open(database) as db:
        return db.num_images(), db.num_matched_image_pairs(), db.num_verified_image_pairs()


def refuse(*args: object, **kwargs: object) -> None:
    raise AssertionError("work that was already done is being redone")


def test_extract_then_match_and_nothing_is_redone(
    rendered: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    database = tmp_path / "out" / "database.db"  # the parent folder does not exist yet
    names = extract_features(rendered, database, FEATURES)
    assert names == sorted(p.name for p in rendered.iterdir())
    with pycolmap.Database.open(database) as db:
        cameras = db.read_all_cameras()
        assert len(cameras) == 6  # one per image by default
        assert not any(camera.has_prior_focal_length for camera in cameras)  # PNGs have no EXIF
        assert min(db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()) > 300

    match_features(database, MATCHING)
    num_images, num_matched, num_verified = database_counts(database)
    assert num_matched == 15  # exhaustive: all pairs of 6 images
    assert num_verified >= 10

    # A second run finds everything in place and calls no pycolmap step at all.
    for step in ("import_images", "extract_features", "match_image_pairs", "verify_matches"):
        monkeypatch.setattr(pycolmap, step, refuse)
    assert extract_features(rendered, database, FEATURES) == names
    match_features(database, MATCHING)
    assert database_counts(database) == (num_images, num_matched, num_verified)


def test_only_new_images_are_extracted_and_matched(
    rendered: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    images, database = tmp_path / "images", tmp_path / "database.db"
    first = copy_images(rendered, images, 4)
    assert extract_features(images, database, FEATURES) == first
    match_features(database, MATCHING)

    everything = copy_images(rendered, images)
    extracted: list[str] = []
    real_extract = pycolmap.extract_features

    def spy(database_path: Path, image_path: Path, image_names: list[str], *args: object, **kwargs: object) -> None:
        extracted.extend(image_names)
        real_extract(database_path, image_path, image_names, *args, **kwargs)

    monkeypatch.setattr(pycolmap, "extract_features", spy)
    assert extract_features(images, database, FEATURES) == everything
    assert sorted(extracted) == sorted(set(everything) - set(first))
    match_features(database, MATCHING)
    assert database_counts(database)[1] == 15


def test_bad_files_are_skipped_with_a_warning(rendered: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    images = tmp_path / "images"
    good = copy_images(rendered, images, 3)
    png = (images / good[0]).read_bytes()
    (images / "truncated.png").write_bytes(png[: len(png) // 2])
    (images / "truncated.jpg").write_bytes(cv2.imencode(".jpg", cv2.imread(str(images / good[0])))[1].tobytes()[:-10])
    (images / "empty.jpg").write_bytes(b"")
    (images / "garbage.jpg").write_bytes(b"\xff\xd8 this is not a JPEG" * 20)
    (images / "notes.txt").write_text("shot on a sunny day\n")
    cv2.imwrite(str(images / "tiny.png"), np.full((16, 16, 3), 128, np.uint8))
    (images / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")  # hidden files are not candidates at all

    with caplog.at_level(logging.WARNING, logger="p35p_sfm.features"):
        names = extract_features(images, tmp_path / "database.db", FEATURES)
    assert names == good
    warned = caplog.text
    for bad in ("truncated.png", "truncated.jpg", "empty.jpg", "garbage.jpg", "notes.txt", "tiny.png"):
        assert bad in warned
    assert "16×16" in warned and "empty file" in warned
    assert ".DS_Store" not in warned
    assert database_counts(tmp_path / "database.db")[0] == 3  # nothing bad reached the database


def test_folders_without_usable_images_are_clear_errors(tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    with pytest.raises(PipelineError, match="image folder not found"):
        extract_features(tmp_path / "absent", database, FEATURES)
    (tmp_path / "empty").mkdir()
    with pytest.raises(PipelineError, match="no images found"):
        extract_features(tmp_path / "empty", database, FEATURES)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a.jpg").write_bytes(b"")
    with pytest.raises(PipelineError, match="no usable images"):
        extract_features(tmp_path / "bad", database, FEATURES)
    assert not database.exists()
    (tmp_path / "blank").mkdir()
    cv2.imwrite(str(tmp_path / "blank" / "white.png"), np.full((200, 300), 255, np.uint8))
    with pytest.raises(PipelineError, match="no features found"):
        extract_features(tmp_path / "blank", database, FEATURES)


def test_single_camera_mode_keeps_one_camera_when_extended(rendered: Path, tmp_path: Path) -> None:
    images, database = tmp_path / "images", tmp_path / "database.db"
    config = FeaturesConfig(camera_mode="single", camera_model="PINHOLE", num_threads=2)
    copy_images(rendered, images, 2)
    extract_features(images, database, config)
    copy_images(rendered, images, 3)
    assert len(extract_features(images, database, config)) == 3
    with pycolmap.Database.open(database) as db:
        (camera,) = db.read_all_cameras()
        assert camera.model == pycolmap.CameraModelId.PINHOLE
        assert {image.camera_id for image in db.read_all_images()} == {camera.camera_id}


def with_exif_focal(jpeg: bytes, focal_35mm: int) -> bytes:
    """``jpeg`` with an EXIF block holding only FocalLengthIn35mmFilm (tag 0xA405)."""
    tiff = b"II*\x00" + struct.pack("<I", 8)  # little-endian TIFF header, IFD0 at offset 8
    tiff += struct.pack("<HHHII", 1, 0x8769, 4, 1, 26) + struct.pack("<I", 0)  # IFD0 → Exif IFD at 26
    tiff += struct.pack("<HHHIHH", 1, 0xA405, 3, 1, focal_35mm, 0) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def test_exif_focal_is_a_prior_unless_disabled(rendered: Path, tmp_path: Path) -> None:
    images, database = tmp_path / "images", tmp_path / "database.db"
    images.mkdir()
    for source in sorted(rendered.iterdir())[:2]:
        jpeg = cv2.imencode(".jpg", cv2.imread(str(source)))[1].tobytes()
        (images / f"{source.stem}.jpg").write_bytes(with_exif_focal(jpeg, 50))
    default_focal = 1.2 * max(WIDTH, HEIGHT)

    extract_features(images, database, FEATURES)
    with pycolmap.Database.open(database) as db:
        cameras = db.read_all_cameras()
    assert all(camera.has_prior_focal_length for camera in cameras)
    assert all(abs(camera.focal_length - default_focal) > 50 for camera in cameras)

    # Switching the prior off on the same database drops it, without re-extracting.
    extract_features(images, database, FeaturesConfig(use_exif_focal=False, num_threads=2))
    with pycolmap.Database.open(database) as db:
        cameras = db.read_all_cameras()
    assert not any(camera.has_prior_focal_length for camera in cameras)
    assert [camera.focal_length for camera in cameras] == pytest.approx([default_focal] * 2)


def test_auto_matching_turns_sequential_for_video_frames(rendered: Path, tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    names = extract_features(rendered, database, FEATURES)  # image000001.png, image000002.png, ...
    config = MatchingConfig(exhaustive_max_images=5, sequential_overlap=1, sequential_quadratic_overlap=False)
    assert matching.matching_method(config, names) == "sequential"
    assert matching.matching_method(config, names[:5]) == "exhaustive"
    assert matching.matching_method(config, 6) == "vocabtree"  # a count alone is no sequence
    match_features(database, config, rendered)
    with pycolmap.Database.open(database) as db:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        order = [ids[name] for name in sorted(ids)]
        assert db.num_matched_image_pairs() == 5  # neighbours in name order only
        assert all(db.exists_matches(a, b) for a, b in zip(order, order[1:]))
        assert not db.exists_matches(order[0], order[2])


def test_matching_needs_a_database_with_two_images(rendered: Path, tmp_path: Path) -> None:
    database = tmp_path / "database.db"
    with pytest.raises(PipelineError, match="database not found"):
        match_features(database, MATCHING)
    images = tmp_path / "images"
    copy_images(rendered, images, 1)
    extract_features(images, database, FEATURES)
    with pytest.raises(PipelineError, match="1 image"):
        match_features(database, MATCHING)


def test_command_lines(rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    database = tmp_path / "database.db"
    threads = ["--set", "features.num_threads=2", "--set", "matching.num_threads=2"]
    assert cli_main(["features", str(rendered), str(database), *threads]) == 0
    assert "6 images with features" in capsys.readouterr().out
    assert cli_main(["matching", str(database), *threads]) == 0
    assert "verified image pairs" in capsys.readouterr().out

    assert cli_main(["features", str(tmp_path / "absent"), str(database)]) == 1
    assert "image folder not found" in capsys.readouterr().err
    assert cli_main(["features", str(rendered), str(database), "--set", "features.nope=1"]) == 1
    assert "unknown setting features.nope" in capsys.readouterr().err
