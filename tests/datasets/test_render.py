"""The ray-casting renderer and the generator's scene rules, on scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pvra_viz import geometry
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.check import check_dataset
from pvra_viz.datasets.noise import NoiseModel, depth_edges, fast_normal, noisy_depth
from pvra_viz.datasets.render import HIT_FLOOR, HIT_TABLE, Camera, Lighting, Material, Renderer, SceneObject, Table
from pvra_viz.datasets.synth import SceneSampler, SynthConfig
from pvra_viz.kits.demo import demo_kit

W, H = 80, 60
K = np.array([[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])
TABLE_Z = 0.838


def looking_down(height: float) -> Camera:
    # Optical z = world -z, optical x = world x, optical y = world -y.
    T = geometry.make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, height])
    return Camera(K, W, H, T)


def box_scene(size: float = 0.04) -> Renderer:
    box = trimesh.creation.box(extents=[size] * 3)
    v = np.asarray(box.vertices) + [0, 0, TABLE_Z + size / 2]
    return Renderer([SceneObject("box", 1, v, np.asarray(box.faces), Material((0.5, 0.5, 0.5)))],
                    Table(z=TABLE_Z, texture=None))


def test_depth_labels_and_colour_are_exact():
    cam = looking_down(TABLE_Z + 0.3)
    frame = box_scene().render(cam, Lighting(np.array([0.0, 0.0, 1.0]), ambient=0.2, diffuse=0.8, shadows=False))
    centre = frame.depth[30, 40]
    assert centre == pytest.approx(0.3 - 0.04, abs=1e-6)  # the box top
    assert frame.labels[30, 40] == 1 and frame.labels[0, 0] == 0
    assert frame.depth[0, 0] == pytest.approx(0.3, abs=1e-6)  # the table, analytically
    assert frame.hit[0, 0] == HIT_TABLE
    # The box spans +-0.02 m at 0.26 m: +-4.6 px around the centre.
    cols = np.flatnonzero(frame.labels[30] == 1)
    assert cols.min() == 36 and cols.max() == 44
    # Lambert under a light from the camera: top face fully lit.
    np.testing.assert_allclose(frame.rgb[30, 40], 0.5 * (0.2 + 0.8) + 0.1, atol=1e-5)
    np.testing.assert_allclose(frame.cos_view[30, 40], 1.0, atol=1e-6)


def test_back_projected_depth_lands_on_the_box():
    cam = looking_down(TABLE_Z + 0.25)
    frame = box_scene().render(cam, Lighting(np.array([0.3, 0.2, 1.0])))
    v, u = np.nonzero(frame.labels == 1)
    z = frame.depth[v, u]
    p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    p_world = geometry.transform_points(cam.T_world_cam, p_cam)
    top = np.abs(p_world[:, 2] - (TABLE_Z + 0.04)) < 1e-5
    assert top.mean() > 0.9 and np.all(np.abs(p_world[:, :2]) <= 0.02 + 1e-6)


def test_shadows_and_amodal_masks():
    cam = looking_down(TABLE_Z + 0.3)
    r = box_scene()
    light = Lighting(np.array([1.0, 0.0, 1.0]) / np.sqrt(2), ambient=0.3, diffuse=0.7, shadows=True)
    frame = r.render(cam, light)
    # The light comes from +x: the shadow falls towards -x, next to the box (u < 36).
    shadowed, lit = frame.rgb[30, 32].mean(), frame.rgb[30, 48].mean()
    assert shadowed < 0.7 * lit
    np.testing.assert_array_equal(r.amodal_mask(cam, 0), frame.labels == 1)  # nothing occludes it


def test_rays_above_the_horizon_and_past_the_table():
    # A camera past the table's edge looking away from it: the upper half sees nothing, the lower the floor.
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical z = world x, y = -world z
    cam = Camera(K, W, H, geometry.make_T(R, [0.5, 0.0, 1.0]), max_depth=3.0)
    frame = box_scene().render(cam, Lighting(np.array([0.0, 0.0, 1.0])))
    assert np.all(frame.depth[:30] == 0)  # up: no hit
    assert np.all(frame.hit[31:] == HIT_FLOOR)
    v = np.arange(31, H)
    expected = 1.0 / ((v - K[1, 2]) / K[1, 1])  # the floor z = 0 seen from 1 m up
    far = expected > 3.0
    np.testing.assert_allclose(frame.depth[31:, 40][~far], expected[~far], rtol=1e-5)
    assert np.all(frame.depth[31:, 40][far] == 0)  # beyond the sensor range


def test_noise_model_statistics():
    rng = np.random.default_rng(0)
    n = fast_normal(rng, (400, 500))
    assert abs(float(n.mean())) < 0.01 and abs(float(n.std()) - 1) < 0.01
    depth = np.full((200, 200), 0.4, np.float32)
    depth[:, 100:] = 0.6
    model = NoiseModel(holes=0.0, grazing_dropout=0.0)
    noisy = noisy_depth(depth, np.ones_like(depth), np.random.default_rng(1), model)
    interior = noisy[:, 10:90][noisy[:, 10:90] > 0] - 0.4
    assert abs(float(interior.std()) - 0.001) < 0.0001  # 1 mm at 0.4 m
    edge = depth_edges(depth, model.edge_jump)
    assert edge[:, 99:101].all() and not edge[:, :98].any()
    dropped = (noisy[:, 99:101] == 0).mean()
    assert 0.3 < dropped < 0.7  # half the edge band goes missing


def test_layouts_do_not_overlap_and_keep_the_assembly_together():
    kit = demo_kit()
    sampler = SceneSampler(kit, SynthConfig(distractors=3))
    for step in range(1, kit.n_steps + 1):
        for seed in range(5):
            layout = sampler.layout(step, np.random.default_rng(seed))
            boxes = []
            for obj in layout.objects:
                boxes.append((obj.name, obj.vertices[:, :2].min(0), obj.vertices[:, :2].max(0), obj.vertices[:, 2].min()))
                assert obj.vertices[:, 2].min() == pytest.approx(TABLE_Z, abs=1e-6) or obj.name in kit.order[1:step]
            # Loose things (target, parts to come, distractors) keep a gap to everything else.
            loose = [b for b in boxes if b[0] not in kit.order[:step]]
            assembly_xy = layout.T_world_part[kit.order[0]][:2, 3]
            for name, lo, hi, _ in loose:
                centre = (lo + hi) / 2
                assert np.linalg.norm(centre - assembly_xy) > 0.01, name


def test_empty_target_is_counted_not_fatal(nema17_6dapose, tmp_path, copy_of):
    root = copy_of(nema17_6dapose, tmp_path)
    seg_path = root / "stage_1" / "seg_maps" / "0_seg_map.npy"
    seg = np.load(seg_path)
    seg[seg == 2] = 0  # the sun gear (target of step 1) hidden, as behind the motor in ~1 view in 10
    np.save(seg_path, seg)
    ds = open_dataset(root)
    s = ds.sample(1, 0)
    assert not s.mask("sun_gear").any()
    pc = s.point_cloud(1000)
    assert not np.any(pc.part == 1)
    result = check_dataset(ds, progress=False)
    assert result["empty_target"] == 1 and result["steps"][1]["empty_target"] == 1 and result["ok"]


def test_depth_edges_is_its_definition_window_by_window():
    """A pixel is an edge where its 3x3 window (cut at the image's border) spans more than the jump
    plus 2 % of its depth, or mixes pixels with depth and without: checked window by window on
    a frame with steps, slopes, holes and a hole at the border."""
    rng = np.random.default_rng(4)
    z = np.full((40, 50), 0.5, np.float32)
    z[10:25, 12:30] = 0.47  # a step of 3 cm
    z[:, 35:] += np.linspace(0, 0.02, 15, dtype=np.float32)  # a slope: no edge
    z += rng.normal(0, 0.002, z.shape).astype(np.float32)
    z[rng.random(z.shape) < 0.05] = 0  # holes
    z[0, :5] = 0  # at the border
    jump = 0.01
    expected = np.zeros(z.shape, bool)
    for r in range(z.shape[0]):
        for c in range(z.shape[1]):
            win = z[max(r - 1, 0): r + 2, max(c - 1, 0): c + 2]
            valid = win > 0
            expected[r, c] = (win.max() - win.min() > jump + 0.02 * z[r, c]) or (valid.any() and not valid.all())
    np.testing.assert_array_equal(depth_edges(z, jump), expected)
    assert expected[10, 20] and not expected[30, 40]  # the step's edge is one, the slope is not


def test_random_bytes_are_the_generators_own_bytes_and_leave_it_where_bytes_would():
    """The fast path draws the same bytes as ``Generator.bytes`` and leaves the same state, for any
    length and after a half-used 32-bit word (where it must fall back); a numpy that draws bytes
    otherwise fails here, not in a robustness table."""
    from pvra_viz.datasets.noise import random_bytes

    for n in (0, 8, 16, 24, 307200, 921600, 7, 13, 1001):
        for prime in (None, "uint32", "double"):
            a, b = np.random.default_rng(n + 1), np.random.default_rng(n + 1)
            for g in (a, b):
                if prime == "uint32":
                    g.integers(0, 2 ** 32, dtype=np.uint32)  # leaves half a 64-bit output buffered
                elif prime == "double":
                    g.random()
            expected = np.frombuffer(a.bytes(n), np.uint8)
            np.testing.assert_array_equal(random_bytes(b, n), expected)
            assert a.random() == b.random() and a.integers(0, 2 ** 32, dtype=np.uint32) == b.integers(
                0, 2 ** 32, dtype=np.uint32)
