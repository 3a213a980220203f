"""The sample model: back-projection, normals, sampling and role labels on frames with known geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pvra_viz.datasets.sample import PointCloud, Sample, depth_normals, grid_stride, normal_image
from pvra_viz.kits.demo import demo_kit
from pvra_viz.roles import ROLE_BACKGROUND, ROLE_BASE, ROLE_TARGET

W, H = 64, 48
K = np.array([[50.0, 0.0, 31.5], [0.0, 52.0, 23.0], [0.0, 0.0, 1.0]])


def plane_depth(n: np.ndarray, d: float) -> np.ndarray:
    """Depth of the plane n . p = d seen by K (p on the pixel ray r: z = d / (n . r))."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    return (d / (r @ n)).astype(np.float32)


def make_sample(depth, labels=None, step=2, rgb=None) -> Sample:
    kit = demo_kit()
    labels = np.zeros(depth.shape, np.uint8) if labels is None else labels
    rgb = np.zeros(depth.shape + (3,), np.uint8) if rgb is None else rgb
    return Sample("test/0", step, 0, kit, rgb, depth, K, {}, labels, "test")


def test_back_projection_is_the_inverse_of_projection():
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, -0.5)
    pc = make_sample(depth).point_cloud()
    assert len(pc) == W * H
    p = pc.xyz.astype(float)
    uv = p[:, :2] / p[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    v, u = np.divmod(pc.pixel, W)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)
    np.testing.assert_allclose(p @ n, -0.5, atol=1e-5)  # all points on the plane


@pytest.mark.parametrize("sampled", [False, True])
def test_normals_of_a_tilted_plane_face_the_camera(sampled):
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)  # towards the camera: n . p < 0 for points in front
    depth = plane_depth(n, -0.5)
    pc = make_sample(depth).point_cloud(500 if sampled else None, seed=3)
    np.testing.assert_allclose(pc.normals, np.broadcast_to(n, pc.normals.shape), atol=2e-3)
    assert np.all(np.einsum("ij,ij->i", pc.normals, pc.xyz) < 0)
    np.testing.assert_allclose(np.linalg.norm(pc.normals, axis=1), 1, atol=1e-5)


def test_normals_at_a_depth_step_use_the_side_they_are_on():
    depth = np.full((H, W), 0.5, np.float32)
    depth[:, W // 2:] = 0.8  # a step: two fronto-parallel planes
    depth[10, 10] = 0  # a hole
    u = np.arange(W)
    v = np.full(W, 20)
    nrm = depth_normals(depth, K, u, v, depth[v, u])
    # Fronto-parallel on both sides, even right at the step: the far neighbour is not used.
    facing = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(nrm[:, :2] / -nrm[:, 2:3], 0 * nrm[:, :2], atol=1e-6)
    np.testing.assert_allclose(nrm, np.broadcast_to(facing, nrm.shape), atol=1e-6)
    full = normal_image(depth, K).reshape(-1, 3)
    assert np.all(np.isfinite(full))
    np.testing.assert_allclose(full[depth.reshape(-1) > 0], np.broadcast_to(facing, (int((depth > 0).sum()), 3)), atol=1e-6)


def test_whole_image_and_gathered_normals_agree():
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    depth = (0.4 + 0.05 * np.sin(u / 7.0) + 0.03 * np.cos(v / 5.0) + 0.2 * (u > 40)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0
    idx = np.flatnonzero(depth.reshape(-1) > 0)
    vv, uu = np.divmod(idx, W)
    a = depth_normals(depth, K, uu, vv, depth.reshape(-1)[idx])
    b = normal_image(depth, K).reshape(-1, 3)[idx]
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_sampling_is_seeded_and_pads_when_short():
    depth = np.full((H, W), 0.5, np.float32)
    s = make_sample(depth)
    a, b, c = s.point_cloud(100, seed=1), s.point_cloud(100, seed=1), s.point_cloud(100, seed=2)
    np.testing.assert_array_equal(a.pixel, b.pixel)
    assert not np.array_equal(a.pixel, c.pixel)
    assert len(np.unique(a.pixel)) == 100
    depth[:] = 0
    depth[0, :10] = 0.5  # 10 valid pixels, 50 asked: PVN3D pads by repetition
    p = make_sample(depth).point_cloud(50, seed=0)
    assert len(p) == 50 and set(p.pixel.tolist()) <= set(range(10))


def test_no_valid_depth_gives_an_empty_cloud():
    s = make_sample(np.zeros((H, W), np.float32))
    for pc in (s.point_cloud(), s.point_cloud(128)):
        assert len(pc) == 0
        assert pc.xyz.shape == (0, 3) and pc.xyz.dtype == np.float32 and pc.part.dtype == np.int16
    assert len(PointCloud.empty()) == 0


def test_roles_follow_the_step():
    kit = demo_kit()
    labels = np.zeros((H, W), np.uint8)
    for i in range(len(kit.order)):
        labels[:, i * 10:(i + 1) * 10] = i + 1  # a band per part, the rest background
    depth = np.full((H, W), 0.5, np.float32)
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    for step in range(1, kit.n_steps + 1):
        s = make_sample(depth, labels, step=step, rgb=rgb)
        st = kit.step(step)
        assert (s.target, s.base) == (st.target, st.base)
        roles = s.roles()
        assert roles.dtype == np.uint8
        assert np.all(roles[labels == kit.order.index(st.target) + 1] == ROLE_TARGET)
        assert np.all(roles[labels == kit.order.index(st.base) + 1] == ROLE_BASE)
        others = ~np.isin(labels, [kit.order.index(st.target) + 1, kit.order.index(st.base) + 1])
        assert np.all(roles[others] == ROLE_BACKGROUND)
        for pc in (s.point_cloud(), s.point_cloud(300, seed=step)):
            assert pc.role.dtype == np.uint8 and pc.part.dtype == np.int16 and pc.pixel.dtype == np.int64
            np.testing.assert_array_equal(pc.role, roles.reshape(-1)[pc.pixel])
            np.testing.assert_array_equal(pc.part, labels.reshape(-1)[pc.pixel].astype(np.int16) - 1)
            np.testing.assert_array_equal(pc.rgb, rgb.reshape(-1, 3)[pc.pixel])
            assert pc.part.min() == -1 and pc.part.max() == len(kit.order) - 1


@pytest.mark.parametrize("n_points", [None, 300])  # the whole-image path and the gathered one
def test_a_cloud_without_normals_has_the_same_points(n_points):
    """The viewer's display path skips the normals; the points, colours and labels stay bit-identical."""
    n = np.array([0.3, -0.2, -1.0])
    depth = plane_depth(n / np.linalg.norm(n), -0.5)
    depth[5:9, 10:20] = 0  # some pixels without depth
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 4, depth.shape).astype(np.uint8)
    s = make_sample(depth, labels, rgb=rng.integers(0, 255, depth.shape + (3,)).astype(np.uint8))
    full, bare = s.point_cloud(n_points, seed=3), s.point_cloud(n_points, seed=3, normals=False)
    assert bare.normals is None and full.normals.shape == (len(full), 3)
    assert bare.xyz.dtype == np.float32
    for field in ("xyz", "rgb", "role", "part", "pixel"):
        assert np.array_equal(getattr(full, field), getattr(bare, field)), field


def test_grid_stride_is_the_smallest_that_fits():
    assert grid_stride(480, 640, 120_000) == 2  # 240 x 320 = 76,800 (every pixel is 307,200)
    assert grid_stride(240, 320, 120_000) == 1  # 76,800 fit as they are
    assert grid_stride(720, 1280, 120_000) == 3  # 240 x 427 = 102,480
    assert grid_stride(720, 1280, 100_000) == 4  # 180 x 320 = 57,600
    assert grid_stride(7, 7, 16) == 2  # rows and columns 0, 2, 4, 6: 4 x 4
    with pytest.raises(ValueError, match="max_points"):
        grid_stride(10, 10, 0)


def test_a_grid_cloud_keeps_the_parts_a_band_around_them_and_every_sth_pixel_of_the_rest():
    """A display's thinning: the full cloud's target and base points and the background within s
    pixels of them (a display draws the grid's points s times larger: next to a part they would
    cover its edge), and the rest of the background at every s-th row and column (the same pixels
    and labels; positions within float32 rounding, the two back-projection paths order their
    arithmetic differently)."""
    rng = np.random.default_rng(4)
    depth = np.full((H, W), 0.5, np.float32)
    depth[10:20, 5:30] = 0  # some pixels without depth: the grid skips them too
    labels = np.zeros(depth.shape, np.uint8)
    labels[25:40, 35:55] = rng.integers(0, 6, (15, 20))  # the parts (and some background) in one place
    s = make_sample(depth, labels, step=2, rgb=rng.integers(0, 255, depth.shape + (3,)).astype(np.uint8))
    full = s.point_cloud(normals=False)
    part = full.role != ROLE_BACKGROUND
    assert 0 < part.sum() < len(full)
    parts_img = (s.roles() != ROLE_BACKGROUND).astype(np.uint8)
    for budget, stride in ((H * W, 1), (1000, 2), (400, 3)):  # 48 x 64; 24 x 32 = 768; 16 x 22 = 352
        grid = s.point_cloud(normals=False, background_grid_points=budget)
        v, u = np.divmod(full.pixel, W)
        near = cv2.dilate(parts_img, np.ones((2 * stride + 1, 2 * stride + 1), np.uint8)).reshape(-1)[full.pixel] > 0
        keep = part | (near if stride > 1 else False) | ((v % stride == 0) & (u % stride == 0))
        np.testing.assert_array_equal(grid.pixel, full.pixel[keep])
        for field in ("rgb", "role", "part"):
            np.testing.assert_array_equal(getattr(grid, field), getattr(full, field)[keep])
        np.testing.assert_allclose(grid.xyz, full.xyz[keep], atol=1e-7)
        assert ((grid.role == ROLE_BACKGROUND) & ~near[keep]).sum() <= budget
        assert (grid.role != ROLE_BACKGROUND).sum() == part.sum()
