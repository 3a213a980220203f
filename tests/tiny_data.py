"""Fixtures of the metrics and prediction-file tests (import them into a test module or conftest):
tiny generated datasets (demo kit, 64x48, 2 views per step) in both layouts, made once per session,
and a helper to perturb poses by known amounts."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.demo import demo_kit

TINY = dict(width=64, height=48, views_per_step=2, seed=3)


@pytest.fixture(scope="session")
def tiny_6dapose(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "demo_6dapose"
    generate(demo_kit(), out, SynthConfig(format="6dapose", **TINY), progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_bop(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "demo_bop"
    generate(demo_kit(), out, SynthConfig(format="bop", **TINY), progress=False)
    return out


@pytest.fixture(params=["6dapose", "bop"])
def tiny_dataset(request, tiny_6dapose, tiny_bop):
    """Each layout in turn, opened."""
    return open_dataset(tiny_6dapose if request.param == "6dapose" else tiny_bop)


def shifted(T: np.ndarray, dx_m: float = 0.0, dz_m: float = 0.0) -> np.ndarray:
    """T moved by a translation in the camera frame. Its MSSD against T is exactly |(dx, 0, dz)|
    for the demo kit's parts: every vertex moves by that vector, and no declared symmetry does
    better (their vertex sets are exactly invariant, so the displacements a symmetry adds sum to
    zero and one of them does not shorten the translation)."""
    out = np.array(T, dtype=float)
    out[:3, 3] += [dx_m, 0.0, dz_m]
    return out

