"""Fixtures of the network tests: small generated datasets, a tiny network config, keypoints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.demo import demo_kit
from pvra_viz.models.config import ModelConfig
from pvra_viz.models.targets import KitKeypoints, load_kit_keypoints

ANNOTATIONS = Path(__file__).resolve().parents[2] / "annotations"

# A network small enough to train in seconds on 2 cores (the real presets are in config.py).
TINY = dict(n_points=256, sa_npoints=(64, 16), sa_neighbours=(16, 8), sa_mlps=((16, 16, 32), (32, 32, 64)),
            fp_mlps=((64,), (32, 32)), cnn_stem_kernel=3, cnn_channels=(8, 16), cnn_blocks=(1, 1),
            image_features=16, fusion_width=32, global_width=32, head_widths=(32,), plane_samples=1000,
            max_candidates=2048)


def tiny_config(**overrides) -> ModelConfig:
    return ModelConfig.from_preset("small", **{**TINY, **overrides})


def tiny_set_args() -> list[str]:
    """TINY as `pvra-viz train --set FIELD=VALUE` arguments."""
    out = []
    for k, v in TINY.items():
        out += ["--set", f"{k}={json.dumps(v)}"]
    return out


@pytest.fixture(scope="session")
def demo_small(tmp_path_factory) -> Path:
    """The demo kit at 160x120 with noise and distractors, 2 views per step."""
    out = tmp_path_factory.mktemp("models") / "demo_small"
    generate(demo_kit(), out, SynthConfig(width=160, height=120, views_per_step=2, seed=11, noise=True,
                                          distractors=1, format="6dapose"), progress=False)
    return out


@pytest.fixture(scope="session")
def demo_small_dataset(demo_small):
    return open_dataset(demo_small)


@pytest.fixture(scope="session")
def demo_keypoints(demo_small_dataset) -> KitKeypoints:
    return load_kit_keypoints(demo_small_dataset.kit, ANNOTATIONS, 8)


def fps_keypoints(kit, k: int = 8) -> KitKeypoints:
    """Keypoints made in memory (FPS on each mesh), for kits without an annotations folder."""
    from pvra_viz.keypoints.fps import sample_keypoints

    pts = {name: np.asarray(sample_keypoints(part.mesh, k).points, float) for name, part in kit.parts.items()}
    return KitKeypoints(k, pts, {}, {}, [])
