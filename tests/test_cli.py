"""The p35p-sfm command end to end: demo, reconstruct errors, evaluate, view."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm import cli, features
from p35p_sfm.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert (
        main(
            ["demo", str(out), "--num-images", "6", "--rerun", str(out / "run.rrd"), "--set", "features.num_threads=2"]
        )
        == 0
    )
    return out


def test_demo_reconstructs_and_evaluates(demo_dir: Path) -> None:
    summary = json.loads((demo_dir / "summary.json").read_text())
    assert summary["num_registered"] == summary["num_images"] == 6
    assert set(summary["timings"]) >= {"features", "matching", "mapping"}
    evaluation = json.loads((demo_dir / "evaluation.json").read_text())
    assert evaluation["num_registered"] == 6
    assert evaluation["focal_error_median"] < 0.01
    assert evaluation["rotation_error_deg_median"] < 0.5
    model_dir = demo_dir / "sparse" / "0"
    for name in ("cameras.bin", "images.bin", "points3D.bin", "points.ply"):
        assert (model_dir / name).stat().st_size > 0
    assert (demo_dir / "evaluation.png").stat().st_size > 10_000
    assert (demo_dir / "run.rrd").stat().st_size > 10_000
    # No temporary leftovers of the atomic writes.
    assert not [p for p in demo_dir.rglob(".*") if p.name.endswith((".tmp", ".old")) or ".tmp" in p.name]


def test_rerun_is_idempotent_and_reuses_database(
    demo_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def extract_again(*args: object, **kwargs: object) -> None:
        raise AssertionError("features extracted again")

    monkeypatch.setattr(features, "extract_in_database", extract_again)
    before = (demo_dir / "database.db").stat().st_mtime_ns
    out = demo_dir  # the same output directory: features and matches are reused
    assert main(["reconstruct", str(demo_dir / "images"), str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_registered"] == 6
    assert (demo_dir / "database.db").stat().st_mtime_ns >= before


def test_evaluate_with_reference_points_and_json(demo_dir: Path, tmp_path: Path, capsys) -> None:
    import open3d as o3d

    from p35p_sfm.export import reconstruction_points

    xyz, _ = reconstruction_points(pycolmap.Reconstruction(demo_dir / "ground_truth"))
    reference = tmp_path / "reference.ply"
    o3d.io.write_point_cloud(str(reference), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)))
    report = tmp_path / "eval.json"
    assert (
        main(
            [
                "evaluate",
                str(demo_dir / "sparse" / "0"),
                "--ground-truth",
                str(demo_dir / "ground_truth"),
                "--reference-points",
                str(reference),
                "--json",
                str(report),
            ]
        )
        == 0
    )
    data = json.loads(report.read_text())
    extent = np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0))
    assert data["point_cloud"]["accuracy_median"] < 0.01 * extent
    assert data["point_cloud"]["completeness_median"] < 0.01 * extent
    assert "chamfer" in capsys.readouterr().out


def test_view_writes_a_recording(demo_dir: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "model.rrd"
    assert main(["view", str(demo_dir / "sparse" / "0"), "--rrd", str(rrd), "--images", str(demo_dir / "images")]) == 0
    assert rrd.stat().st_size > 1000


def test_view_rejects_a_bad_option_in_one_line(demo_dir: Path, tmp_path: Path, capsys) -> None:
    rrd = tmp_path / "model.rrd"
    assert main(["view", str(demo_dir / "sparse" / "0"), "--rrd", str(rrd), "--max-points", "-1"]) == 1
    assert capsys.readouterr().err.splitlines() == ["error: invalid option: max_points must be at least 0, got -1"]
    assert not rrd.exists()


def test_empty_folder_fails_cleanly(tmp_path: Path, capsys) -> None:
    images = tmp_path / "empty"
    images.mkdir()
    out = tmp_path / "out"
    assert main(["reconstruct", str(images), str(out)]) == 1
    assert str(images) in capsys.readouterr().err
    assert not out.exists()


def test_folder_of_non_images_fails_cleanly(tmp_path: Path, capsys) -> None:
    images = tmp_path / "notes"
    images.mkdir()
    (images / "a.txt").write_text("not an image")
    (images / "b.jpg").write_bytes(b"")
    out = tmp_path / "out"
    assert main(["reconstruct", str(images), str(out)]) == 1
    assert "no usable images" in capsys.readouterr().err
    assert not out.exists()


def test_bad_config_is_reported_before_any_work(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["reconstruct", str(tmp_path), str(out), "--set", "mapper.no_such_key=1"]) == 1
    assert "mapper.no_such_key" in capsys.readouterr().err
    config = tmp_path / "bad.toml"
    config.write_text("[features]\nmax_image_size = 'big'\n")
    assert main(["reconstruct", str(tmp_path), str(out), "--config", str(config)]) == 1
    assert "features.max_image_size" in capsys.readouterr().err
    assert not out.exists()


def test_a_log_gets_lines_not_bar_frames(demo_dir: Path, tmp_path: Path) -> None:
    """stderr to a file (a log, CI, nohup): no carriage-return frames of progress bars, each log
    record on a line of its own, and the progress of features and registration as plain lines."""
    log = tmp_path / "run.log"
    with log.open("wb") as stderr:
        proc = subprocess.run(
            [sys.executable, "-m", "p35p_sfm.cli", "reconstruct", str(demo_dir / "images"), str(tmp_path / "out")],
            stdout=subprocess.DEVNULL,
            stderr=stderr,
            cwd=tmp_path,  # not the source tree: the installed package, with its native core
            timeout=600,  # guards against a hang only
        )
    text = log.read_bytes().decode()
    assert proc.returncode == 0, text[-3000:]
    assert "\r" not in text
    lines = text.splitlines()
    records = [line for line in lines if "INFO: " in line or "WARNING: " in line]
    assert all(line.startswith(("INFO: ", "WARNING: ")) for line in records), text
    assert all(line.count("INFO: ") + line.count("WARNING: ") == 1 for line in records), text
    assert "INFO: features: 6/6 images" in lines
    assert any(line.startswith("INFO: registered ") for line in lines)
    assert [line for line in lines if line.startswith("INFO: registering: ")][-1].startswith(
        "INFO: registering: 6/6 images (focal "
    )


def test_progress_in_a_log_is_a_line_now_and_then(monkeypatch: pytest.MonkeyPatch, caplog) -> None:
    monkeypatch.setattr(cli, "stderr_is_terminal", lambda: False)
    caplog.set_level(logging.INFO, logger="p35p_sfm")

    def lines(interval: float) -> list[str]:
        monkeypatch.setattr(cli, "PROGRESS_LINE_SECONDS", interval)
        caplog.clear()
        progress = cli.Progress("features", 3)
        for done in (1, 2, 3):
            progress.set(done, focal=str(100 * done))
        progress.close()
        return [record.getMessage() for record in caplog.records]

    # A line once the interval has passed, and one at the end unless it would repeat the last.
    assert lines(0.0) == [f"features: {k}/3 images (focal {100 * k})" for k in (1, 2, 3)]
    assert lines(3600.0) == ["features: 3/3 images (focal 300)"]
