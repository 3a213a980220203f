"""SSA, Acc@k, both AUC definitions and the failures-as-misses figures on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pvra_viz.metrics.accuracy import accuracy, accuracy_curve, auc_bop, auc_integral
from pvra_viz.metrics.errors import SampleScore
from pvra_viz.metrics.segmentation import iou, role_ious, ssa
from pvra_viz.metrics.summary import summarise
from pvra_viz.roles import ROLE_BASE, ROLE_TARGET

ERRORS = [0.02, 0.07, 0.12, 0.30, math.inf]  # the last: a failure counted as a miss


def test_accuracy_at_k_is_strictly_below():
    assert accuracy(ERRORS, 0.05) == 1 / 5
    assert accuracy(ERRORS, 0.10) == 2 / 5
    assert accuracy(ERRORS, 0.15) == 3 / 5
    assert accuracy(ERRORS, 0.20) == 3 / 5
    assert accuracy([0.05], 0.05) == 0.0  # at the threshold is a miss (BOP: e < k)
    assert accuracy([], 0.15) is None


def test_auc_bop_is_the_mean_of_the_ten_recalls():
    # 0.02 is below all 10 thresholds, 0.07 below 9 (0.10..0.50), 0.12 below 8, 0.30 below 4, inf below none
    assert auc_bop(ERRORS) == pytest.approx((10 + 9 + 8 + 4 + 0) / 50)


def test_auc_integral_is_the_exact_area():
    assert auc_integral(ERRORS) == pytest.approx((0.48 + 0.43 + 0.38 + 0.20 + 0.0) / 0.5 / 5)
    # the area under a step curve, numerically: the same
    t = np.linspace(0, 0.5, 200_001)
    assert auc_integral(ERRORS) == pytest.approx(np.trapezoid(accuracy_curve(ERRORS, t), t) / 0.5, abs=1e-5)
    assert auc_integral([0.0]) == 1.0 and auc_bop([0.0]) == 1.0
    assert auc_integral([0.6]) == 0.0 and auc_bop([0.5]) == 0.0


def test_iou_and_ssa_by_hand():
    pred = np.array([1, 1, 2, 2, 0, 0])
    true = np.array([1, 2, 2, 2, 0, 1])
    assert iou(pred, true, ROLE_TARGET) == pytest.approx(1 / 3)  # points {0} of {0, 1, 5}
    assert iou(pred, true, ROLE_BASE) == pytest.approx(2 / 3)  # {2, 3} of {1, 2, 3}
    assert ssa(*role_ious(pred, true)) == pytest.approx(0.5)


def test_a_role_absent_from_both_is_left_out():
    pred = np.array([1, 1, 0, 0])
    true = np.array([1, 0, 0, 0])
    iou_t, iou_b = role_ious(pred, true)
    assert iou_t == 0.5 and iou_b is None
    assert ssa(iou_t, iou_b) == 0.5  # not (0.5 + 1) / 2, not (0.5 + 0) / 2
    assert ssa(*role_ious(np.zeros(3), np.zeros(3))) is None
    # a role predicted but absent from the ground truth is an IoU of 0, not left out
    assert role_ious(np.array([2, 0]), np.array([0, 0])) == (None, 0.0)


def _score(e_target, e_assembly, ssa_value=None, failure=None):
    e_step = None if e_target is None or e_assembly is None else (e_target + e_assembly) / 2
    return SampleScore(sample_id="x", method="m", step=1, target="t", base="b", e_target=e_target,
                       e_assembly=e_assembly, e_step=e_step, ssa=ssa_value, failure=failure)


def test_summary_counts_failures_both_ways():
    scores = [_score(0.02, 0.04, 1.0), _score(0.10, 0.30, 0.5), _score(0.01, None, failure="no base"),
              _score(None, None, failure="voting failed"),
              SampleScore(sample_id="u", method="m", step=1, target="t", base="b", failure="unreadable", readable=False)]
    s = summarise(scores)
    assert s["samples"] == 4 and s["evaluated"] == 2  # the unreadable sample counts for no one
    assert s["evaluated_target"] == 3 and s["evaluated_assembly"] == 2 and s["evaluated_roles"] == 2
    assert s["ssa"] == 0.75
    acc = s["step_acc"]["0.15"]
    assert acc["value"] == 0.5 and acc["with_failures"] == 0.25  # e_step 0.03 passes, 0.20 fails
    # One sample set per column (issue 26): Target AUC over the two samples with both poses
    # (e_target 0.02, 0.10), not over the three with a target pose; with failures, the sample with
    # a target pose but no base pose is a miss like the one with neither.
    assert s["target_auc"]["bop"]["value"] == pytest.approx((10 + 8) / 20)
    assert s["target_auc"]["bop"]["with_failures"] == pytest.approx((10 + 8) / 40)
    assert s["target_auc"]["integral"]["value"] == pytest.approx((0.48 + 0.40) / 0.5 / 2)
    assert s["sla_auc"]["integral"]["with_failures"] == pytest.approx((0.47 + 0.30) / 0.5 / 4)
    assert s["failures"] == {"no base": 1, "voting failed": 1}
