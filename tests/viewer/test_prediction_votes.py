"""The viewer's prediction arithmetic without a browser: role confusion, the refit with keypoints
disabled, method specs, and the shared prediction cache."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pvra_viz import geometry, roles
from pvra_viz.predictors import Prediction
from pvra_viz.viewer.dataset import prediction_votes as pv
from pvra_viz.viewer.prediction_layers import (CONFUSION_CORRECT, CONFUSION_MISSED, CONFUSION_WRONG_BASE,
                                               CONFUSION_WRONG_TARGET, role_confusion)
from pvra_viz.viewer.prediction_methods import (MethodLoadError, MethodRegistry, PredictionRunner, guess_kind, load_method,
                                                method_spec)

B, T, S = roles.ROLE_BACKGROUND, roles.ROLE_TARGET, roles.ROLE_BASE


def test_role_confusion_names_each_kind_of_mistake():
    predicted = np.array([T, S, B, B, T, S, T, B, S])
    truth = np.array([T, S, B, T, S, T, B, S, B])
    assert role_confusion(predicted, truth).tolist() == [
        CONFUSION_CORRECT, CONFUSION_CORRECT, CONFUSION_CORRECT, CONFUSION_MISSED, CONFUSION_WRONG_TARGET,
        CONFUSION_WRONG_BASE, CONFUSION_WRONG_TARGET, CONFUSION_MISSED, CONFUSION_WRONG_BASE]


def _prediction_with_keypoints(model_kps, T_target, T_assembled, bad: int, offset_m: float) -> Prediction:
    kp_t = geometry.transform_points(T_target, model_kps)
    kp_a = geometry.transform_points(T_assembled, model_kps)
    kp_t[bad] += offset_m
    from pvra_viz.predictors.voting import fit_pose

    return Prediction("s", "m", fit_pose(model_kps, kp_t), fit_pose(model_kps, kp_a),
                      keypoints_target_cam=kp_t, keypoints_assembled_cam=kp_a)


def test_refit_without_the_bad_keypoint_gives_the_true_pose():
    rng = np.random.default_rng(1)
    model_kps = rng.uniform(-0.03, 0.03, (8, 3))
    T_target = geometry.make_T(geometry.rotation_about_axis(np.array([1.0, 2.0, 3.0]), 0.7)[:3, :3], np.array([0.1, -0.05, 0.5]))
    T_assembled = geometry.make_T(np.eye(3), np.array([0.0, 0.02, 0.45]))
    p = _prediction_with_keypoints(model_kps, T_target, T_assembled, bad=3, offset_m=0.02)
    assert np.abs(p.T_cam_target - T_target).max() > 1e-3  # the bad keypoint pulls the fit
    refitted = pv.refit(p, model_kps, {"target": {3}, "assembled": set()})
    assert np.abs(refitted.T_cam_target - T_target).max() < 1e-9
    assert refitted.T_cam_assembled is p.T_cam_assembled  # the other head keeps the method's pose
    assert refitted.info["refit_disabled"] == {"target": [3]}
    assert p.info == {}  # the method's own prediction is untouched
    # Nothing disabled: the method's own prediction, unchanged.
    assert pv.refit(p, model_kps, {"target": set(), "assembled": set()}) is p
    # Fewer than 3 keypoints left: no pose, and the failure says why.
    few = pv.refit(p, model_kps, {"target": set(range(6)), "assembled": set()})
    assert few.T_cam_target is None and "fewer than 3" in few.failure


def test_keypoint_errors_and_ground_truth_keypoints():
    voted = np.array([[0.0, 0.0, 0.5], [0.01, 0.0, 0.5]])
    truth = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5]])
    assert pv.keypoint_errors_mm(voted, truth) == pytest.approx([0.0, 10.0])
    assert pv.keypoint_errors_mm(voted, truth[:1]) is None


def test_method_specs_from_what_a_user_types(tmp_path):
    assert guess_kind("pvra") == "predictions"
    assert guess_kind("mine=preds.jsonl") == "predictions"
    assert guess_kind("tests.viewer.perturbed_predictor:make") == "model"
    assert guess_kind(str(tmp_path / "run" / "best.pth.tar")) == "checkpoint"
    assert method_spec("checkpoint", "runs/a/best.pth.tar") == "best=runs/a/best.pth.tar"
    assert method_spec("model", "pkg.mod:make_it") == "make_it=pkg.mod:make_it"
    with pytest.raises(MethodLoadError, match="nothing.pth"):
        load_method("checkpoint", str(tmp_path / "nothing.pth"))
    with pytest.raises(MethodLoadError, match="no_such_module"):
        load_method("model", "no_such_module:make", allow_plugins=True)
    p = load_method("model", "tests.viewer.perturbed_predictor:make", allow_plugins=True)
    assert p.name == "make" and callable(p.predict)


def test_registry_names_are_unique_and_slots_reused():
    class P:
        name = "m"

        def predict(self, sample):
            raise AssertionError

    registry = MethodRegistry()
    try:
        a, b = registry.add(P(), "x"), registry.add(P(), "y")
        assert (a.name, a.slot, b.name, b.slot) == ("m", 0, "m (2)", 1)
        registry.remove("m")
        c = registry.add(P(), "z")
        assert c.slot == 0  # the first colours are free again
    finally:
        registry.stop()


def test_runner_runs_once_per_key_and_the_shown_sample_first():
    runner = PredictionRunner()
    order = []
    gate = threading.Event()
    try:
        runner.get(("block",), lambda: gate.wait(5) and "block")
        futures = [runner.get((f"prefetch{i}",), lambda i=i: order.append(f"prefetch{i}") or i, priority=1) for i in range(3)]
        shown = runner.get(("shown",), lambda: order.append("shown") or "s", priority=0)
        again = runner.get(("shown",), lambda: order.append("twice") or "t")
        gate.set()
        assert shown.result(5) == "s" and again is shown
        [f.result(5) for f in futures]
        assert order[0] == "shown" and "twice" not in order
        assert runner.cached(("shown",)) == "s"
    finally:
        runner.stop()
        time.sleep(0.01)


def test_refine_x_beside_x_runs_x_once_per_sample_in_either_order(tmp_path):
    """refine-gt loaded beside gt: one gt prediction per sample serves both (the viewer asks for
    every loaded method; before, refine-X ran its own X again), whichever runs first; the refined
    prediction is the one refine-X makes from that prediction."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.synth import SynthConfig, generate
    from pvra_viz.kits.demo import demo_kit

    generate(demo_kit(), tmp_path / "d", SynthConfig(width=320, height=240, views_per_step=1, seed=5, noise=True),
             progress=False)
    dataset = open_dataset(tmp_path / "d")
    registry = MethodRegistry()
    try:
        gt = registry.load("predictions", "gt", dataset=dataset)
        refine = registry.load("predictions", "refine-gt", dataset=dataset)
        runs = []
        for predictor in (gt.predictor, refine.predictor.masks):  # the loaded gt and refine-gt's own gt
            original = predictor._predict
            predictor._predict = lambda sample, original=original, who=predictor: runs.append(who) or original(sample)
        gate = threading.Event()
        registry.runner.get(("block",), lambda: gate.wait(10) and "block")   # hold the worker while both are asked
        first = dataset.sample(2, 0)
        futures = [registry.prediction(dataset, first, gt), registry.prediction(dataset, first, refine)]
        second = dataset.sample(4, 0)
        futures += [registry.prediction(dataset, second, refine), registry.prediction(dataset, second, gt)]
        gate.set()
        scored = [f.result(60) for f in futures]
        assert runs == [gt.predictor, gt.predictor], runs     # once per sample, and never refine-gt's own
        for given, refined in ((scored[0], scored[1]), (scored[3], scored[2])):
            assert given.prediction.method == "gt" and refined.prediction.method == "refine-gt"
            assert "refine" in refined.prediction.info
            for one in (given, refined):  # each is scored once handed over (gt's by the job that made it)
                done = threading.Event()
                one.when_scored(done.set)
                assert done.wait(30) and one.scores is not None
            sample = first if given.prediction.sample_id == first.id else second
            again = refine.predictor.prediction_with_masks(sample, given.prediction)
            np.testing.assert_allclose(refined.prediction.T_cam_target, again.T_cam_target, atol=1e-9)
    finally:
        registry.stop()
