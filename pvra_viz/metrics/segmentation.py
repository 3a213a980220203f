"""SSA, the paper's segmentation accuracy: ``(IoU_target + IoU_base) / 2`` over the points the
method labelled (its own sampled points, compared with the ground-truth role at their pixels).

A role absent from both the ground truth and the prediction of a sample (e.g. a fully occluded
target) has no IoU (0 / 0): it is left out of that sample's mean rather than counted as 1 or 0,
and a sample where both are absent has no SSA.
"""

from __future__ import annotations

import numpy as np

from pvra_viz.roles import ROLE_BASE, ROLE_TARGET


def iou(pred_role: np.ndarray, true_role: np.ndarray, role: int) -> float | None:
    """IoU of one role over the labelled points; None where neither labels any point with it."""
    p = np.asarray(pred_role) == role
    t = np.asarray(true_role) == role
    union = int(np.count_nonzero(p | t))
    if union == 0:
        return None
    return int(np.count_nonzero(p & t)) / union


def ssa(iou_target: float | None, iou_base: float | None) -> float | None:
    """Mean of the IoUs that exist (see the module docstring); None if neither does."""
    present = [v for v in (iou_target, iou_base) if v is not None]
    return float(np.mean(present)) if present else None


def role_ious(pred_role: np.ndarray, true_role: np.ndarray) -> tuple[float | None, float | None]:
    """(IoU_target, IoU_base)."""
    return iou(pred_role, true_role, ROLE_TARGET), iou(pred_role, true_role, ROLE_BASE)
