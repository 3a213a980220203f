"""How certain Table 2's figures are: 95 % intervals over samples, and the paired comparison of
two methods on the same samples.

Two kinds of interval, each where it holds:

- **An accuracy** (Step Acc@k: a proportion of passing samples) gets the **Wilson score
  interval** (``"wilson"``), or the exact **Clopper-Pearson** interval where the user asks
  (``"clopper-pearson"``). Both are closed forms that keep their 95 % coverage on small cells (a
  per-step x part cell of 12 samples, a high-severity robustness cell in which every sample
  passes), where the percentile bootstrap collapses to [1, 1] and covers the truth 72 % of the
  time (issue 26's simulation, reproduced by tests/metrics/test_interval_coverage.py).
- **Everything without a closed form** (the AUCs, SSA, and the paired differences of two
  methods) gets the **percentile bootstrap**: the samples drawn ``N_RESAMPLES`` times with
  replacement (seeded: the same resamples, so the same intervals, on every run), the figure
  computed on each draw, its 2.5 and 97.5 percentiles. All figures of a method are computed at
  once as ``counts @ values`` (counts: how often each sample was drawn), so the bootstrap costs a
  few matrix products. 10,000 resamples put an end within about 0.001 of its converged value on
  40 samples (tests/metrics/test_interval_coverage.py measures it), so reports print the
  bootstrap's ends to two decimals and the closed forms' to three.

A resample is drawn for ``n`` samples from the seed alone, so two methods scored on the same samples
(samples.csv keeps dataset order) share their resamples, and a paired comparison draws the same
samples for both.
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist
from typing import Sequence

import numpy as np

from pvra_viz.markup import md_code, md_text
from pvra_viz.metrics.accuracy import ACC_THRESHOLDS, AUC_MAX, AUC_ROWS, BOP_AUC_THRESHOLDS, HEADLINE_THRESHOLD

N_RESAMPLES = 10_000
SEED = 20_170_017
CONFIDENCE = 0.95
ACCURACY_INTERVALS = ("wilson", "clopper-pearson")
DEFAULT_ACCURACY_INTERVAL = "wilson"


def proportion_ci(k: int, n: int, method: str = DEFAULT_ACCURACY_INTERVAL,
                  confidence: float = CONFIDENCE) -> list[float] | None:
    """The interval of a proportion ``k / n`` (None when n = 0): Wilson's score interval, or
    Clopper-Pearson's exact one (``method="clopper-pearson"``). Never of zero width for n >= 1."""
    if method not in ACCURACY_INTERVALS:
        raise ValueError(f"accuracy interval {method!r}: choose from {', '.join(ACCURACY_INTERVALS)}")
    if n <= 0:
        return None
    alpha = 1.0 - confidence
    if method == "clopper-pearson":
        from scipy.stats import beta

        lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
        hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
        return [lo, hi]
    z = NormalDist().inv_cdf(1 - alpha / 2)  # 1.96 (the standard library's: scipy.stats takes a second to import)
    p = k / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return [0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half)]


RESAMPLE_BLOCK = 500  # resamples drawn at a time: small enough to stay in cache, so drawing is 4x faster


def resample_indices(n: int, n_resamples: int = N_RESAMPLES, seed: int = SEED):
    """The samples each resample draws, ``RESAMPLE_BLOCK`` resamples at a time: (rows, n) int32
    blocks of indices into the n samples, from the seed alone."""
    rng = np.random.default_rng([seed, n])
    for start in range(0, n_resamples, RESAMPLE_BLOCK):
        yield rng.integers(0, n, size=(min(RESAMPLE_BLOCK, n_resamples - start), n), dtype=np.int32)


@functools.lru_cache(maxsize=8)
def resample_counts(n: int, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> np.ndarray:
    """(n_resamples, n) counts: how often each of n samples is drawn in each resample. float32
    (a count is a small whole number, exact in it): 10,000 resamples of the real test set's 1,724
    samples take 69 MB, of which at most 8 are kept."""
    counts = np.empty((n_resamples, n), dtype=np.float32)
    start = 0
    for idx in resample_indices(n, n_resamples, seed):
        rows = len(idx)
        flat = (idx + (np.arange(rows, dtype=np.int32) * n)[:, None]).ravel()
        counts[start:start + rows] = np.bincount(flat, minlength=rows * n).reshape(rows, n)
        start += rows
    counts.setflags(write=False)
    return counts


def bootstrap_ci(values, mask=None, n_resamples: int = N_RESAMPLES, seed: int = SEED,
                 confidence: float = CONFIDENCE) -> np.ndarray:
    """Percentile bootstrap interval of the mean of ``values`` over the samples where ``mask`` is
    True (default all): ``values`` (n,) or (n, F) for F figures at once; returns (2,) or (F, 2),
    NaN where no sample (or no resample) has a value."""
    x = np.asarray(values, dtype=float)
    one = x.ndim == 1
    x = x[:, None] if one else x
    m = np.ones_like(x, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(x.shape)
    n = x.shape[0]
    if n == 0:
        out = np.full((x.shape[1], 2), np.nan)
        return out[0] if one else out
    counts = resample_counts(n, n_resamples, seed)
    # Figures share few masks (the samples with an e_step, all of them...): one product per
    # distinct mask, not per figure.
    masks, which = np.unique(m, axis=1, return_inverse=True)
    sums, dens = _products(counts, np.where(m, x, 0.0), masks.astype(float))
    dens = dens[:, np.asarray(which).reshape(-1)]
    with np.errstate(invalid="ignore", divide="ignore"):
        stats = sums / dens  # NaN where a resample drew no sample with a value
    lo, hi = (1.0 - confidence) / 2.0 * 100.0, (1.0 + confidence) / 2.0 * 100.0
    out = np.full((x.shape[1], 2), np.nan)
    has_nan = np.isnan(stats).any(axis=0)
    clean = ~has_nan
    if clean.any():
        out[clean] = np.percentile(stats[:, clean], [lo, hi], axis=0).T
    partly = has_nan & ~np.all(np.isnan(stats), axis=0)
    if partly.any():  # a resample without any sample that has the figure: left out (rare, small n)
        out[partly] = np.nanpercentile(stats[:, partly], [lo, hi], axis=0).T
    return out[0] if one else out


def _products(counts: np.ndarray, *matrices: np.ndarray, rows: int = 1000) -> list[np.ndarray]:
    """``counts @ M`` for each M, in float64 (the float32 counts widened a block of rows at a time,
    so a figure whose every resample is the same stays exactly that value)."""
    out = [np.empty((counts.shape[0], m.shape[1])) for m in matrices]
    for start in range(0, counts.shape[0], rows):
        block = counts[start:start + rows].astype(float)
        for result, m in zip(out, matrices):
            result[start:start + rows] = block @ m
    return out


def _interval(row) -> list[float] | None:
    return None if np.isnan(row).any() else [float(row[0]), float(row[1])]


def per_sample_figures(e: np.ndarray) -> dict[str, np.ndarray]:
    """The per-sample quantity whose mean is each figure, for errors ``e`` (inf = a miss)."""
    out = {f"acc_{k:.2f}": (e < k).astype(float) for k in ACC_THRESHOLDS}
    out["auc_bop"] = (e[:, None] < np.asarray(BOP_AUC_THRESHOLDS)[None, :]).mean(axis=1)
    out["auc_integral"] = 1.0 - np.minimum(e, AUC_MAX) / AUC_MAX
    return out


def summary_intervals(scores: Sequence, n_resamples: int = N_RESAMPLES, seed: int = SEED,
                      accuracy_interval: str = DEFAULT_ACCURACY_INTERVAL) -> dict:
    """The ci95 of every figure :func:`pvra_viz.metrics.summary.summarise` gives, in its layout:
    ``{"ssa": [lo, hi], "<auc key>": {"bop"|"integral": {"value": ci, "with_failures": ci}},
    "step_acc": {"0.15": {"value": ci, "with_failures": ci}}}`` (None where there is no figure).

    One sample set per column, as Table 2 states it: every ``value`` over the samples with both
    poses (an e_step), every ``with_failures`` over every readable sample with each sample
    without an e_step a miss. Accuracies: :func:`proportion_ci`; AUCs and SSA: the bootstrap."""
    scores = [s for s in scores if getattr(s, "readable", True)]
    evaluated = np.array([s.e_step is not None for s in scores], dtype=bool)
    everyone = np.ones_like(evaluated)
    columns, masks, where = [], [], []  # one bootstrap column per (AUC, definition, value|with_failures)

    def add(x: np.ndarray, mask: np.ndarray, key: tuple) -> None:
        columns.append(np.where(mask, x, 0.0))
        masks.append(mask)
        where.append(key)

    out: dict = {}
    for key, _, attr in AUC_ROWS:
        raw = np.array([np.inf if not ok or getattr(s, attr) is None else getattr(s, attr)
                        for s, ok in zip(scores, evaluated)], dtype=float)
        figs = per_sample_figures(raw)
        for name in ("auc_bop", "auc_integral"):
            add(figs[name], evaluated, (key, name[4:], "value"))
            add(figs[name], everyone, (key, name[4:], "with_failures"))
    e_step = np.array([np.inf if s.e_step is None else s.e_step for s in scores], dtype=float)
    for k in ACC_THRESHOLDS:
        hits = e_step < k
        out.setdefault("step_acc", {})[f"{k:.2f}"] = {
            "value": proportion_ci(int(hits[evaluated].sum()), int(evaluated.sum()), accuracy_interval),
            "with_failures": proportion_ci(int(hits.sum()), len(scores), accuracy_interval)}
    ssa = np.array([np.nan if getattr(s, "ssa", None) is None else s.ssa for s in scores], dtype=float)
    add(np.nan_to_num(ssa), ~np.isnan(ssa), ("ssa",))
    if not scores:
        rows = np.full((len(columns), 2), np.nan)
    else:
        rows = bootstrap_ci(np.stack(columns, axis=1), np.stack(masks, axis=1), n_resamples, seed)
    for key, row in zip(where, rows):
        if key == ("ssa",):
            out["ssa"] = _interval(row)
        else:
            out.setdefault(key[0], {}).setdefault(key[1], {})[key[2]] = _interval(row)
    return out


def add_intervals(summary: dict, scores: Sequence, n_resamples: int = N_RESAMPLES, seed: int = SEED,
                  accuracy_interval: str = DEFAULT_ACCURACY_INTERVAL) -> dict:
    """``summary`` (summarise's dict) with ``ci95`` beside each ``value`` and ``with_failures_ci95``
    beside each ``with_failures``, and ``ssa_ci95`` beside ``ssa``; in place, returned."""
    ci = summary_intervals(scores, n_resamples, seed, accuracy_interval)
    summary["ssa_ci95"] = ci.get("ssa")
    for key, figures in ci.items():
        if key == "ssa":
            continue
        for sub, pair in figures.items():
            target = summary[key][sub]
            target["ci95"] = pair["value"]
            target["with_failures_ci95"] = pair["with_failures"]
    return summary


# ---------------------------------------------------------------------------------------------
# Two methods on the same samples


def _by_id(scores: Sequence) -> dict[str, object]:
    return {s.sample_id: s for s in scores if getattr(s, "readable", True)}


def paired_comparison(scores_a: Sequence, scores_b: Sequence, name_a: str | None = None, name_b: str | None = None,
                      n_resamples: int = N_RESAMPLES, seed: int = SEED) -> dict:
    """B against A on the samples both scored (objects with ``sample_id`` and ``e_step``, e.g.
    SampleScore or triage's Row; a missing e_step is a miss, as ``with_failures``).

    Returns ``{"a", "b", "samples", "step_acc_0.15": {"a", "b", "difference", "ci95"},
    "sla_auc": {...}, "fixed_by_b": [ids], "broken_by_b": [ids]}``: difference = B - A with its
    paired-bootstrap interval (both methods on the same resampled samples); fixed by B = failing
    (e_step >= 0.15 or none) in A and passing in B, broken by B = the reverse. SLA-AUC is BOP's."""
    a, b = _by_id(scores_a), _by_id(scores_b)
    common = [sid for sid in a if sid in b]
    name_a = name_a or next((getattr(s, "method", None) for s in scores_a), None) or "A"
    name_b = name_b or next((getattr(s, "method", None) for s in scores_b), None) or "B"

    def errors(d) -> np.ndarray:
        return np.array([np.inf if d[sid].e_step is None else d[sid].e_step for sid in common], dtype=float)

    e_a, e_b = errors(a), errors(b)
    fa, fb = per_sample_figures(e_a), per_sample_figures(e_b)
    out: dict = {"a": name_a, "b": name_b, "samples": len(common)}
    for key, fig in ((f"step_acc_{HEADLINE_THRESHOLD:.2f}", f"acc_{HEADLINE_THRESHOLD:.2f}"), ("sla_auc", "auc_bop")):
        if not common:
            out[key] = {"a": None, "b": None, "difference": None, "ci95": None}
            continue
        va, vb = fa[fig], fb[fig]
        out[key] = {"a": float(va.mean()), "b": float(vb.mean()), "difference": float((vb - va).mean()),
                    "ci95": _interval(bootstrap_ci(vb - va, None, n_resamples, seed))}
    pass_a, pass_b = e_a < HEADLINE_THRESHOLD, e_b < HEADLINE_THRESHOLD
    out["fixed_by_b"] = [sid for sid, pa, pb in zip(common, pass_a, pass_b) if not pa and pb]
    out["broken_by_b"] = [sid for sid, pa, pb in zip(common, pass_a, pass_b) if pa and not pb]
    return out


def pairwise_comparisons(scores_by_method: dict[str, Sequence], n_resamples: int = N_RESAMPLES,
                         seed: int = SEED) -> list[dict]:
    """:func:`paired_comparison` of every pair of methods (B = the later one)."""
    names = list(scores_by_method)
    return [paired_comparison(scores_by_method[x], scores_by_method[y], x, y, n_resamples, seed)
            for i, x in enumerate(names) for y in names[i + 1:]]


def comparison_markdown(pairs: Sequence[dict], max_ids: int = 10) -> list[str]:
    """The paired comparisons as markdown lines (a table, then the fixed / broken samples)."""

    def cell(d: dict) -> str:
        if d["difference"] is None:
            return "-"
        ci = d["ci95"]
        return f"{d['a']:.3f} -> {d['b']:.3f}: {d['difference']:+.3f}" + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "")

    acc = f"step_acc_{HEADLINE_THRESHOLD:.2f}"
    lines = ["| A -> B | samples | Step Acc@0.15d: B - A [95 %] | SLA-AUC: B - A [95 %] | fixed by B | broken by B |",
             "|---|---|---|---|---|---|"]
    for p in pairs:
        lines.append(f"| {md_text(p['a'])} -> {md_text(p['b'])} | {p['samples']} | {cell(p[acc])} | {cell(p['sla_auc'])} | "
                     f"{len(p['fixed_by_b'])} | {len(p['broken_by_b'])} |")
    for p in pairs:
        for key, label in (("fixed_by_b", "fixed"), ("broken_by_b", "broken")):
            ids = p[key]
            if ids:
                more = f" and {len(ids) - max_ids} more" if len(ids) > max_ids else ""
                lines.append(f"- {label} by {md_text(p['b'])} (against {md_text(p['a'])}): "
                             + ", ".join(md_code(i) for i in ids[:max_ids]) + more)
    return lines
