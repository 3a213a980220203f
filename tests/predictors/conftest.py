"""Fixtures of the predictor tests: a tiny kit of two asymmetric parts (no rotation maps either
onto itself, so a pose is recoverable exactly) and a small generated dataset of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from pvra_viz import geometry
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.spec import Kit, Part, build_kit


def _boxes(boxes_mm: list[tuple[tuple[float, float, float], tuple[float, float, float]]]) -> trimesh.Trimesh:
    """A mesh (metres) of boxes given as (extents, centre) in mm; touching, not overlapping."""
    meshes = []
    for extents, centre in boxes_mm:
        box = trimesh.creation.box(extents=np.asarray(extents, float) / 1000.0)
        box.apply_translation(np.asarray(centre, float) / 1000.0)
        meshes.append(box)
    return trimesh.util.concatenate(meshes)


def asymmetric_kit() -> Kit:
    """'plate' (a plate with a post off its centre and a ridge along one edge) and 'ell' (an L of two
    arms of different lengths with a bump on the long arm), the ell assembled on the plate."""
    plate = _boxes([((70, 50, 8), (0, 0, 4)), ((14, 14, 20), (20, 10, 18)), ((40, 6, 6), (-10, 22, 11))])
    ell = _boxes([((50, 16, 12), (0, 0, 6)), ((16, 30, 12), (-17, 23, 6)), ((10, 10, 8), (15, 0, 16))])
    parts = {
        "plate": Part("plate", plate, obj_id=1),
        "ell": Part("ell", ell, T_root_part=geometry.make_T(np.eye(3), [-0.012, -0.012, 0.008]), obj_id=2),
    }
    return build_kit("asymmetric", parts, ["plate", "ell"], {})


@pytest.fixture(scope="session")
def asym_kit() -> Kit:
    return asymmetric_kit()


@pytest.fixture(scope="session")
def asym_dataset_path(tmp_path_factory, asym_kit) -> Path:
    """The asymmetric kit, 6DAPose layout, 320x240, 4 views of its one step, no noise."""
    out = tmp_path_factory.mktemp("asym") / "asym_6dapose"
    generate(asym_kit, out, SynthConfig(views_per_step=4, seed=3, width=320, height=240, format="6dapose"),
             progress=False)
    return out


@pytest.fixture(scope="session")
def asym_dataset(asym_dataset_path):
    return open_dataset(asym_dataset_path)
