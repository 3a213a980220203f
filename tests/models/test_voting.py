"""Voting and the fit: exact offsets give back the ground-truth poses (symmetric parts included:
canonical targets under the target's group for the current pose and the base's group for the
assembled pose; every equivalent set of the symmetric loss); outlier votes do not move a mean-shift mode; a disabled keypoint is
left out of the fit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.spec import load_spec
from pvra_viz.metrics.errors import score_sample
from pvra_viz.models import preprocess
from pvra_viz.models.data import example, make_view
from pvra_viz.models.loss import offset_targets
from pvra_viz.models.targets import assembled_canonical_pose, canonical_pose, part_symmetries
from pvra_viz.predictors.pvra import decode
from pvra_viz.predictors.voting import fit_pose, mean_shift, pose_from_votes
from tests.models.conftest import fps_keypoints, tiny_config


def exact_prediction(sample, cfg, keypoints, which: int = 0):
    """What a perfect network would output for ``sample`` (offsets to the view's keypoint set
    ``which``), decoded like the real one."""
    view = make_view(sample, cfg, keypoints)
    rng = np.random.default_rng(0)
    ex = example(view, cfg, rng, augment=False)
    idx = preprocess.draw(view.cands, cfg.n_points, np.random.default_rng(0))
    role = ex["role"].numpy()
    def offsets(key):
        sets = ex[key][which % len(ex[key])][None, None]
        return offset_targets(ex["xyz"][None], sets, ex["diameter"][None])[0, 0].numpy()
    out = {"seg": np.eye(3)[role] * 20.0, "kpof": offsets("kp_target"), "akpof": offsets("kp_assembled")}
    return decode(out, ex["xyz"].numpy(), view.cands.pixel[idx], sample, keypoints, cfg, "exact"), view


def _check_exact(dataset, keypoints):
    for step, index in dataset.keys():
        sample = dataset.sample(step, index)
        S = part_symmetries(sample.kit, sample.target)
        T_gt = sample.T_cam_part[sample.target]
        T_gt_base = sample.T_cam_part[sample.base]
        T_gt_asm = T_gt_base @ sample.kit.T_base_target(sample.target)
        # Canonical targets: the fit lands on the canonical symmetry-equivalent poses (the
        # target's group for the current pose, the base's for the assembled one), within 1e-6 m
        # (float32 offsets).
        cfg = tiny_config(n_points=1024, max_candidates=8192, offset_targets="canonical")
        pred, view = exact_prediction(sample, cfg, keypoints)
        assert pred.failure is None, pred.failure
        np.testing.assert_allclose(pred.T_cam_target, canonical_pose(T_gt, S), atol=1e-6)
        np.testing.assert_allclose(pred.T_cam_assembled,
                                   assembled_canonical_pose(sample.kit, sample.target, sample.base, T_gt_base), atol=1e-6)
        score = score_sample(sample, pred)
        assert score.mssd_target_mm < 1e-3 and score.mssd_assembly_mm < 1e-3 and score.ssa == 1.0
        # Symmetric targets: the first set is the ground truth itself, and any other set is an
        # equivalent pose that MSSD scores as exact.
        cfg = tiny_config(n_points=1024, max_candidates=8192, offset_targets="symmetric_min")
        for which in (0, 1, 5):
            pred, view = exact_prediction(sample, cfg, keypoints, which)
            assert pred.failure is None, pred.failure
            if which == 0:
                np.testing.assert_allclose(pred.T_cam_target, T_gt, atol=1e-6)
                np.testing.assert_allclose(pred.T_cam_assembled, T_gt_asm, atol=1e-6)
            score = score_sample(sample, pred)
            assert score.mssd_target_mm < 1e-3 and score.mssd_assembly_mm < 1e-3, (sample.id, which)


def test_exact_offsets_give_back_the_ground_truth_poses_on_the_n_fold_demo_parts(demo_small_dataset, demo_keypoints):
    _check_exact(demo_small_dataset, demo_keypoints)


def test_exact_offsets_give_back_the_ground_truth_poses_on_the_z_symmetric_nema17(nema17_spec, tmp_path):
    kit = load_spec(nema17_spec)
    generate(kit, tmp_path / "d", SynthConfig(width=160, height=120, views_per_step=1, seed=4), progress=False)
    dataset = open_dataset(tmp_path / "d")
    _check_exact(dataset, fps_keypoints(dataset.kit))


def test_canonical_pose_is_the_same_for_every_symmetry_equivalent_pose(demo_small_dataset):
    kit = demo_small_dataset.kit
    S = part_symmetries(kit, "sun_gear")  # 12-fold
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:3, 3] = [0.01, -0.02, 0.4]
        c = canonical_pose(T, S)
        for s in S[1:]:
            np.testing.assert_allclose(canonical_pose(T @ s, S), c, atol=1e-9)


def test_outlier_votes_do_not_move_a_mean_shift_mode():
    rng = np.random.default_rng(1)
    truth = np.array([[0.05, -0.02, 0.40], [0.00, 0.03, 0.45]])
    inliers = truth[None] + rng.normal(0, 0.001, (300, 2, 3))
    clean = mean_shift(inliers, bandwidth_m=0.01)
    outliers = truth[None] + rng.uniform(0.05, 0.3, (120, 2, 3)) * rng.choice([-1, 1], (120, 2, 3))
    dirty = mean_shift(np.concatenate([inliers, outliers]), bandwidth_m=0.01)
    np.testing.assert_allclose(dirty.keypoints, clean.keypoints, atol=1e-7)
    np.testing.assert_allclose(clean.keypoints, truth, atol=3e-4)
    assert dirty.inliers[:, :300].mean() > 0.99 and not dirty.inliers[:, 300:].any()


def test_votes_spread_over_a_few_bandwidths_still_give_their_keypoints():
    """Mean-shift converges slowly where the votes spread over 2-3 bandwidths: after 30
    iterations the modes still crept by microns, 0.05-0.6 mm from where 500 iterations end (h is
    4 mm), and were dropped as unconverged, so the pose fit found too few keypoints ("voting
    failed"). They are keypoints."""
    h = 0.004
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        votes = rng.normal(size=(400, 8, 3)) * 2 * h
        votes[:120] += [1.5 * h, 0.0, 0.0]  # a biased cluster beside the keypoints
        quick, long = mean_shift(votes, h), mean_shift(votes, h, max_iter=500)
        assert quick.converged.all(), (seed, quick.converged)
        assert np.abs(quick.keypoints - long.keypoints).max() < 1e-3


def test_a_disabled_keypoint_is_left_out_of_the_fit():
    rng = np.random.default_rng(2)
    model = rng.normal(0, 0.02, (8, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.02, 0.01, 0.5]
    voted = model @ T[:3, :3].T + T[:3, 3]
    voted[3] += 0.05  # one keypoint voted badly
    bad = fit_pose(model, voted)
    use = np.ones(8, bool)
    use[3] = False
    good = fit_pose(model, voted, use)
    assert np.abs(bad - T).max() > 1e-3
    np.testing.assert_allclose(good, T, atol=1e-12)
    assert fit_pose(model, voted, np.eye(8, dtype=bool)[0] | np.eye(8, dtype=bool)[1]) is None  # 2 keypoints


def test_votes_from_ground_truth_offsets_give_the_pose():
    rng = np.random.default_rng(3)
    model = rng.normal(0, 0.02, (8, 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=3).as_matrix()
    T[:3, 3] = [0.0, 0.05, 0.4]
    points = rng.normal([0, 0.05, 0.4], 0.01, (200, 3))
    kp = model @ T[:3, :3].T + T[:3, 3]
    offsets = points[:, None, :] - kp[None]
    T_est, res = pose_from_votes(model, points[:, None, :] - offsets, bandwidth_m=0.005)
    assert res.converged.all()
    np.testing.assert_allclose(T_est, T, atol=1e-9)
