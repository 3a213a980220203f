"""The datasets tests' Nema17 fixtures (the real meshes, generated small), and a noisy one at 320x240."""

import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from tests.datasets.conftest import nema17_bop, nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)


@pytest.fixture(scope="session")
def noisy_nema17(tmp_path_factory, nema17_kit):  # noqa: F811  (the imported fixture)
    """Nema17 at 320x240 with sensor noise, BOP layout (poses there are the truth)."""
    out = tmp_path_factory.mktemp("snap") / "nema17_noisy"
    generate(nema17_kit, out, SynthConfig(width=320, height=240, views_per_step=3, seed=21, format="bop", noise=True,
                                          distractors=1), progress=False)
    return open_dataset(out)
