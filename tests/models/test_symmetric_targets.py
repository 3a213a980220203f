"""Symmetry-correct training targets: the offset loss does not punish a prediction for choosing
another symmetry-equivalent pose, the assembled pose's reference follows the base's group, and the
symmetry cache is not fooled by a reused object id."""

from __future__ import annotations

import gc

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from pvra_viz.geometry import rotation_about_axis
from pvra_viz.kits.demo import demo_kit
from pvra_viz.models import targets
from pvra_viz.models.data import collate, example, make_view
from pvra_viz.models.loss import offset_targets, symmetric_offset_l1
from pvra_viz.models.targets import (assembled_canonical_pose, canonical_pose, equivalent_keypoints,
                                     part_symmetries)
from tests.models.conftest import tiny_config


def _pose(rng, z=0.4):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), z]
    return T


def _loss(pred, xyz, sets, d, mask):
    valid = torch.ones(sets.shape[:2], dtype=torch.bool)
    return float(symmetric_offset_l1(pred, xyz, sets, valid, d, mask))


def test_the_offset_loss_is_the_same_for_every_symmetry_equivalent_ground_truth(demo_keypoints):
    kit = demo_kit()
    rng = np.random.default_rng(0)
    target, base = "sun_gear", "Nema17"  # 12-fold on 4-fold
    T_t, T_b = _pose(rng), _pose(rng)
    sets_t, sets_a = equivalent_keypoints(kit, demo_keypoints, target, base, T_t, T_b)
    assert len(sets_t) == 12 and len(sets_a) == 12
    xyz = torch.from_numpy(rng.normal(0, 0.03, (1, 300, 3)).astype(np.float32)) + torch.tensor([0, 0, 0.4])
    d = torch.tensor([kit.parts[target].diameter_m], dtype=torch.float32)
    mask = torch.ones(1, 300, dtype=torch.bool)
    pred = torch.randn(1, 300, 8, 3) * 0.1
    reference_t = _loss(pred, xyz, torch.from_numpy(sets_t[None]).float(), d, mask)
    reference_a = _loss(pred, xyz, torch.from_numpy(sets_a[None]).float(), d, mask)
    for S_t in part_symmetries(kit, target)[1:]:
        for S_b in part_symmetries(kit, base)[:2]:
            # The same scene described by another equivalent pose of the target and of the base.
            rt, ra = equivalent_keypoints(kit, demo_keypoints, target, base, T_t @ S_t, T_b @ S_b)
            assert abs(_loss(pred, xyz, torch.from_numpy(rt[None]).float(), d, mask) - reference_t) < 1e-6
            assert abs(_loss(pred, xyz, torch.from_numpy(ra[None]).float(), d, mask) - reference_a) < 1e-6
    # A network that predicts exactly the offsets of any equivalent set has zero loss.
    for g in (0, 3, 11):
        exact = offset_targets(xyz, torch.from_numpy(sets_t[None, g:g + 1]).float(), d)[:, 0]
        assert _loss(exact, xyz, torch.from_numpy(sets_t[None]).float(), d, mask) < 1e-6
        # ... while a single-set (canonical) L1 against the first set punishes it.
        if g:
            assert _loss(exact, xyz, torch.from_numpy(sets_t[None, :1]).float(), d, mask) > 0.05


def test_the_loss_picks_one_equivalent_per_view_and_weights_views_by_their_points():
    rng = np.random.default_rng(1)
    xyz = torch.from_numpy(rng.normal(0, 0.03, (2, 50, 3)).astype(np.float32))
    sets = torch.from_numpy(rng.normal(0, 0.03, (2, 3, 4, 3)).astype(np.float32))
    d = torch.tensor([0.05, 0.05])
    # View 0: half its points predict set 1, half set 2: the minimum is over whole sets, so it
    # is not zero (its votes would split); view 1 has no supervised point.
    off = offset_targets(xyz, sets, d)
    pred = torch.cat([off[:, 1, :25], off[:, 2, 25:]], dim=1)
    mask = torch.zeros(2, 50, dtype=torch.bool)
    mask[0] = True
    valid = torch.ones(2, 3, dtype=torch.bool)
    mixed = float(symmetric_offset_l1(pred, xyz, sets, valid, d, mask))
    assert mixed > 0.01
    # Padding entries (valid False) never win, even when they would match exactly.
    valid[0, 1:] = False
    assert float(symmetric_offset_l1(off[:, 1], xyz, sets, valid, d, mask)) > 0.01
    assert float(symmetric_offset_l1(off[:, 0], xyz, sets, valid, d, mask)) < 1e-6


def test_the_assembled_reference_follows_the_base_group_not_the_target_group():
    kit = demo_kit()
    rng = np.random.default_rng(2)
    target, base = "sun_gear", "Nema17"
    S_base, S_target = part_symmetries(kit, base), part_symmetries(kit, target)
    assert len(S_base) == 4 and len(S_target) == 12
    T_bt = kit.T_base_target(target)
    axis = np.array([0.0, 0.0, 1.0])  # the demo parts' symmetry axis
    for _ in range(10):
        T_b = _pose(rng)
        ref = assembled_canonical_pose(kit, target, base, T_b)
        # Views of the base that look the same give the same assembled reference ...
        for S in S_base[1:]:
            np.testing.assert_allclose(assembled_canonical_pose(kit, target, base, T_b @ S), ref, atol=1e-9)
        # ... which is the base's canonical pose carried by the kit: it moves with the base
        # smoothly inside the base's 90-degree window, where the target's 30-degree window
        # (the old rule) jumps.
        np.testing.assert_allclose(ref, canonical_pose(T_b, S_base) @ T_bt, atol=1e-12)
    jumps_base, jumps_target = 0, 0
    T_b = _pose(np.random.default_rng(3))
    prev_b = prev_t = None
    for deg in np.arange(0, 360, 2.0):
        T = T_b @ rotation_about_axis(axis, np.radians(deg))
        a = assembled_canonical_pose(kit, target, base, T)[:3, :3]
        o = canonical_pose(T @ T_bt, S_target)[:3, :3]
        if prev_b is not None:
            jumps_base += np.degrees(Rotation.from_matrix(a @ prev_b.T).magnitude()) > 5
            jumps_target += np.degrees(Rotation.from_matrix(o @ prev_t.T).magnitude()) > 5
        prev_b, prev_t = a, o
    assert jumps_base <= 4 < jumps_target  # one jump per 90 degrees at most, against one per 30


def test_training_views_carry_every_equivalent_set_and_collate_pads_them(demo_small_dataset, demo_keypoints):
    cfg = tiny_config()
    items, sizes = [], []
    for step, index in list(demo_small_dataset.keys())[::2]:
        sample = demo_small_dataset.sample(step, index)
        view = make_view(sample, cfg, demo_keypoints)
        ex = example(view, cfg, np.random.default_rng(0), augment=False)
        S = len(part_symmetries(sample.kit, sample.target))
        assert len(ex["kp_target"]) == S
        np.testing.assert_allclose(ex["kp_target"][0].numpy(),
                                   demo_keypoints.points[sample.target] @ sample.T_cam_part[sample.target][:3, :3].T
                                   + sample.T_cam_part[sample.target][:3, 3], atol=1e-6)
        items.append(ex)
        sizes.append(S)
    batch = collate(items)
    assert batch["kp_target"].shape[1] == max(sizes)
    assert batch["kp_target_valid"].sum(1).tolist() == sizes


def test_the_symmetry_cache_is_not_fooled_by_a_reused_id():
    kit = demo_kit()
    S = part_symmetries(kit, "sun_gear")
    # An entry under this kit's id whose kit is gone (what id reuse looks like) is not used.
    class Gone:
        pass
    g = Gone()
    import weakref
    targets._SYMMETRY_CACHE[(id(kit), "sun_gear", 0.0)] = (weakref.ref(g), np.eye(4)[None])
    del g
    gc.collect()
    np.testing.assert_allclose(part_symmetries(kit, "sun_gear"), S)


def test_continuous_symmetries_train_on_the_real_nema17_kit(nema17_spec, tmp_path):
    """The real kit declares a continuous symmetry for every part: its equivalent sets are the
    10-degree steps about the axis, and a training step's loss is finite and differentiable."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.synth import SynthConfig, generate
    from pvra_viz.kits.spec import load_spec
    from pvra_viz.models.data import TrainingViews
    from pvra_viz.models.loss import pvra_loss
    from pvra_viz.models.network import PvraNet
    from tests.models.conftest import fps_keypoints

    kit = load_spec(nema17_spec)
    generate(kit, tmp_path / "d", SynthConfig(width=160, height=120, views_per_step=1, seed=4), progress=False)
    dataset = open_dataset(tmp_path / "d")
    cfg = tiny_config()
    views = TrainingViews(dataset, cfg, fps_keypoints(dataset.kit), augment=False)
    batch = collate([views[i] for i in range(len(views))])
    assert batch["kp_target"].shape[1] == 36 and int(batch["kp_assembled_valid"].sum(1).min()) >= 36
    torch.manual_seed(0)
    net = PvraNet(cfg)
    out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
    losses = pvra_loss(out, batch, cfg.seg_role_weights)
    losses["loss"].backward()
    assert all(torch.isfinite(v) for v in losses.values())
