"""Accuracy at thresholds and the areas under the accuracy-threshold curve, in both definitions.

Errors are normalised by the target's diameter d. A sample is correct at threshold k when its
error is *below* k (BOP's rule). ``errors`` may hold ``inf`` for a failure counted as a miss.

- Acc@k: the fraction of samples with ``e < k``, k in 0.05, 0.10, 0.15, 0.20 (0.15: the headline).
- AUC over thresholds 0 .. 0.50 d, normalised to 1, two definitions:
  - ``bop``: the mean of the accuracies at 0.05, 0.10, ..., 0.50 (BOP's average recall; the paper
    uses BOP's definitions, so reports show this one first);
  - ``integral``: the exact area, ``(1 / T) integral_0^T Acc(t) dt = mean(max(T - e, 0) / T)``
    (PVN3D's ADD(-S) AUC, continuous).
"""

from __future__ import annotations

import numpy as np

ACC_THRESHOLDS = (0.05, 0.10, 0.15, 0.20)
HEADLINE_THRESHOLD = 0.15
AUC_MAX = 0.50
BOP_AUC_THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(1, 11))  # 0.05 .. 0.50
AUC_DEFINITIONS = ("bop", "integral")
# Table 2's AUC rows: the report key, the label, the per-sample error it is over (summary,
# intervals and the reports all walk these rows).
AUC_ROWS = (("target_auc", "Target AUC", "e_target"), ("assembly_auc", "Assembly AUC", "e_assembly"),
            ("sla_auc", "SLA-AUC", "e_step"))


def _errors(errors) -> np.ndarray:
    e = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=float).reshape(-1)
    if np.isnan(e).any():
        raise ValueError("errors must not be NaN (use inf for a failure counted as a miss)")
    return e


def accuracy(errors, k: float) -> float | None:
    """Fraction of errors below k; None for no samples."""
    e = _errors(errors)
    return float(np.mean(e < k)) if e.size else None


def accuracy_curve(errors, thresholds) -> np.ndarray:
    """Accuracy at each threshold (NaN for no samples)."""
    e = _errors(errors)
    t = np.asarray(thresholds, dtype=float)
    if e.size == 0:
        return np.full(t.shape, np.nan)
    return (e[None, :] < t[:, None]).mean(axis=1)


def auc_bop(errors, thresholds=BOP_AUC_THRESHOLDS) -> float | None:
    """Mean of the accuracies at 0.05, 0.10, ..., 0.50."""
    e = _errors(errors)
    return float(accuracy_curve(e, thresholds).mean()) if e.size else None


def auc_integral(errors, max_threshold: float = AUC_MAX) -> float | None:
    """Exact normalised area under Acc(t) for t in [0, max_threshold]: mean(max(T - e, 0) / T)."""
    e = _errors(errors)
    if e.size == 0:
        return None
    # 1 - min(e, T) / T is max(T - e, 0) / T, written so that e ~ 1e-17 gives exactly 1.
    return float(np.mean(1.0 - np.minimum(e, max_threshold) / max_threshold))


def auc(errors, definition: str = "bop") -> float | None:
    if definition == "bop":
        return auc_bop(errors)
    if definition == "integral":
        return auc_integral(errors)
    raise ValueError(f"unknown AUC definition {definition!r} (choose from {', '.join(AUC_DEFINITIONS)})")
