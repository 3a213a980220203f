"""The figures of one method over a set of samples: the rows of the paper's Table 2.

Every accuracy and AUC is given twice, each time over one sample set for the whole column:
``value``, over the samples the method gave **both** poses for (an ``e_step``; as the paper reports
them, beside the number of samples), and ``with_failures``, over every readable sample with each
sample without an ``e_step`` counted as a miss (error = infinity), so a method cannot look better
by failing on the hard samples. Target AUC and Assembly AUC take the target's and the assembled
pose's error of those same samples (a sample with one pose only is a failure in every row).
``evaluated_target`` / ``evaluated_assembly`` count the samples with each pose, to show beside.
SSA is over the samples the method labelled points of. Samples that could not be read at all
are nobody's failure and count in neither.

Each ``value`` has its 95 % interval ``ci95`` beside it (``with_failures_ci95``, ``ssa_ci95``;
:mod:`~pvra_viz.metrics.intervals`: Wilson or Clopper-Pearson for the accuracies, the bootstrap
for the rest).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from pvra_viz.metrics.accuracy import ACC_THRESHOLDS, AUC_ROWS, accuracy, auc_bop, auc_integral
from pvra_viz.metrics.errors import SampleScore
from pvra_viz.metrics.intervals import DEFAULT_ACCURACY_INTERVAL, add_intervals


def _errors(scores: list[SampleScore], attr: str) -> tuple[np.ndarray, np.ndarray]:
    """(errors of the samples with both poses, every readable sample's with inf for a failure):
    the column's two sample sets, whatever the row."""
    values = [getattr(s, attr) if s.e_step is not None else None for s in scores]
    evaluated = np.array([v for v, s in zip(values, scores) if s.e_step is not None], dtype=float)
    with_failures = np.array([np.inf if v is None else v for v in values], dtype=float)
    return evaluated, with_failures


def _pair(fn, evaluated: np.ndarray, with_failures: np.ndarray) -> dict:
    return {"value": fn(evaluated) if evaluated.size else None,
            "with_failures": fn(with_failures) if with_failures.size else None}


def summarise(scores: list[SampleScore], intervals: bool = True,
              accuracy_interval: str = DEFAULT_ACCURACY_INTERVAL) -> dict:
    """Table 2's figures (JSON-ready) of one method's scores; unreadable samples are left out.
    ``intervals``: add the 95 % intervals (``ci95`` beside each ``value``); ``accuracy_interval``:
    'wilson' or 'clopper-pearson' for the accuracies."""
    scores = [s for s in scores if s.readable]
    out: dict = {"samples": len(scores)}
    step_eval, step_all = _errors(scores, "e_step")
    out["evaluated"] = int(step_eval.size)
    out["evaluated_target"] = sum(s.e_target is not None for s in scores)
    out["evaluated_assembly"] = sum(s.e_assembly is not None for s in scores)
    ssas = [s.ssa for s in scores if s.ssa is not None]
    out["evaluated_roles"] = len(ssas)
    out["ssa"] = float(np.mean(ssas)) if ssas else None
    for key, _, attr in AUC_ROWS:
        ev, al = _errors(scores, attr)
        out[key] = {"bop": _pair(auc_bop, ev, al), "integral": _pair(auc_integral, ev, al)}
    out["step_acc"] = {f"{k:.2f}": _pair(lambda e, k=k: accuracy(e, k), step_eval, step_all) for k in ACC_THRESHOLDS}
    for attr in ("mssd_target_mm", "mssd_assembly_mm"):
        v = [getattr(s, attr) for s in scores if getattr(s, attr) is not None]
        out[f"{attr}_median"] = float(np.median(v)) if v else None
    times = [s.time_s for s in scores if s.time_s is not None]
    out["time_s_mean"] = float(np.mean(times)) if times else None
    out["failures"] = dict(Counter(s.failure for s in scores if s.e_step is None).most_common())
    out["roles_failures"] = dict(Counter(s.roles_failure for s in scores if s.ssa is None).most_common())
    if intervals:
        add_intervals(out, scores, accuracy_interval=accuracy_interval)
    return out
