"""``scripts/bench_mapping.py``'s track spread: what leaving a model's tracks out does to its centre median."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pycolmap
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_mapping.py"


@pytest.fixture(scope="module")
def bench_mapping() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_mapping", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def truth_and_model(point2D_stddev: float) -> tuple[pycolmap.Reconstruction, pycolmap.Reconstruction]:
    """A synthetic truth and a model of it: the same tracks, observations with this much noise (px),
    poses off by a little."""
    pycolmap.logging.minloglevel = 2
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 8
    options.num_frames_per_rig = 1
    options.num_points3D = 400
    truth = pycolmap.synthesize_dataset(options)
    model = pycolmap.Reconstruction(truth)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = point2D_stddev
    noise.rig_from_world_translation_stddev = 0.01
    noise.rig_from_world_rotation_stddev = 0.1
    pycolmap.synthesize_noise(noise, model)
    return truth, model


def test_noise_free_tracks_converge_onto_the_truth_whichever_are_left_out(bench_mapping: ModuleType) -> None:
    truth, model = truth_and_model(0.0)
    spread = bench_mapping.track_spread(model, truth, trials=3, share=0.05, num_threads=1)
    assert spread["converged_center_error_median"] < 1e-6
    assert len(spread["center_error_medians"]) == 3
    assert max(spread["center_error_medians"]) < 1e-6
    assert model.num_points3D() == truth.num_points3D()  # the model passed in is left as it was


def test_with_noisy_observations_the_tracks_left_out_move_the_median(bench_mapping: ModuleType) -> None:
    truth, model = truth_and_model(1.0)
    spread = bench_mapping.track_spread(model, truth, trials=4, share=0.2, num_threads=1)
    medians = spread["center_error_medians"]
    assert spread["converged_center_error_median"] > 0
    assert len(set(medians)) == 4  # each trial left out other tracks
    assert spread["center_error_median_sd"] > 0
