"""Snap (issue 29.2 / 29.5): a pose dropped near the truth is fitted to the depth; a correct pose
stays within the noise; a jump past the bound is refused and says so."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pvra_viz import geometry
from pvra_viz.annotation.quality import depth_agreement
from pvra_viz.annotation.snap import Snapper
from pvra_viz.datasets.gt_info import ModelCaster
from pvra_viz.metrics.mssd import mssd_m

TRIALS = 100
# Issue 29's goal is 95 % of 200 trials (2 cm / 20 degrees); measured on this 320x240 noisy set:
# 97 % of 200 and 96 of these 100 (86 % before the depth template's starts and the table, 56 %
# before the depth's cost chose the fits). The floor leaves a trial or two of margin.
RECOVERED_FLOOR = 0.94


def _visible_poses(dataset, min_pixels: int = 150):
    """(sample, part) of every pose with at least ``min_pixels`` visible pixels."""
    out = []
    for step, index in dataset.keys():
        sample = dataset.sample(step, index)
        for part in sample.T_cam_part:
            if sample.mask(part).sum() >= min_pixels:
                out.append((sample, part))
    return out


def _dropped(T_gt, part, rng, max_m=0.02, max_deg=20.0):
    """The truth moved by up to ``max_m`` and turned by up to ``max_deg`` about the part's centre."""
    centre = part.mesh.bounding_box.centroid
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, max_deg))).as_matrix()
    turn = geometry.make_T(R, centre - R @ centre)  # about the centre, in the part frame
    direction = rng.normal(size=3)
    shift = direction / np.linalg.norm(direction) * rng.uniform(0, max_m)
    T = T_gt @ turn
    T[:3, 3] += shift
    return T


def test_snap_recovers_a_drop_within_2_cm_and_20_degrees(noisy_nema17):
    poses = _visible_poses(noisy_nema17)
    assert len(poses) >= 20
    rng = np.random.default_rng(0)
    snapper = Snapper()
    ok, misses = 0, []
    for trial in range(TRIALS):
        sample, part_name = poses[trial % len(poses)]
        part = sample.kit.parts[part_name]
        T_gt = sample.T_cam_part[part_name]
        result = snapper.snap(sample, part_name, _dropped(T_gt, part, rng))
        error_d = mssd_m(part, result.T_cam_part, T_gt) / part.diameter_m
        if error_d <= 0.02:
            ok += 1
        else:
            misses.append((sample.id, part_name, round(error_d, 3), result.note))
    assert ok >= RECOVERED_FLOOR * TRIALS, (ok, misses[:10])


def test_a_correct_pose_stays_within_the_noise_and_the_depth_agrees(noisy_nema17):
    snapper = Snapper()
    for sample, part_name in _visible_poses(noisy_nema17)[:12]:
        part = sample.kit.parts[part_name]
        T_gt = sample.T_cam_part[part_name]
        result = snapper.snap(sample, part_name, T_gt)
        assert mssd_m(part, result.T_cam_part, T_gt) <= 0.02 * part.diameter_m, (sample.id, part_name, result.note)
        quality = depth_agreement(ModelCaster.of_mesh(part.mesh), T_gt, sample.K, sample.depth_m)
        assert quality.agreement is not None and quality.agreement > 0.8, (sample.id, part_name, quality.summary())
        assert quality.residual_mm < 5.0


def test_a_jump_past_the_bound_is_refused_and_named(noisy_nema17):
    from pvra_viz.annotation.snap import SnapSettings

    sample, part_name = _visible_poses(noisy_nema17)[0]
    T_gt = sample.T_cam_part[part_name]
    tight = Snapper(SnapSettings(max_move=0.01, max_move_m=0.0))  # 1 % of d: any real correction is past it
    result = tight.snap(sample, part_name, _dropped(T_gt, sample.kit.parts[part_name], np.random.default_rng(3),
                                                    max_m=0.015, max_deg=0))
    assert not result.kept and np.array_equal(result.T_cam_part, _dropped(T_gt, sample.kit.parts[part_name],
                                                                          np.random.default_rng(3), 0.015, 0))
    assert "refused" in result.note and "bound" in result.note


def test_the_search_cost_is_the_quality_meters_cost_and_a_batch_of_starts_refines_as_each_alone(noisy_nema17):
    """Snap's lean cost gives the quality meter's number (every pixel) or an estimate on a grid;
    the coarse pass's batch of starts gives each start what refining from it alone gives."""
    from pvra_viz.annotation.quality import depth_cost_mm
    from pvra_viz.datasets.gt_info import distance_image

    snapper = Snapper()
    rng = np.random.default_rng(5)
    for sample, part_name in _visible_poses(noisy_nema17)[:6]:
        part = sample.kit.parts[part_name]
        caster = ModelCaster.of_mesh(part.mesh)
        dist = distance_image(sample.depth_m.astype(np.float64) * 1000.0, sample.K)
        T = _dropped(sample.T_cam_part[part_name], part, rng, max_m=0.005, max_deg=5)
        full = depth_agreement(caster, T, sample.K, sample.depth_m).cost_mm
        assert depth_cost_mm(caster, T, sample.K, dist) == pytest.approx(full, rel=1e-12)
        u, v, _ = caster.render_depth(sample.K, sample.width, sample.height, T, pad=False, stride=2)
        assert len(u) and (u % 2 == 0).all() and (v % 2 == 0).all()
        assert depth_cost_mm(caster, T, sample.K, dist, stride=2) == pytest.approx(full, abs=1.0)
        xyz = snapper.observed_near(sample, part_name, T, 0.02)
        starts = [_dropped(sample.T_cam_part[part_name], part, rng, 0.01, 10) for _ in range(3)]
        batch = snapper.refiner.refine_starts(sample, part_name, xyz, starts)
        for start, (T_batch, info_batch) in zip(starts, batch):
            T_alone, info_alone = snapper.refiner.refine(sample, part_name, xyz, start)
            np.testing.assert_allclose(T_batch, T_alone, atol=1e-6)
            assert info_batch["kept"] == info_alone["kept"]
            assert info_batch["score_after"] == pytest.approx(info_alone["score_after"], rel=1e-5)


def test_the_points_of_parts_placed_already_are_left_to_them(noisy_nema17):
    """Snap with other parts' poses known (the Annotate view passes those placed) fits only the
    points none of them explains."""
    snapper = Snapper()
    neighboured = 0
    for sample, part_name in _visible_poses(noisy_nema17):
        T = sample.T_cam_part[part_name]
        placed = {p: T_p for p, T_p in sample.T_cam_part.items() if p != part_name}
        radius = 0.02 + 0.3 * sample.kit.parts[part_name].diameter_m
        every = snapper.observed_near(sample, part_name, T, radius)
        own = snapper.observed_near(sample, part_name, T, radius, placed=placed)
        assert 0 < len(own) <= len(every)
        if len(own) < 0.8 * len(every):  # a part among others: the motor under the housing, a gear on it
            neighboured += 1
            break
    assert neighboured
    for other, T_other in placed.items():
        model = snapper.refiner.icp.model(sample.kit.parts[other])
        dist, _ = model.tree.query((own - T_other[:3, 3]) @ T_other[:3, :3])
        assert dist.min() > snapper.settings.placed_m
    result = snapper.snap(sample, part_name, T, placed=placed)
    assert mssd_m(sample.kit.parts[part_name], result.T_cam_part, T) <= 0.02 * sample.kit.parts[part_name].diameter_m


def test_set_down_lays_a_nearly_flat_part_on_the_plane_and_leaves_a_tilted_or_distant_one():
    import trimesh

    from pvra_viz.annotation.snap import set_down

    box = trimesh.creation.box(extents=(0.04, 0.03, 0.02))
    hull = box.convex_hull
    normals, vertices = np.asarray(hull.facets_normal), np.asarray(hull.vertices)
    plane = np.array([0.0, -np.sin(0.3), -np.cos(0.3), 0.5])  # a table seen from above, 0.5 m off, normal up
    n = plane[:3]

    def resting(tilt_deg, gap_m):
        """The box flat on the plane, then turned by ``tilt_deg`` about its centre and lifted by ``gap_m``."""
        R_flat = Rotation.align_vectors([[0.0, 0.0, -1.0]], [-n])[0].as_matrix().T  # its -z face down
        T = geometry.make_T(R_flat, -n * plane[3] + n * 0.01)  # centre 10 mm above the plane
        T = geometry.rotation_about_axis(np.cross(n, [1.0, 0.0, 0.0]), np.radians(tilt_deg), T[:3, 3]) @ T
        lowest = ((vertices @ T[:3, :3].T + T[:3, 3]) @ n + plane[3]).min()
        T[:3, 3] += n * (gap_m - lowest)
        return T

    T = set_down(resting(4.0, 0.003), normals, vertices, np.zeros(3), plane, max_tilt_deg=6.0, max_gap_m=0.012)
    heights = (vertices @ T[:3, :3].T + T[:3, 3]) @ n + plane[3]
    assert heights.min() == pytest.approx(0.0, abs=1e-9)
    assert np.sort(heights)[:4] == pytest.approx(np.zeros(4), abs=1e-9)  # a whole face on the table
    assert T[:3, :3] @ [0.0, 0.0, -1.0] == pytest.approx(-n, abs=1e-9)
    below = set_down(resting(2.0, -0.004), normals, vertices, np.zeros(3), plane, 6.0, 0.012)
    assert ((vertices @ below[:3, :3].T + below[:3, 3]) @ n + plane[3]).min() == pytest.approx(0.0, abs=1e-9)
    assert set_down(resting(10.0, 0.0), normals, vertices, np.zeros(3), plane, 6.0, 0.012) is None  # tilted
    assert set_down(resting(1.0, 0.02), normals, vertices, np.zeros(3), plane, 6.0, 0.012) is None  # held above


def test_a_motor_lifted_along_its_sides_is_set_down_on_the_table(noisy_nema17):
    """Under the housing of the same outline the depth cannot tell the motor 4 mm up its axis from
    resting on the table: Snap sets it down and says so."""
    from pvra_viz.kits.symmetry import symmetry_axis

    snapper = Snapper()
    motors = [(s, p) for s, p in _visible_poses(noisy_nema17) if p == "Nema17" and "housing" in s.T_cam_part]
    assert len(motors) >= 3
    for sample, part_name in motors:
        part = sample.kit.parts[part_name]
        T_gt = sample.T_cam_part[part_name]
        lifted = T_gt.copy()
        lifted[:3, 3] += 0.004 * (T_gt[:3, :3] @ symmetry_axis(part)[0])
        result = snapper.snap(sample, part_name, lifted)
        assert mssd_m(part, result.T_cam_part, T_gt) <= 0.01 * part.diameter_m, (sample.id, result.note)
        assert result.kept and "set down on the table" in result.note


def test_the_depth_template_finds_a_small_part_dropped_most_of_its_size_away(noisy_nema17):
    """The sun gear (27 mm) dropped 15-20 mm off: ICP fits the motor's face beside it; the rendered
    depth shifted over the image finds it within a few millimetres."""
    from pvra_viz.annotation.snap import depth_template_starts

    gears = [(s, p) for s, p in _visible_poses(noisy_nema17) if p == "sun_gear"]
    assert gears
    rng = np.random.default_rng(1)
    found = tries = 0
    for trial in range(12):
        sample, part_name = gears[trial % len(gears)]
        part = sample.kit.parts[part_name]
        T_gt = sample.T_cam_part[part_name]
        direction = rng.normal(size=3)
        T0 = T_gt.copy()
        T0[:3, 3] += direction / np.linalg.norm(direction) * rng.uniform(0.015, 0.02)
        matches = depth_template_starts(ModelCaster.of_mesh(part.mesh), sample.K, sample.depth_m, T0,
                                        0.02 + 0.1 * part.diameter_m, k=3, spacing_m=0.004)
        assert 1 <= len(matches) <= 3
        for T in matches:
            assert np.array_equal(T[:3, :3], T0[:3, :3])  # a translation of the drop
        tries += 1
        found += min(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) for T in matches) <= 0.004
    assert found >= 0.75 * tries, (found, tries)
