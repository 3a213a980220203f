"""The committed demo checkpoint: it loads safely and, on views generated with a seed training
never saw, most of its predictions pass Step Acc@0.15d (a check of the file, not a timing)."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.demo import demo_kit
from pvra_viz.metrics.errors import score_sample
from pvra_viz.models.checkpoint import load_checkpoint
from pvra_viz.predictors.methods import resolve_method
from pvra_viz.predictors.pvra import demo_checkpoint_path


def test_the_demo_checkpoint_loads_with_its_config():
    ck = load_checkpoint(demo_checkpoint_path())
    assert ck.config["model"]["preset"] == "small"
    assert ck.config["kit"] == {"name": "demo", "order": ["Nema17", "sun_gear", "housing", "carrier", "cover"]}
    assert ck.config["training"]["data_summary"]["kit"] == "demo"
    assert demo_checkpoint_path().stat().st_size < 20 * 2**20


def test_the_demo_checkpoint_passes_most_unseen_views(tmp_path):
    # The training data's settings (docs/models-and-training.md) with a seed it never saw, 3 views per step.
    generate(demo_kit(), tmp_path / "unseen", SynthConfig(views_per_step=3, seed=987654, noise=True, distractors=2),
             progress=False)
    dataset = open_dataset(tmp_path / "unseen")
    method = resolve_method("pvra", dataset)
    scores = [score_sample(s, method.prediction(s)) for s in (dataset.sample(*k) for k in dataset.keys())]
    passed = [s.passed for s in scores]
    assert sum(passed) >= 0.6 * len(scores), [(s.sample_id, s.e_step, s.failure) for s in scores]
    assert np.mean([s.ssa for s in scores if s.ssa is not None]) > 0.8
