"""Fixtures of the keypoint tests: the demo kit and the real Nema17 kit (meshes from ../shared)."""

from __future__ import annotations

import pytest

from pvra_viz.kits.demo import demo_kit
from pvra_viz.kits.catalog import load_kit


@pytest.fixture(scope="session")
def demo():
    return demo_kit()


@pytest.fixture
def nema17(nema17_spec):
    return load_kit(nema17_spec)
