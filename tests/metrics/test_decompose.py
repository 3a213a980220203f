"""Pose errors split along the insertion axis (issue 17): exact on the real Nema17 meshes and on
n-fold parts, where a twist of one symmetry step reads 0; the what-if corrections."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pvra_viz import geometry
from pvra_viz.kits.catalog import load_kit
from pvra_viz.kits.spec import Part
from pvra_viz.metrics.decompose import corrected_pose, decompose_pose_error, error_centre, perturbed_pose
from pvra_viz.metrics.mssd import mssd_m
from tests.conftest import NEMA17_DIR, NEMA17_ORDER, require_nema17

TOL_MM = 1e-6
TOL_DEG = 1e-6


@pytest.fixture(autouse=True)
def _real_meshes():
    require_nema17()


def _random_pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 0.8])
    return T


def _n_fold(name: str, n: int) -> Part:
    """A real Nema17 part with its exact discrete symmetry (carrier 3-fold, cover 4-fold
    about its local Z), declared as BOP's discrete rotations and no continuous one."""
    mesh = trimesh.load(NEMA17_DIR / f"{name}.ply", process=False)
    steps = [geometry.rotation_about_axis(np.array([0.0, 0.0, 1.0]), 2 * math.pi * k / n, np.zeros(3)) for k in range(1, n)]
    return Part(name, mesh, symmetries_discrete=steps)


def _assert_split(parts, depth, lateral, tilt, twist):
    assert parts.depth_mm == pytest.approx(depth, abs=TOL_MM)
    assert parts.lateral_mm == pytest.approx(lateral, abs=TOL_MM)
    assert parts.tilt_deg == pytest.approx(tilt, abs=TOL_DEG)
    if twist is None:
        assert parts.twist_deg is None
    else:
        assert parts.twist_deg == pytest.approx(twist, abs=TOL_DEG)


@pytest.mark.parametrize("name", NEMA17_ORDER)
def test_known_perturbation_of_each_real_nema17_part_is_reported(nema17_spec, name):
    """The paper's kit (continuous Z symmetry): depth, lateral and tilt come back exactly; the
    twist about the symmetry axis cannot be observed and reads None, whatever it was."""
    part = load_kit(nema17_spec).parts[name]
    rng = np.random.default_rng(NEMA17_ORDER.index(name))
    for depth, lateral, tilt, twist in ((1.5, 2.0, 3.0, 25.0), (-4.25, 0.0, 0.0, -170.0), (0.0, 7.5, 12.0, 0.0)):
        T_gt = _random_pose(rng)
        T_est = perturbed_pose(T_gt, part, depth, lateral, rng.normal(size=3), tilt, rng.normal(size=3), twist)
        _assert_split(decompose_pose_error(T_gt, T_est, part), depth, lateral, tilt, None)


def test_centre_is_the_bounding_box_centre_on_the_symmetry_axis(nema17_spec):
    kit = load_kit(nema17_spec)
    for name in ("sun_gear", "housing", "carrier", "cover"):  # bounding boxes centred on Z
        part = kit.parts[name]
        np.testing.assert_allclose(error_centre(part), (part.bbox_min + part.bbox_max) / 2, atol=1e-12)
    motor = kit.parts["Nema17"]  # its box is 2.35 mm off Z (the connector): moved onto the axis
    c = (motor.bbox_min + motor.bbox_max) / 2
    np.testing.assert_allclose(error_centre(motor), [0.0, 0.0, c[2]], atol=1e-12)


@pytest.mark.parametrize("name, n", [("carrier", 3), ("cover", 4)])
def test_n_fold_part_twist_is_reduced_by_its_symmetry(name, n):
    part = _n_fold(name, n)
    step = 360.0 / n
    rng = np.random.default_rng(n)
    cases = [(step, 0.0), (-step, 0.0), (step + 7.0, 7.0), (2 * step - 3.5, -3.5), (11.0, 11.0),
             (step / 2 - 1.0, step / 2 - 1.0), (step / 2 + 1.0, -(step / 2 - 1.0))]
    for twist, reported in cases:
        T_gt = _random_pose(rng)
        T_est = perturbed_pose(T_gt, part, 0.8, 1.25, rng.normal(size=3), 5.0, rng.normal(size=3), twist)
        _assert_split(decompose_pose_error(T_gt, T_est, part), 0.8, 1.25, 5.0, reported)
    # A pure twist of one symmetry step is the same pose: nothing at all is reported, and MSSD is 0.
    T_gt = _random_pose(rng)
    T_est = perturbed_pose(T_gt, part, twist_deg=step)
    _assert_split(decompose_pose_error(T_gt, T_est, part), 0.0, 0.0, 0.0, 0.0)
    assert mssd_m(part, T_est, T_gt) < 1e-9


def test_declared_insertion_axis_is_the_one_errors_split_along():
    """A part without symmetry, inserted along its x: a shift along x is depth, a rotation about
    x is twist (observable: no continuous symmetry about x)."""
    mesh = trimesh.load(NEMA17_DIR / "housing.ply", process=False)
    part = Part("housing", mesh, insertion_axis_declared=np.array([1.0, 0.0, 0.0]))
    T_gt = _random_pose(np.random.default_rng(5))
    E = np.eye(4)
    E[:3, 3] = [0.003, 0.0, 0.0]  # 3 mm along x, about the centre (a pure translation)
    _assert_split(decompose_pose_error(T_gt, T_gt @ E, part), 3.0, 0.0, 0.0, 0.0)
    T_est = perturbed_pose(T_gt, part, -2.0, 1.0, [0, 0, 1], 4.0, [0, 1, 0], 30.0)
    _assert_split(decompose_pose_error(T_gt, T_est, part), -2.0, 1.0, 4.0, 30.0)


def test_corrected_pose_removes_exactly_one_component():
    part = _n_fold("cover", 4)
    rng = np.random.default_rng(11)
    T_gt = _random_pose(rng)
    T_est = perturbed_pose(T_gt, part, 1.0, 2.0, None, 6.0, None, 8.0)
    for remove, left in (("translation", (0.0, 0.0, 6.0, 8.0)), ("tilt", (1.0, 2.0, 0.0, 8.0)),
                         ("twist", (1.0, 2.0, 6.0, 0.0))):
        _assert_split(decompose_pose_error(T_gt, corrected_pose(T_gt, T_est, part, remove), part), *left)
    # Only a twist wrong: removing it gives the ground truth back (MSSD 0), removing the others does not.
    T_twisted = perturbed_pose(T_gt, part, twist_deg=8.0)
    assert mssd_m(part, corrected_pose(T_gt, T_twisted, part, "twist"), T_gt) < 1e-9
    assert mssd_m(part, corrected_pose(T_gt, T_twisted, part, "tilt"), T_gt) == pytest.approx(mssd_m(part, T_twisted, T_gt))
    with pytest.raises(ValueError, match="unknown error component 'depth'"):
        corrected_pose(T_gt, T_est, part, "depth")
