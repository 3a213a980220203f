"""Checkpoint files: save, load, identical predictions; what is refused and how it is said."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from pvra_viz.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pvra_viz.models.network import PvraNet
from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import resolve_method
from pvra_viz.predictors.pvra import PvraPredictor
from tests.models.conftest import tiny_config


@pytest.fixture
def tiny_checkpoint(tmp_path, demo_small_dataset, demo_keypoints) -> Path:
    torch.manual_seed(0)
    cfg = tiny_config(n_steps=demo_small_dataset.kit.n_steps)
    net = PvraNet(cfg)
    kit = demo_small_dataset.kit
    config = {"model": cfg.to_dict(), "kit": {"name": kit.name, "order": list(kit.order)},
              "keypoints": demo_keypoints.to_config(), "offset_normalisation": cfg.offset_normalisation,
              "training": {}, "pvra_viz_version": "test"}
    return save_checkpoint(tmp_path / "tiny.pth.tar", epoch=0, it=0, best_prec=0.0, model_state=net.state_dict(),
                           optimizer_state=None, config=config)


def test_round_trip_gives_identical_predictions(tiny_checkpoint, demo_small_dataset):
    sample = demo_small_dataset.sample(2, 1)
    a = PvraPredictor(tiny_checkpoint).predict(sample)
    b = PvraPredictor(load_checkpoint(tiny_checkpoint)).predict(sample)
    np.testing.assert_array_equal(a.pixel, b.pixel)
    np.testing.assert_array_equal(a.role_prob, b.role_prob)
    assert a.failure == b.failure
    for field in ("T_cam_target", "T_cam_assembled", "votes_target_cam"):
        x, y = getattr(a, field), getattr(b, field)
        assert (x is None and y is None) or np.array_equal(x, y)


class _RunsCode:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "code ran"))


def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "pwned.txt"
    bad = tmp_path / "evil.pth.tar"
    torch.save({"epoch": 0, "it": 0, "best_prec": 0, "model_state": {}, "config": _RunsCode(marker)}, bad)
    with pytest.raises(CheckpointError, match="refused: this pickle needs code to load") as e:
        load_checkpoint(bad)
    assert str(bad) in str(e.value)
    assert not marker.exists()
    with pytest.raises(MethodError, match="refused"):
        resolve_method(f"evil={bad}")
    assert not marker.exists()


def test_a_renamed_layer_lists_the_keys(tiny_checkpoint, tmp_path):
    ck = torch.load(tiny_checkpoint, weights_only=True)
    state = ck["model_state"]
    state["seg.1.renamed"] = state.pop("seg.1.weight")
    torch.save(ck, tmp_path / "renamed.pth.tar")
    with pytest.raises(CheckpointError) as e:
        PvraPredictor(tmp_path / "renamed.pth.tar")
    msg = str(e.value)
    assert "renamed.pth.tar" in msg and "missing keys (1): seg.1.weight" in msg and "unexpected keys (1): seg.1.renamed" in msg


def test_a_truncated_file_and_a_non_checkpoint_say_what_they_are(tiny_checkpoint, tmp_path):
    cut = tmp_path / "cut.pth.tar"
    cut.write_bytes(tiny_checkpoint.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(cut)
    other = tmp_path / "weights.pth"
    torch.save({"conv.weight": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="missing epoch, it, best_prec, model_state, config"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "nope.pth.tar")


def test_a_checkpoint_of_another_kit_is_refused(tiny_checkpoint, tmp_path, demo_small_dataset):
    ck = torch.load(tiny_checkpoint, weights_only=True)
    ck["config"]["kit"] = {"name": "nema17_reducer", "order": ["Nema17", "sun_gear", "housing", "carrier", "cover"]}
    torch.save(ck, tmp_path / "other_kit.pth.tar")
    with pytest.raises(MethodError, match="trained on kit 'nema17_reducer'"):
        resolve_method(f"x={tmp_path / 'other_kit.pth.tar'}", demo_small_dataset)
    # Run anyway on a sample (a predictor made in code): a failure with the reason, not a crash.
    pred = PvraPredictor(tmp_path / "other_kit.pth.tar").predict(demo_small_dataset.sample(1, 0))
    assert pred.T_cam_target is None and "trained on kit 'nema17_reducer'" in pred.failure
