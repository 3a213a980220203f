"""The twist code (cos n phi, sin n phi): the same for every symmetry-equivalent pose, turning with
the part, undefined where the axis points along the image's x; the loss on it; the network's
fourth head; and the predictor turning its keypoint pose to the code its points vote for."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pvra_viz.geometry import rotation_about_axis
from pvra_viz.kits.demo import demo_kit
from pvra_viz.models.config import ModelConfig
from pvra_viz.models.loss import pvra_loss, twist_l1
from pvra_viz.models.network import PvraNet
from pvra_viz.models.targets import part_symmetries
from pvra_viz.models.twist import apply_twist, twist_angle, twist_code
from tests.models.conftest import tiny_config


def _upright_pose(yaw_rad: float, tilt_deg: float = 130.0) -> np.ndarray:
    """A part standing on a table seen from above at an angle: its axis points back up at the camera."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix() @ Rotation.from_euler("z", yaw_rad).as_matrix()
    T[:3, 3] = [0.01, -0.02, 0.45]
    return T


@pytest.mark.parametrize("part_name, n", [("sun_gear", 12), ("carrier", 4)])
def test_the_code_is_the_same_for_every_equivalent_pose_and_turns_n_times_with_the_part(part_name, n):
    part = demo_kit().parts[part_name]
    T = _upright_pose(0.3)
    code, weight = twist_code(part, T)
    assert weight == 1.0 and abs(np.linalg.norm(code) - 1) < 1e-6
    for S in part_symmetries(demo_kit(), part_name)[1:]:
        other, _ = twist_code(part, T @ S)
        assert np.allclose(other, code, atol=1e-5)
    # Turning the part by delta about its axis turns the code by n * delta: no jump anywhere.
    for delta in np.radians([1.0, 7.0, 13.0]):
        turned, _ = twist_code(part, T @ rotation_about_axis(np.array([0, 0, 1.0]), delta))
        expected = math.atan2(code[1], code[0]) + n * delta
        assert np.allclose(turned, [math.cos(expected), math.sin(expected)], atol=1e-5)


def test_no_code_where_it_means_nothing():
    kit = demo_kit()
    # The axis along the image's x: the reference direction is undefined.
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    assert twist_angle(T[:3, :3], np.array([0, 0, 1.0])) is None
    assert twist_code(kit.parts["carrier"], T)[1] == 0.0
    # A part with a continuous symmetry has no observable twist; one without symmetry needs no code.
    part = kit.parts["carrier"]
    from pvra_viz.kits.spec import ContinuousSymmetry, Part

    round_part = Part("round", part.mesh, symmetries_continuous=[ContinuousSymmetry(np.array([0, 0, 1.0]), np.zeros(3))])
    plain = Part("plain", part.mesh)
    for p in (round_part, plain):
        assert twist_code(p, _upright_pose(0.2))[1] == 0.0
        T0 = _upright_pose(0.2)
        assert np.array_equal(apply_twist(p, T0, np.array([1.0, 0.0]))[0], T0)


@pytest.mark.parametrize("part_name", ["sun_gear", "carrier"])
def test_apply_twist_turns_a_pose_about_its_axis_to_the_code(part_name):
    part = demo_kit().parts[part_name]
    truth = _upright_pose(0.4)
    code, _ = twist_code(part, truth)
    axis = np.array([0, 0, 1.0])
    wrong = truth @ rotation_about_axis(axis, math.radians(11.0))   # 11 degrees off about the axis
    fixed, info = apply_twist(part, wrong, code)
    assert info["applied"] and abs(abs(info["turn_deg"]) - 11.0) < 1e-6
    # The turned pose is the truth (or an equivalent of it: the code cannot tell them apart).
    R_err = [Rotation.from_matrix((truth @ S)[:3, :3].T @ fixed[:3, :3]).magnitude()
             for S in part_symmetries(demo_kit(), part_name)]
    assert math.degrees(min(R_err)) < 1e-4
    # The axis point (the part origin here) stays where it was: the turn is about the axis only.
    assert np.allclose(fixed[:3, 3], wrong[:3, 3])
    # A pose that already has the code is left as it is.
    same, info = apply_twist(part, truth, code)
    assert abs(info["turn_deg"]) < 1e-6 and np.allclose(same, truth)


def test_the_twist_loss_is_zero_at_the_code_and_counts_only_target_points_of_views_with_a_code():
    code = torch.tensor([[0.6, 0.8], [1.0, 0.0]])
    mask = torch.zeros(2, 5, dtype=torch.bool)
    mask[:, :3] = True
    pred = code[:, None, :].repeat(1, 5, 1).clone()
    pred[:, 3:] = 9.0                          # non-target points: not supervised
    assert float(twist_l1(pred, code, torch.ones(2), mask)) == 0.0
    pred[1, :3] = torch.tensor([0.0, 1.0])     # view 1 wrong by L1 = 2 per point
    assert abs(float(twist_l1(pred, code, torch.ones(2), mask)) - 1.0) < 1e-6   # mean over 6 points
    assert float(twist_l1(pred, code, torch.tensor([1.0, 0.0]), mask)) == 0.0   # view 1 has no code


def test_the_twist_head_is_an_option_off_by_default_and_for_configs_from_before_it():
    # Off in the presets: the A/B of issue 16 measured it worse at equal budget (BENCHMARKS.md).
    assert not ModelConfig.from_preset("small").twist_code and not ModelConfig.from_preset("paper").twist_code
    old = ModelConfig.from_preset("small").to_dict()
    del old["twist_code"], old["twist_loss_weight"], old["twist_min_resultant"]
    assert not ModelConfig.from_dict(old).twist_code   # a checkpoint written before the head: rebuilt without it
    net = PvraNet(tiny_config(twist_code=True)).eval()
    B, N = 2, 256
    with torch.no_grad():
        out = net(torch.randn(B, N, 3) * 0.05, torch.randn(B, N, 6), torch.rand(B, N, 2) * 60, torch.rand(B, 3, 60, 80),
                  torch.tensor([1, 3]))
    assert out["twist"].shape == (B, N, 2)
    assert "twist" not in PvraNet(tiny_config(twist_code=False)).eval()(
        torch.randn(1, N, 3) * 0.05, torch.randn(1, N, 6), torch.rand(1, N, 2) * 60, torch.rand(1, 3, 60, 80),
        torch.tensor([1]))


def test_training_examples_carry_the_twist_target(demo_small_dataset, demo_keypoints):
    from pvra_viz.models.data import collate, example, make_view

    cfg = tiny_config(twist_code=True)
    sample = demo_small_dataset.sample(1, 0)   # the sun gear onto the motor
    view = make_view(sample, cfg, demo_keypoints)
    expected, weight = twist_code(sample.kit.parts[sample.target], sample.T_cam_part[sample.target])
    assert view.twist_weight == weight and np.allclose(view.twist, expected)
    batch = collate([example(view, cfg, np.random.default_rng(0), augment=True)] * 2)
    assert batch["twist"].shape == (2, 2) and batch["twist_weight"].shape == (2,)
    net = PvraNet(cfg)
    out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
    losses = pvra_loss(out, batch, cfg.seg_role_weights, cfg.twist_loss_weight)
    assert float(losses["twist"].detach()) > 0 and torch.isfinite(losses["loss"])
    without = pvra_loss(out, batch, cfg.seg_role_weights, 0.0)
    assert float((losses["loss"] - without["loss"]).detach()) == pytest.approx(float(losses["twist"].detach()) / 4, rel=1e-5)


def _decode_with(sample, keypoints, T_voted, codes):
    """Decode what a network would output whose keypoint offsets vote for ``T_voted`` and whose
    target points say ``codes`` (N, 2)."""
    from pvra_viz.models import preprocess
    from pvra_viz.models.data import example, make_view
    from pvra_viz.models.loss import offset_targets
    from pvra_viz.predictors.pvra import decode

    cfg = tiny_config(n_points=1024, max_candidates=8192, twist_code=True)
    view = make_view(sample, cfg, keypoints)
    ex = example(view, cfg, np.random.default_rng(0), augment=False)
    idx = preprocess.draw(view.cands, cfg.n_points, np.random.default_rng(0))
    kp = keypoints.points[sample.target]
    voted = torch.from_numpy((kp @ T_voted[:3, :3].T + T_voted[:3, 3]).astype(np.float32))
    kpof = offset_targets(ex["xyz"][None], voted[None, None], ex["diameter"][None])[0, 0].numpy()
    akpof = offset_targets(ex["xyz"][None], ex["kp_assembled"][None, :1], ex["diameter"][None])[0, 0].numpy()
    out = {"seg": np.eye(3)[ex["role"].numpy()] * 20.0, "kpof": kpof, "akpof": akpof, "twist": codes(len(idx))}
    return decode(out, ex["xyz"].numpy(), view.cands.pixel[idx], sample, keypoints, cfg, "exact")


def test_the_predictor_turns_its_keypoint_pose_to_the_twist_its_points_vote_for(demo_small_dataset, demo_keypoints):
    from pvra_viz.metrics.errors import score_sample

    sample = demo_small_dataset.sample(3, 0)   # the carrier, 4-fold
    T_gt = sample.T_cam_part[sample.target]
    part = sample.kit.parts[sample.target]
    off_by_30 = T_gt @ rotation_about_axis(np.array([0, 0, 1.0]), math.radians(30.0))
    code, _ = twist_code(part, T_gt)
    rng = np.random.default_rng(0)
    # Every point says the true code, with noise: the pose is turned back onto the truth.
    pred = _decode_with(sample, demo_keypoints, off_by_30,
                        lambda n: (code + rng.normal(0, 0.2, (n, 2))).astype(np.float32))
    assert pred.info["twist"]["applied"] and abs(abs(pred.info["twist"]["turn_deg"]) - 30.0) < 3.0
    assert score_sample(sample, pred).e_target < 0.03
    # Points that disagree (codes all round the circle): the keypoints' pose stands, and the info says why.
    angles = np.linspace(0, 2 * np.pi, 1024, endpoint=False)
    pred = _decode_with(sample, demo_keypoints, off_by_30,
                        lambda n: np.stack([np.cos(angles[:n]), np.sin(angles[:n])], 1).astype(np.float32))
    assert not pred.info["twist"]["applied"] and "disagree" in pred.info["twist"]["reason"]
    np.testing.assert_allclose(pred.T_cam_target, off_by_30, atol=1e-5)


def test_the_viewer_refit_keeps_the_twist_code_turn(demo_small_dataset, demo_keypoints):
    from pvra_viz.metrics.errors import score_sample
    from pvra_viz.viewer.dataset import prediction_votes as pv

    sample = demo_small_dataset.sample(3, 0)
    T_gt = sample.T_cam_part[sample.target]
    code, _ = twist_code(sample.kit.parts[sample.target], T_gt)
    pred = _decode_with(sample, demo_keypoints, T_gt @ rotation_about_axis(np.array([0, 0, 1.0]), math.radians(30.0)),
                        lambda n: np.tile(code, (n, 1)).astype(np.float32))
    refitted = pv.refit(pred, demo_keypoints.points[sample.target], {"target": {7}, "assembled": set()},
                        sample.kit.parts[sample.target])
    assert score_sample(sample, refitted).e_target < 0.01   # without the part it would be 30 degrees off again
    assert score_sample(sample, pv.refit(pred, demo_keypoints.points[sample.target],
                                         {"target": {7}, "assembled": set()})).e_target > 0.2
