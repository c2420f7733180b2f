"""Configuration: defaults, TOML file, command-line overrides and their validation."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Literal

import pytest
import tomllib

from p35p_sfm import config as config_module
from p35p_sfm.cli import add_config_arguments, config_from_args, main
from p35p_sfm.config import Config, ConfigError, load_config, sections
from p35p_sfm.errors import PipelineError

DEFAULT_TOML = Path(__file__).resolve().parents[1] / "configs" / "default.toml"


def _plain(value: object) -> object:
    """A config value as TOML writes it (tuples are arrays)."""
    return list(value) if isinstance(value, tuple) else value


def test_default_toml_matches_the_dataclass_defaults() -> None:
    written = tomllib.loads(DEFAULT_TOML.read_text())
    # TOML cannot write None: such keys are left out of the file.
    expected = {
        f"{name}.{key}": _plain(value)
        for name, section in vars(Config()).items()
        for key, value in dataclasses.asdict(section).items()
        if value is not None
    }
    found = {f"{name}.{key}": value for name, table in written.items() for key, value in table.items()}
    assert sorted(expected.keys() - found.keys()) == [], "keys missing from configs/default.toml"
    assert sorted(found.keys() - expected.keys()) == [], "keys in configs/default.toml that no dataclass has"
    assert {key: value for key, value in found.items() if expected[key] != value} == {}, "defaults differ"
    assert load_config(DEFAULT_TOML) == Config()


def test_every_section_is_a_config_field() -> None:
    assert set(sections()) == {f.name for f in dataclasses.fields(Config)}
    assert sections()["features"] is type(Config().features)


def test_file_then_overrides(tmp_path: Path) -> None:
    path = tmp_path / "my.toml"
    path.write_text('[features]\nmax_image_size = 800\ncamera_mode = "single"\n[matching]\nmethod = "sequential"\n')
    config = load_config(path, ["features.max_image_size=640", "matching.sequential_overlap=3"])
    assert config.features.max_image_size == 640  # the override wins over the file
    assert config.features.camera_mode == "single"
    assert config.matching.method == "sequential"
    assert config.matching.sequential_overlap == 3
    assert config.features.max_num_features == Config().features.max_num_features


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("features.use_exif_focal=false", False),
        ("features.use_exif_focal=Yes", True),
        ("features.camera_mode=single", "single"),
        ("features.camera_model=PINHOLE", "PINHOLE"),
        ("features.num_threads=2", 2),
    ],
)
def test_overrides_are_parsed_by_the_field_type(override: str, expected: object) -> None:
    section, key = override.split("=")[0].split(".")
    assert getattr(getattr(load_config(None, [override]), section), key) == expected


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("features.max_image_sise=800", "features.max_image_sise.*did you mean 'max_image_size'"),
        ("featurs.max_image_size=800", r"unknown section \[featurs\].*did you mean 'features'"),
        ("features.max_image_size=big", "features.max_image_size must be an integer"),
        ("features.use_exif_focal=maybe", "features.use_exif_focal must be true or false"),
        ("features.camera_mode=double", "features.camera_mode must be one of per_image, single"),
        ("features.max_image_size", "not of the form section.key=value"),
        ("max_image_size=800", "not of the form section.key=value"),
        ("features.max_image_size=0", r"invalid \[features\].*max_image_size must be at least 1"),
        ("features.camera_model=FANCY", "not a COLMAP camera model"),
        ("mapper.ba_global_growth_function_tolerance=1", "ba_global_growth_function_tolerance must be in"),
        ("mapper.ba_global_growth_function_tolerance=-1e-5", "ba_global_growth_function_tolerance must be in"),
        ("mapper.focal_revisit_evidence_ratio=0.9", "focal_revisit_evidence_ratio must be finite and at least 1"),
    ],
)
def test_bad_overrides_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[features]\nmax_image_size = 800.5\n", "features.max_image_size must be an integer, got 800.5"),
        ("[features]\nmax_image_size = true\n", "features.max_image_size must be an integer"),
        ("[features]\nuse_exif_focal = 1\n", "features.use_exif_focal must be true or false"),
        ("[features]\ncamera_mode = 3\n", "features.camera_mode must be one of"),
        ("[features]\nunknown_key = 3\n", "unknown setting features.unknown_key"),
        ("[mystery]\nkey = 3\n", r"unknown section \[mystery\]"),
        ("max_image_size = 800\n", "'max_image_size' is not a \\[section\\]"),
        ("[features\n", "cannot read config file"),
    ],
)
def test_bad_files_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("features.num_threads=0", r"invalid \[features\].*num_threads must be -1 \(all cores\) or at least 1"),
        ("matching.num_threads=-2", r"invalid \[matching\].*num_threads must be -1 \(all cores\) or at least 1"),
        ("mapper.num_threads=0", r"invalid \[mapper\].*num_threads must be -1 \(all cores\) or at least 1"),
        ("mapper.exif_focal=sometimes", "mapper.exif_focal must be one of trust, soft, ignore"),
        ("register.exif_focal=sometimes", "register.exif_focal must be one of trust, soft, ignore"),
        ("register.retrieval_num_images=0", r"invalid \[register\].*retrieval_num_images must be at least 1"),
        ("export.nb_neighbors=0", r"invalid \[export\].*nb_neighbors must be at least 1"),
        ("export.std_ratio=0", r"invalid \[export\].*std_ratio must be positive"),
        ("rerun.max_points=-1", r"invalid \[rerun\].*max_points must be at least 0"),
        ("rerun.image_max_size=-5", r"invalid \[rerun\].*image_max_size must be at least 0"),
        ("rerun.points_interval=0", r"invalid \[rerun\].*points_interval must be at least 1"),
        ("parallel.workers=0", r"invalid \[parallel\].*workers must be at least 1"),
    ],
)
def test_a_bad_value_in_each_section_is_rejected_naming_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_the_same_bad_value_in_a_file_is_rejected_too(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[rerun]\npoints_interval = 0\n")
    with pytest.raises(ConfigError, match=r"invalid \[rerun\].*points_interval must be at least 1, got 0"):
        load_config(path)


def test_the_cli_prints_one_line_for_a_bad_rerun_value(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # Rejected when the config is read, before any work: no image folder is needed.
    argv = ["reconstruct", str(tmp_path / "images"), str(tmp_path / "out"), "--rerun", str(tmp_path / "run.rrd")]
    assert main([*argv, "--set", "rerun.max_points=-1"]) == 1
    err = capsys.readouterr().err
    assert err.splitlines() == ["error: invalid [rerun] setting: max_points must be at least 0, got -1"]
    assert not (tmp_path / "out").exists()


def test_missing_file_is_a_pipeline_error(tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match="config file not found"):
        load_config(tmp_path / "absent.toml")


def test_argparse_helper() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--set", "features.max_image_size=500", "--set", "matching.method=exhaustive"])
    config = config_from_args(args)
    assert config.features.max_image_size == 500 and config.matching.method == "exhaustive"
    assert config_from_args(parser.parse_args([])) == Config()


@dataclasses.dataclass(frozen=True)
class _Typed:
    ratio: float = 1.0
    size: tuple[int, int] = (1, 2)
    weights: tuple[float, ...] = ()
    label: str | None = None
    mode: Literal["a", "b"] | None = None
    path: Path = Path("x")
    output: Path | None = None


@dataclasses.dataclass(frozen=True)
class _WithTyped:
    typed: _Typed = dataclasses.field(default_factory=_Typed)


def test_loader_handles_every_field_type(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # The loader only knows sections through Config's fields: a section with more kinds of field.
    monkeypatch.setattr(config_module, "Config", _WithTyped)
    path = tmp_path / "typed.toml"
    path.write_text('[typed]\nratio = 2\nsize = [3, 4]\nweights = [0.5, 1]\nlabel = "hi"\npath = "a/b"\n')
    typed = load_config(path).typed
    assert typed == _Typed(ratio=2.0, size=(3, 4), weights=(0.5, 1.0), label="hi", path=Path("a/b"))
    assert isinstance(typed.ratio, float)

    overrides = ["typed.size=5,6", "typed.weights=[1.5, 2]", "typed.label=none", "typed.mode=b", "typed.ratio=1e-3"]
    typed = load_config(path, [*overrides, "typed.output=run.rrd"]).typed
    assert typed == _Typed(1e-3, (5, 6), (1.5, 2.0), None, "b", Path("a/b"), Path("run.rrd"))

    with pytest.raises(ConfigError, match=r"typed.size must have 2 items, got 3"):
        load_config(None, ["typed.size=1,2,3"])
    with pytest.raises(ConfigError, match=r"typed.weights\[1\] must be a number"):
        load_config(None, ["typed.weights=1,x"])
    with pytest.raises(ConfigError, match="typed.mode must be"):
        load_config(None, ["typed.mode=c"])
