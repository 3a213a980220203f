"""``refine-X``: CAD refinement of another method's poses. It recovers a known perturbation of the
ground truth (a twist inside the part's symmetry period, a shift, on the n-fold demo parts), it
leaves a correct pose alone, it is a method name like ``icp-X`` (beside ``X=FILE``, rebuilt from
its spec, sharing X's prediction in evaluate), and it refuses what it cannot refine."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.geometry import rotation_about_axis
from pvra_viz.kits.demo import demo_kit
from pvra_viz.metrics.errors import score_sample
from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import resolve_method, resolve_methods
from pvra_viz.predictors.records import write_records
from pvra_viz.kits.symmetry import symmetry_axis
from pvra_viz.predictors.refine import axis_move_m

Z = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def demo_views(tmp_path_factory):
    """The demo kit at full resolution with sensor noise, one view per step."""
    out = tmp_path_factory.mktemp("refine") / "demo"
    generate(demo_kit(), out, SynthConfig(views_per_step=1, seed=21, noise=True, distractors=1), progress=False)
    return open_dataset(out)


def _perturbed(sample, p, target_twist_deg: float, shift_m: float, base_twist_deg: float):
    """The ground-truth prediction ``p`` with the target twisted about its axis and shifted, and
    the base twisted: the error a voting network makes."""
    T_bt = sample.kit.T_base_target(sample.target)
    T_t = p.T_cam_target @ rotation_about_axis(Z, np.radians(target_twist_deg))
    T_t[:3, 3] += [shift_m, -shift_m / 2, shift_m / 2]
    T_b = p.T_cam_assembled @ np.linalg.inv(T_bt) @ rotation_about_axis(Z, np.radians(base_twist_deg))
    return dataclasses.replace(p, T_cam_target=T_t, T_cam_assembled=T_b @ T_bt, T_cam_base=None)


def test_refine_recovers_a_known_perturbation(demo_views):
    gt = resolve_method("gt", demo_views)
    refine = resolve_method("refine-gt", demo_views)
    for step in (2, 4):  # the housing on the sun gear's stage, the cover on the carrier's
        sample = demo_views.sample(step, 0)
        bad = _perturbed(sample, gt.prediction(sample), 20.0, 0.004, -12.0)
        before = score_sample(sample, bad)
        fixed = refine.prediction_with_masks(sample, bad)
        after = score_sample(sample, fixed)
        assert before.e_target > 0.1 and before.e_assembly > 0.05, (sample.id, before)
        assert after.e_target < 0.03 and after.e_assembly < 0.03, (sample.id, after, fixed.info["refine"])  # 2 mm on the housing: depth noise
        assert fixed.method == "refine-gt" and fixed.info["refine"]["target"]["kept"]
        # X's roles are kept: the viewer shows them as X's.
        assert np.array_equal(fixed.role, bad.role) and np.array_equal(fixed.pixel, bad.pixel)


def test_refine_leaves_a_correct_pose_alone(demo_views):
    gt = resolve_method("gt", demo_views)
    refine = resolve_method("refine-gt", demo_views)
    for step, index in demo_views.keys():
        sample = demo_views.sample(step, index)
        p = gt.prediction(sample)
        r = refine.prediction_with_masks(sample, p)
        s = score_sample(sample, r)
        # Within 0.03 d (under 1 mm on the sun gear, 2 mm on the housing): the depth noise's floor.
        assert s.e_target < 0.03 and s.e_assembly < 0.03, (sample.id, s, r.info["refine"])
        for part in ("target", "base"):
            info = r.info["refine"][part]
            assert info["kept"] or "reason" in info  # a refinement it did not keep says why


def test_symmetry_axis_and_the_move_guard_follow_the_part_symmetry():
    kit = demo_kit()
    axis, point, n = symmetry_axis(kit.parts["sun_gear"])
    assert n == 12 and abs(abs(axis @ Z) - 1) < 1e-9 and np.allclose(point, 0, atol=1e-9)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0, 0.4]
    # A twist about the axis, however large, does not move the axis (the search is free to twist);
    # a tilt moves its ends, a shift moves them by the shift.
    assert axis_move_m(T @ rotation_about_axis(Z, np.radians(45)), T, Z, np.zeros(3), 0.02) < 1e-12
    assert abs(axis_move_m(T @ rotation_about_axis(np.array([1.0, 0, 0]), np.radians(10)), T, Z, np.zeros(3), 0.02)
               - 0.02 * 2 * np.sin(np.radians(5))) < 1e-9
    shifted = T.copy()
    shifted[:3, 3] += [0.003, 0, 0]
    assert abs(axis_move_m(shifted, T, Z, np.zeros(3), 0.02) - 0.003) < 1e-12


@pytest.fixture(scope="module")
def carrier_views(tmp_path_factory):
    """One view per step where the carrier (step 3) is well in sight (about 2,800 pixels)."""
    out = tmp_path_factory.mktemp("refine") / "carrier"
    generate(demo_kit(), out, SynthConfig(views_per_step=1, seed=22, noise=True, distractors=1), progress=False)
    return open_dataset(out)


def test_refine_recovers_a_carrier_twisted_by_40_degrees(carrier_views):
    """The 4-fold carrier 40 degrees off (near the worst, 45): the twist search finds it, and the
    guard, which counts the axis's move and not the twist, keeps it (a bounding-box guard moved
    0.5 d here and refused it: 7 of refine-pvra's 18 misses on the demo test set)."""
    gt = resolve_method("gt", carrier_views)
    refine = resolve_method("refine-gt", carrier_views)
    sample = carrier_views.sample(3, 0)
    assert sample.target == "carrier"
    bad = _perturbed(sample, gt.prediction(sample), 40.0, 0.002, 0.0)
    before = score_sample(sample, bad)
    fixed = refine.prediction_with_masks(sample, bad)
    after = score_sample(sample, fixed)
    assert before.e_target > 0.3, before
    info = fixed.info["refine"]["target"]
    assert info["kept"] and after.e_target < 0.05, (after, info)


def test_refine_x_beside_x_is_rebuilt_from_its_spec_and_shares_x_prediction(demo_views, tmp_path):
    samples = [demo_views.sample(*k) for k in demo_views.keys()]
    gt = resolve_method("gt", demo_views)
    records = write_records(tmp_path / "net.jsonl",
                            [_perturbed(s, gt.prediction(s), 15.0, 0.003, 8.0) for s in samples])
    net, refine = resolve_methods([f"net={records}", "refine-net"], demo_views)
    assert refine.name == "refine-net" and refine.masks_from == "net"
    assert refine.spec == f"refine-net={records}"  # self-contained: a worker process resolves it alone
    sample = samples[1]
    direct = refine.prediction(sample)
    shared = refine.prediction_with_masks(sample, net.prediction(sample))  # evaluate's shortcut
    rebuilt = resolve_method(refine.spec, demo_views)
    assert np.array_equal(direct.T_cam_target, shared.T_cam_target)
    assert np.array_equal(rebuilt.prediction(sample).T_cam_target, direct.T_cam_target)
    assert score_sample(sample, direct).e_step < score_sample(sample, net.prediction(sample)).e_step
    for m in (net, refine, rebuilt):
        m.close()


def test_what_refine_cannot_use_is_a_failure_or_a_clear_error(demo_views, tmp_path):
    with pytest.raises(MethodError, match=r"--pred 'refine-nope': it refines the poses of the method 'nope'.*unknown method"):
        resolve_method("refine-nope", demo_views)
    csv = tmp_path / "fp.csv"  # a BOP CSV has poses but no roles, and here no rows at all
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    fp, refine = resolve_methods([f"fp={csv}", "refine-fp"], demo_views)
    pred = refine.prediction(demo_views.sample(1, 0))
    assert not pred.has_pose and pred.failure.startswith("fp gave no pose to refine (no prediction")
