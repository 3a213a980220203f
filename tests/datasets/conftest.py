"""Fixtures of the datasets tests: small generated datasets on the real Nema17 meshes and the demo kit.

The meshes are read from ../shared/cad/nema17 (never copied into the project); the datasets are
generated once per session at small resolutions, and a test that modifies one works on a copy.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.demo import demo_kit
from pvra_viz.kits.spec import load_spec

from tests.conftest import NEMA17_DIR, require_nema17  # noqa: E402  (one way to find the real meshes)
NEMA17_ORDER = ["Nema17", "sun_gear", "housing", "carrier", "cover"]
NEMA17_T_MM = {"sun_gear": (0, 0, 58.5), "housing": (0, 0, 50.5), "carrier": (0, 0, 77.5), "cover": (0, 0, 84.5)}
NEMA17_BASE = {"sun_gear": "Nema17", "housing": "Nema17", "carrier": "housing", "cover": "housing"}

SMALL = dict(width=160, height=120, views_per_step=3)


def write_nema17_spec(folder: Path) -> Path:
    spec = {
        "name": "nema17_reducer",
        "units": "m",
        "parts": [{"name": n, "mesh": str(NEMA17_DIR / f"{n}.ply"), "obj_id": i + 1,
                   "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
                  for i, n in enumerate(NEMA17_ORDER)],
        "order": list(NEMA17_ORDER),
        "assembled": {n: {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": list(t)} for n, t in NEMA17_T_MM.items()},
        "base": dict(NEMA17_BASE),
    }
    path = folder / "nema17_spec.json"
    path.write_text(json.dumps(spec))
    return path


@pytest.fixture(scope="session")
def nema17_spec_path(tmp_path_factory) -> Path:
    require_nema17()
    return write_nema17_spec(tmp_path_factory.mktemp("nema17_spec"))


@pytest.fixture(scope="session")
def nema17_kit(nema17_spec_path):
    return load_spec(nema17_spec_path)


def _generate(tmp_path_factory, name: str, kit, **options) -> Path:
    out = tmp_path_factory.mktemp("datasets") / name
    generate(kit, out, SynthConfig(**{**SMALL, **options}), progress=False)
    return out


@pytest.fixture(scope="session")
def nema17_6dapose(tmp_path_factory, nema17_kit) -> Path:
    """Nema17, 6DAPose layout, 160x120, 3 views per step, no noise, one layout per view."""
    return _generate(tmp_path_factory, "nema17_6dapose", nema17_kit, seed=1, format="6dapose", distractors=1)


@pytest.fixture(scope="session")
def nema17_bop(tmp_path_factory, nema17_kit) -> Path:
    """The same scenes (same seed) in the BOP layout."""
    return _generate(tmp_path_factory, "nema17_bop", nema17_kit, seed=1, format="bop", distractors=1)


@pytest.fixture(scope="session")
def demo_noisy_6dapose(tmp_path_factory) -> Path:
    """Demo kit, 6DAPose layout, 320x240, sensor noise and every randomisation on."""
    return _generate(tmp_path_factory, "demo_noisy", demo_kit(), seed=5, format="6dapose", noise=True, distractors=2,
                     width=320, height=240, views_per_step=2)


@pytest.fixture
def copy_of():
    """copy_of(src, dst_parent) -> a private copy of a session dataset that a test may damage."""
    def _copy(src: Path, parent: Path) -> Path:
        dst = parent / src.name
        shutil.copytree(src, dst)
        return dst

    return _copy
