"""The built-in demo kit: watertight, deterministic bytes, and its declared symmetries hold."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pvra_viz.geometry import raycasting_scene
from pvra_viz.kits.demo import DEMO_SYMMETRY_ORDER, demo_kit
from pvra_viz.kits.spec import geometry_sha256

HASH_SCRIPT = ("from pvra_viz.kits.demo import demo_kit; from pvra_viz.kits.spec import geometry_sha256; "
               "k = demo_kit(); print(' '.join(geometry_sha256(k.parts[n].mesh) for n in k.order))")


def test_demo_kit_shape():
    kit = demo_kit()
    assert kit.name == "demo"
    assert kit.order == ["Nema17", "sun_gear", "housing", "carrier", "cover"]
    assert kit.n_steps == 4
    # Stacked along Z like the Nema17 reducer: each target sits at or above the parts before it.
    tops = [kit.parts[n].T_root_part[2, 3] for n in kit.order]
    assert tops == sorted(tops) or tops[2] < tops[1]  # housing sits on the motor face, below the sun gear's seat
    for name, part in kit.parts.items():
        assert part.mesh.is_watertight, name
        assert part.mesh.is_winding_consistent, name
        assert part.mesh.volume > 0, name
    # Diameters close to the real parts (mm): the demo is a stand-in of the same size.
    for name, real in {"Nema17": 76.78, "sun_gear": 27.07, "housing": 61.74, "cover": 53.85}.items():
        assert abs(kit.parts[name].diameter_mm - real) < 5, (name, kit.parts[name].diameter_mm)


def test_demo_kit_is_deterministic_across_processes():
    here = " ".join(geometry_sha256(demo_kit().parts[n].mesh) for n in demo_kit().order)
    other = subprocess.run([sys.executable, "-c", HASH_SCRIPT], capture_output=True, text=True, check=True).stdout.strip()
    assert here == other


@pytest.mark.parametrize("name", list(DEMO_SYMMETRY_ORDER))
def test_declared_symmetries_map_the_surface_onto_itself(name):
    import open3d as o3d

    part = demo_kit().parts[name]
    n = DEMO_SYMMETRY_ORDER[name]
    assert len(part.symmetries_discrete) == n - 1
    scene = raycasting_scene(part.mesh.vertices, part.mesh.faces)
    points = np.asarray(part.mesh.sample(5000, seed=0))
    for S in part.symmetries_discrete:
        moved = points @ S[:3, :3].T + S[:3, 3]
        d = scene.compute_distance(o3d.core.Tensor(moved.astype(np.float32))).numpy()
        assert d.max() < 0.05e-3, f"{name}: symmetry moves the surface by {d.max() * 1000:.3f} mm"
    # ...and a rotation that is not a symmetry does move it (the check has teeth).
    from pvra_viz.geometry import rotation_about_axis

    R = rotation_about_axis([0, 0, 1], np.pi / n / 2 + 0.01)
    d = scene.compute_distance(o3d.core.Tensor((points @ R[:3, :3].T).astype(np.float32))).numpy()
    assert d.max() > 0.3e-3
