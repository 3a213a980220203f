"""MSSD: exact over continuous symmetries, never above bop_toolkit's discretisation, 0 for a
declared symmetry, the hand value of a known rotation; on the demo kit and the real Nema17 meshes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pvra_viz import geometry
from pvra_viz.kits.demo import demo_kit
from pvra_viz.kits.spec import ContinuousSymmetry, load_spec
from pvra_viz.metrics.mssd import make_geometry, mssd_discretised_m, mssd_m, mssd_mm, part_geometry

GRID = 100_000


def _random_pose_pair(rng, rot_scale=0.4, t_scale_m=0.01):
    T_gt = geometry.make_T(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), rng.normal(size=3) * 0.2)
    noise = geometry.make_T(Rotation.from_rotvec(rng.normal(size=3) * rot_scale).as_matrix(), rng.normal(size=3) * t_scale_m)
    return T_gt @ noise, T_gt


def _brute_force_mm(geom, T_est, T_gt, n=GRID) -> tuple[float, float]:
    """(min over an n-angle grid, the same refined by a second n-angle grid around the grid's best
    minima) of max over the points of ||T_est x - T_gt C(theta) D x||, by direct evaluation.
    A grid misses a V-shaped minimum by up to slope x step / 2 (~1e-3 mm at 100k angles on these
    parts), so the refined value is the one compared within 1e-4 mm."""
    x = geom.points
    p = x @ T_est[:3, :3].T + T_est[:3, 3]

    a, o = geom.axis, geom.offset
    a_cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])

    def values(D, thetas):
        """max over the points of ||T_est x - T_gt C(theta) D x||, per angle."""
        y = x @ D[:3, :3].T + D[:3, 3]
        out = np.empty(len(thetas))
        for c in range(0, len(thetas), 5000):
            t = thetas[c:c + 5000]
            cos, sin = np.cos(t)[:, None, None], np.sin(t)[:, None, None]
            R = cos * np.eye(3) + sin * a_cross + (1 - cos) * np.outer(a, a)  # (t, 3, 3) rotations about a
            S_R = T_gt[:3, :3] @ R  # T_gt C(theta): rotation part
            S_t = (T_gt[:3, :3] @ (o - R @ o)[..., None])[..., 0] + T_gt[:3, 3]
            q = (S_R.reshape(-1, 3) @ y.T).reshape(len(t), 3, -1) + S_t[:, :, None]  # (t, 3, n) by BLAS
            diff = q - p.T[None]
            out[c:c + 5000] = np.sqrt(np.einsum("tin,tin->tn", diff, diff).max(axis=1))
        return out

    thetas = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    coarse, refined = np.inf, np.inf
    for D in geom.discrete:
        v = values(D, thetas)
        coarse = min(coarse, float(v.min()))
        for i in np.argsort(v)[:3]:
            fine = np.linspace(thetas[i] - 2 * np.pi / n, thetas[i] + 2 * np.pi / n, 4001)
            refined = min(refined, float(values(D, fine).min()))
    return coarse * 1000.0, min(coarse, refined) * 1000.0


def _check_against_grid(geom, rng, n_poses):
    for _ in range(n_poses):
        T_est, T_gt = _random_pose_pair(rng)
        ours = mssd_mm(geom, T_est, T_gt)
        grid, refined = _brute_force_mm(geom, T_est, T_gt)
        assert ours <= grid + 1e-9, (ours, grid)  # never above the grid
        assert abs(ours - refined) <= 1e-4, (ours, refined)


def _with_flip(part_geom, centre_z_m: float):
    """The same points with a discrete flip (180 degrees about x through the centre) added: mixed."""
    flip = geometry.rotation_about_axis([1.0, 0.0, 0.0], math.pi, [0.0, 0.0, centre_z_m])
    return make_geometry(part_geom.points, [flip], [ContinuousSymmetry(part_geom.axis, part_geom.offset)])


def test_continuous_and_mixed_on_the_real_nema17_meshes(nema17_spec):
    kit = load_spec(nema17_spec)
    rng = np.random.default_rng(0)
    for name in ("Nema17", "sun_gear", "housing", "carrier", "cover"):
        part = kit.parts[name]
        geom = part_geometry(part)
        assert geom.axis is not None and len(geom.discrete) == 1
        _check_against_grid(geom, rng, 1)
        if name in ("Nema17", "housing", "carrier"):
            _check_against_grid(_with_flip(geom, float(part.mesh.bounds.mean(axis=0)[2])), rng, 1)


def test_mixed_on_the_demo_kit():
    """The demo parts' discrete symmetries, a continuous axis (z through the origin) and a flip
    (180 degrees about x): the n-fold ones merge into the axis, the flip stays (mixed)."""
    kit = demo_kit()
    rng = np.random.default_rng(1)
    z = ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    flip = geometry.rotation_about_axis([1.0, 0.0, 0.0], math.pi)
    for name in ("housing", "cover"):
        part = kit.parts[name]
        geom = make_geometry(part.mesh.vertices, part.symmetries_discrete + [flip], [z])
        assert len(geom.discrete) == 2
        _check_against_grid(geom, rng, 1)


def test_discrete_symmetries_within_the_axis_merge_exactly():
    """A gear's 12-fold symmetry under a declared continuous axis adds nothing: merged or not, the
    same value (and 12 times less work)."""
    part = demo_kit().parts["sun_gear"]
    z = ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    merged = make_geometry(part.mesh.vertices, part.symmetries_discrete, [z])
    every = make_geometry(part.mesh.vertices, part.symmetries_discrete, [z], merge_redundant=False)
    assert len(merged.discrete) == 1 and len(every.discrete) == 12
    rng = np.random.default_rng(6)
    for _ in range(5):
        T_est, T_gt = _random_pose_pair(rng)
        assert mssd_mm(merged, T_est, T_gt) == pytest.approx(mssd_mm(every, T_est, T_gt), abs=1e-9)


def test_discrete_only_equals_the_enumeration_on_the_demo_kit():
    """No continuous symmetry: MSSD is bop_toolkit's value exactly (every symmetry, every vertex)."""
    kit = demo_kit()
    rng = np.random.default_rng(2)
    for part in kit.parts.values():
        assert part.symmetries_discrete and not part.symmetries_continuous
        for _ in range(3):
            T_est, T_gt = _random_pose_pair(rng)
            assert mssd_m(part, T_est, T_gt) == pytest.approx(mssd_discretised_m(part, T_est, T_gt), abs=1e-12)


def test_never_above_the_315_step_discretisation(nema17_spec):
    kit = load_spec(nema17_spec)
    rng = np.random.default_rng(3)
    for part in kit.parts.values():
        for _ in range(3):
            T_est, T_gt = _random_pose_pair(rng)
            ours, bop = mssd_m(part, T_est, T_gt), mssd_discretised_m(part, T_est, T_gt)
            assert ours <= bop + 1e-12
            assert bop - ours < 0.01 * part.diameter_m  # and close to it (315 steps are fine, not exact)


def test_a_declared_symmetry_gives_zero(nema17_spec):
    rng = np.random.default_rng(4)
    kit = load_spec(nema17_spec)
    for part in list(kit.parts.values()) + list(demo_kit().parts.values()):
        geom = part_geometry(part)
        for _ in range(3):
            _, T_gt = _random_pose_pair(rng)
            D = geom.discrete[rng.integers(len(geom.discrete))]
            C = np.eye(4) if geom.axis is None else geometry.rotation_about_axis(geom.axis, rng.uniform(0, 2 * np.pi), geom.offset)
            assert mssd_mm(part, T_gt @ C @ D, T_gt) < 1e-6
    mixed = _with_flip(part_geometry(kit.parts["housing"]), 0.0155)
    _, T_gt = _random_pose_pair(rng)
    S = geometry.rotation_about_axis([0, 0, 1], 2.0) @ mixed.discrete[1]
    assert mssd_mm(mixed, T_gt @ S, T_gt) < 1e-6


def test_ten_degrees_about_a_perpendicular_axis_by_hand():
    """A cylinder (radius r, half-height h) symmetric about z, rotated 10 degrees about x: the
    farthest-moving vertex is a rim point on the y axis at distance sqrt(r^2 + h^2) from the x
    axis, which moves 2 sin(5 deg) times that; no rotation about z brings it closer."""
    r, h = 0.02, 0.01
    mesh = trimesh.creation.cylinder(radius=r, height=2 * h, sections=64)
    geom = make_geometry(mesh.vertices, [], [ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))])
    T_gt = geometry.make_T(Rotation.from_rotvec([0.3, -1.0, 0.2]).as_matrix(), [0.05, -0.02, 0.4])
    T_est = T_gt @ geometry.rotation_about_axis([1.0, 0.0, 0.0], math.radians(10.0))
    assert mssd_mm(geom, T_est, T_gt) == pytest.approx(2 * math.sin(math.radians(5.0)) * math.hypot(r, h) * 1000, abs=1e-9)
    # and a turn about the symmetry axis plus a 3 mm shift along it: exactly 3 mm
    T_est = T_gt @ geometry.make_T(np.eye(3), [0, 0, 0.003]) @ geometry.rotation_about_axis([0, 0, 1], 0.7)
    assert mssd_mm(geom, T_est, T_gt) == pytest.approx(3.0, abs=1e-9)


def test_hull_vertices_give_the_max_over_all_vertices(nema17_spec):
    """The max of a convex function of x over the mesh is attained at a hull vertex (why MSSD
    may use the hull): checked against every vertex for random transforms."""
    rng = np.random.default_rng(5)
    kit = load_spec(nema17_spec)
    for part in list(kit.parts.values()) + list(demo_kit().parts.values()):
        v = np.asarray(part.mesh.vertices)
        hull = part_geometry(part).points
        assert len(hull) < len(v)
        for _ in range(5):
            A, B = _random_pose_pair(rng, rot_scale=2.0)
            M = np.linalg.solve(B, A)
            def worst(x):
                return np.linalg.norm(x @ M[:3, :3].T + M[:3, 3] - x, axis=1).max()
            assert worst(hull) == pytest.approx(worst(v), rel=1e-12)
