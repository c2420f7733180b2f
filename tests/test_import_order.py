"""Every output works when the user's script imports pycolmap before anything else.

pycolmap carries its own zlib and exports its symbols; a system zlib loaded after it binds its
internal calls to that copy, and the first deflate through it aborts the process
(../shared/notes/ecosystem-facts.md). Each script here starts with ``import pycolmap`` and runs
in a fresh interpreter, so that the order is really the user's.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from p35p_sfm.cli import main
from p35p_sfm.io import load_model
from p35p_sfm.testing.registration import model_without


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A reconstructed synthetic scene, and a copy of its model without one image."""
    out = tmp_path_factory.mktemp("scene")
    assert main(["demo", str(out), "--num-images", "6", "--set", "features.num_threads=2"]) == 0
    model = load_model(out / "sparse" / "0")
    left_out = sorted(model.images[i].name for i in model.reg_image_ids())[-1]
    partial = out / "partial"
    partial.mkdir()
    model_without(model, left_out).write(partial)
    return {"out": out, "partial": partial, "left_out": out / "images" / left_out}


def _run_after_pycolmap(body: str, cwd: Path) -> subprocess.CompletedProcess:
    script = "import pycolmap  # first, as user scripts often do\n" + textwrap.dedent(body)
    # Outside the checkout, so that the installed package (with its native core) is imported.
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, cwd=cwd)


def _assert_ran(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-3000:]}"


def test_evaluation_picture(scene: dict[str, Path], tmp_path: Path) -> None:
    picture = tmp_path / "evaluation.png"
    proc = _run_after_pycolmap(
        f"""
        import cv2  # loaded after pycolmap: its PNG writer would abort; ours does not use it
        from p35p_sfm.evaluate import evaluate_model
        from p35p_sfm.io import load_model
        from p35p_sfm.plots import plot_evaluation
        model, truth = load_model({str(scene["out"] / "sparse" / "0")!r}), load_model({str(scene["out"] / "ground_truth")!r})
        plot_evaluation(model, truth, evaluate_model(model, truth).sim3, {str(picture)!r})
        assert cv2.imread({str(picture)!r}).shape == (820, 1600, 3)
    """,
        tmp_path,
    )
    _assert_ran(proc)


def test_rerun_recording_with_images(scene: dict[str, Path], tmp_path: Path) -> None:
    recording = tmp_path / "model.rrd"
    proc = _run_after_pycolmap(
        f"""
        from p35p_sfm.io import load_model
        from p35p_sfm.viz import record_model
        record_model(load_model({str(scene["out"] / "sparse" / "0")!r}), {str(scene["out"] / "images")!r}, {str(recording)!r})
    """,
        tmp_path,
    )
    _assert_ran(proc)
    assert recording.stat().st_size > 10_000


def test_ply_export(scene: dict[str, Path], tmp_path: Path) -> None:
    ply = tmp_path / "points.ply"
    proc = _run_after_pycolmap(
        f"""
        from p35p_sfm.export import write_point_cloud
        from p35p_sfm.io import load_model
        write_point_cloud(load_model({str(scene["out"] / "sparse" / "0")!r}), {str(ply)!r})
    """,
        tmp_path,
    )
    _assert_ran(proc)
    assert ply.stat().st_size > 1_000


def test_reconstruct_through_the_python_api(scene: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = _run_after_pycolmap(
        f"""
        import dataclasses
        from p35p_sfm.config import Config
        from p35p_sfm.pipeline import reconstruct
        config = Config()
        config = dataclasses.replace(config, features=dataclasses.replace(config.features, num_threads=2))
        summary = reconstruct({str(scene["out"] / "images")!r}, {str(out)!r}, config)
        assert summary.num_registered == 6, summary.num_registered
    """,
        tmp_path,
    )
    _assert_ran(proc)
    assert (out / "sparse" / "0" / "points.ply").is_file() and (out / "summary.json").is_file()


def test_register_through_the_python_api(scene: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "registered"
    proc = _run_after_pycolmap(
        f"""
        from p35p_sfm.register import register_into
        result = register_into(
            {str(scene["partial"])!r}, [{str(scene["left_out"])!r}], {str(out)!r},
            database_path={str(scene["out"] / "database.db")!r},
        )
        assert result.num_registered == 1, result.format_table()
    """,
        tmp_path,
    )
    _assert_ran(proc)
    assert (out / "register.json").is_file() and (out / "sparse" / "0" / "points.ply").is_file()
