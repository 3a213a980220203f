"""The Evaluation view's analysis, as plain numbers: the e_step histogram, the per-step x
target-part table, the role confusion matrix and the comparison of two evaluations, each cell
carrying the samples behind it, so that one action opens exactly those in the Failures view.

Plain Python over :class:`pvra_viz.triage.Row` (the lines of samples.csv), no viewer import:
the viewer draws these, tests and benchmarks check them. A *key* is ``(method, sample_id)``,
the row of samples.csv a Failures list shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from pvra_viz.markup import md_text
from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD
from pvra_viz.triage import Row

Key = tuple[str, str]                  # (method, sample_id)
Interval = Callable[[np.ndarray], "tuple[float, float] | None"]  # 0/1 outcomes -> 95 % interval of their mean

BIN_WIDTH = 0.025                      # x d; 0.15 d (the headline threshold) is a bin edge
HIST_MAX = 0.5                         # the accuracy curves' range; larger errors share one bin
ROLES = ("target", "base", "background")
NO_POSE = "no pose"


@dataclass(frozen=True)
class Cell:
    """A part of a plot or table and the samples behind it."""

    label: str                          # what the Failures view says it shows
    keys: tuple[Key, ...]

    def __len__(self) -> int:
        return len(self.keys)


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


# -- the e_step histogram ---------------------------------------------------------------------------

@dataclass
class Histogram:
    edges: np.ndarray                   # finite bin edges 0 .. HIST_MAX
    bin_labels: list[str]               # one per bin: the finite ones, ">= HIST_MAX", "no pose"
    counts: dict[str, list[int]]        # method -> count per bin
    cells: dict[tuple[str, int], Cell]  # (method, bin) -> its samples (non-empty bins only)

    @property
    def n_bins(self) -> int:
        return len(self.bin_labels)


def e_step_bin(e_step: float | None, width: float = BIN_WIDTH, top: float = HIST_MAX) -> int:
    """The histogram bin of an error: [k w, (k + 1) w) for the finite ones, then [top, inf), then no pose."""
    n_finite = int(round(top / width))
    if e_step is None:
        return n_finite + 1
    return min(int(math.floor(e_step / width + 1e-9)), n_finite) if e_step >= 0 else 0


def histogram(rows: Sequence[Row], width: float = BIN_WIDTH, top: float = HIST_MAX) -> Histogram:
    """Per method, the count of samples in each e_step bin; each non-empty bin's samples."""
    n_finite = int(round(top / width))
    edges = np.round(np.arange(n_finite + 1) * width, 9)
    labels = [f"{edges[k]:.3f}-{edges[k + 1]:.3f}" for k in range(n_finite)] + [f">= {top:.3f}", NO_POSE]
    methods = list(dict.fromkeys(r.method for r in rows))
    members: dict[tuple[str, int], list[Key]] = {}
    counts = {m: [0] * len(labels) for m in methods}
    for r in rows:
        b = e_step_bin(r.e_step, width, top)
        counts[r.method][b] += 1
        members.setdefault((r.method, b), []).append((r.method, r.sample_id))
    cells = {}
    for (m, b), keys in members.items():
        what = "without a pose" if b == n_finite + 1 else f"e_step {labels[b]}"
        cells[(m, b)] = Cell(f"{m}: e_step bin {labels[b]} ({len(keys)} samples {what})", tuple(keys))
    return Histogram(edges, labels, counts, cells)


# -- the per-step x target-part table ---------------------------------------------------------------

@dataclass
class PartCell:
    n_rows: int                          # samples the method was run on
    n_evaluated: int                     # ... and gave a pose
    accuracy: float | None               # Step Acc@0.15d over the evaluated ones (Table 2's value)
    interval: tuple[float, float] | None
    median_e_step: float | None
    cell: Cell

    def text(self) -> str:
        acc = _fmt(self.accuracy)
        if self.interval is not None and self.accuracy is not None:
            acc += f" [{self.interval[0]:.3f}, {self.interval[1]:.3f}]"
        return f"{self.n_evaluated} / {self.n_rows} · {acc} · {_fmt(self.median_e_step)}"


@dataclass
class PartTable:
    methods: list[str]
    groups: list[tuple[int, str]]                       # (step, target part), in step order
    cells: dict[tuple[int, str, str], PartCell]         # (step, target, method) -> cell

    def markdown(self) -> str:
        if not self.groups:
            return "*No samples.*"
        head = "| step | target | " + " | ".join(md_text(m) for m in self.methods) + " |"
        lines = [head, "|---|---|" + "---|" * len(self.methods)]
        for step, target in self.groups:
            cells = [self.cells[(step, target, m)].text() if (step, target, m) in self.cells else "-"
                     for m in self.methods]
            lines.append(f"| {step} | {md_text(target or '-')} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def part_table(rows: Sequence[Row], interval: Interval | None = None) -> PartTable:
    """Per step and target part, per method: samples (evaluated / run on), Step Acc@0.15d over the
    evaluated ones with its interval (when ``interval`` is given), median e_step."""
    methods = list(dict.fromkeys(r.method for r in rows))
    by: dict[tuple[int, str, str], list[Row]] = {}
    for r in rows:
        by.setdefault((r.step, r.target, r.method), []).append(r)
    groups = sorted({(s, t) for s, t, _ in by})
    cells = {}
    for (step, target, method), group in by.items():
        errors = np.array([r.e_step for r in group if r.e_step is not None], dtype=float)
        outcomes = (errors < HEADLINE_THRESHOLD).astype(float)
        acc = float(outcomes.mean()) if errors.size else None
        ci = interval(outcomes) if interval is not None and errors.size else None
        cell = Cell(f"{method}: step {step}, target {target or '-'} ({len(group)} samples)",
                    tuple((r.method, r.sample_id) for r in group))
        cells[(step, target, method)] = PartCell(len(group), int(errors.size), acc, ci,
                                                 float(np.median(errors)) if errors.size else None, cell)
    return PartTable(methods, groups, cells)


# -- the role confusion matrix ----------------------------------------------------------------------

def role_counts(row: Row) -> np.ndarray | None:
    """The row's 3x3 point counts [truth, predicted] over target / base / background, None when
    samples.csv has no role columns for it (a method without roles, an older table)."""
    m = np.zeros((3, 3), dtype=np.int64)
    seen = False
    for i, truth in enumerate(ROLES):
        for j, pred in enumerate(ROLES):
            v = getattr(row, f"roles_{truth}_as_{pred}", None)
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                m[i, j] = int(v)
                seen = True
    return m if seen else None


@dataclass
class Confusion:
    method: str
    counts: np.ndarray                   # [truth, predicted] points over every labelled point
    n_samples: int                       # samples with role counts
    cells: dict[tuple[str, str], Cell]   # (truth, predicted) -> samples with at least one such point

    def fractions(self) -> np.ndarray:
        """Row fractions: of the points of each true role, the share given each predicted role."""
        totals = self.counts.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(totals > 0, self.counts / np.maximum(totals, 1), np.nan)

    def markdown(self) -> str:
        f = self.fractions()
        lines = [f"**{md_text(self.method)}** ({self.n_samples} samples; rows: true role, columns: predicted)", "",
                 "| true \\ predicted | " + " | ".join(ROLES) + " |", "|---|" + "---|" * 3]
        for i, truth in enumerate(ROLES):
            cells = [f"{self.counts[i, j]:,} ({_fmt(f[i, j])})" for j in range(3)]
            lines.append(f"| **{truth}** | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def confusions(rows: Sequence[Row]) -> list[Confusion]:
    """One role confusion matrix per method that has role counts, summed over its samples."""
    out: dict[str, Confusion] = {}
    members: dict[tuple[str, str, str], list[Key]] = {}
    for r in rows:
        m = role_counts(r)
        if m is None:
            continue
        c = out.get(r.method)
        if c is None:
            c = out[r.method] = Confusion(r.method, np.zeros((3, 3), dtype=np.int64), 0, {})
        c.counts += m
        c.n_samples += 1
        for i, j in zip(*np.nonzero(m)):
            members.setdefault((r.method, ROLES[i], ROLES[j]), []).append((r.method, r.sample_id))
    for (method, truth, pred), keys in members.items():
        what = f"{truth} points labelled {pred}"
        out[method].cells[(truth, pred)] = Cell(f"{method}: {len(keys)} samples with {what}", tuple(keys))
    return list(out.values())


# -- two evaluations compared -----------------------------------------------------------------------

@dataclass
class Comparison:
    """Method A of one evaluation against method B of another (or the same), sample by sample."""

    label_a: str
    label_b: str
    sample_ids: list[str]                # samples both scored, with a pose in both (the scatter's points)
    e_a: np.ndarray
    e_b: np.ndarray
    paired: dict                         # pvra_viz.metrics.intervals.paired_comparison's result
    fixed: Cell                          # A fails, B passes: A's rows (why A failed)
    broken: Cell                         # A passes, B fails: B's rows (why B fails)
    no_pose: int = 0                     # common samples left off the scatter (no pose in A or B)

    @property
    def n_common(self) -> int:
        return self.paired["samples"]

    def summary(self) -> str:
        """The paired figures and the counts, in one line of markdown."""
        return (f"{self.n_common} samples in both; **fixed by B: {len(self.fixed)}** (A fails, B passes), "
                f"**broken by B: {len(self.broken)}** (A passes, B fails); "
                f"Step Acc@0.15d {_difference(self.paired[ACC_KEY])}, SLA-AUC {_difference(self.paired['sla_auc'])} "
                "(B - A, failures as misses, paired-bootstrap 95 % interval)")

    def markdown(self) -> str:
        return (self.summary() + ".  \n"
                f"Drawn: {len(self.sample_ids)} samples with a pose in both"
                + (f"; {self.no_pose} without a pose in A or B are not drawn." if self.no_pose else "."))


ACC_KEY = f"step_acc_{HEADLINE_THRESHOLD:.2f}"


def _difference(d: dict) -> str:
    """'0.500 -> 0.667 (+0.167 [-0.083, +0.417])' of a paired_comparison figure."""
    if d.get("difference") is None:
        return "-"
    ci = d.get("ci95")
    return (f"{d['a']:.3f} -> {d['b']:.3f} ({d['difference']:+.3f}"
            + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}])" if ci else ")"))


def _paired_cells(pair: dict, rows_a: Sequence[Row], method_a: str, rows_b: Sequence[Row], method_b: str,
                  label_a: str, label_b: str) -> tuple[Cell, Cell]:
    """(fixed by B: A's rows, broken by B: B's rows) of a paired comparison, worst first."""
    a = {r.sample_id: r for r in rows_a if r.method == method_a}
    b = {r.sample_id: r for r in rows_b if r.method == method_b}
    worst = lambda rs: sorted(rs, key=lambda r: (-r.rank_key, r.sample_id))  # noqa: E731
    fixed = worst(a[sid] for sid in pair["fixed_by_b"])
    broken = worst(b[sid] for sid in pair["broken_by_b"])
    return (Cell(f"fixed by {label_b}: the {len(fixed)} samples {label_a} fails and {label_b} passes",
                 tuple((r.method, r.sample_id) for r in fixed)),
            Cell(f"broken by {label_b}: the {len(broken)} samples {label_a} passes and {label_b} fails",
                 tuple((r.method, r.sample_id) for r in broken)))


def compare(rows_a: Sequence[Row], method_a: str, rows_b: Sequence[Row], method_b: str,
            label_a: str = "A", label_b: str = "B") -> Comparison:
    """Per sample both scored: e_step of A against B; the difference of Step Acc@0.15d and SLA-AUC
    with its paired-bootstrap interval, and the samples B fixes and breaks (the metrics engine's
    :func:`~pvra_viz.metrics.intervals.paired_comparison`)."""
    from pvra_viz.metrics.intervals import paired_comparison

    ra = [r for r in rows_a if r.method == method_a]
    rb = [r for r in rows_b if r.method == method_b]
    pair = paired_comparison(ra, rb, label_a, label_b)
    b = {r.sample_id: r for r in rb}
    ids, ea, eb, no_pose = [], [], [], 0
    for r in ra:
        other = b.get(r.sample_id)
        if other is None:
            continue
        if r.e_step is None or other.e_step is None:
            no_pose += 1
            continue
        ids.append(r.sample_id)
        ea.append(r.e_step)
        eb.append(other.e_step)
    fixed, broken = _paired_cells(pair, ra, method_a, rb, method_b, label_a, label_b)
    return Comparison(label_a, label_b, ids, np.array(ea, float), np.array(eb, float), pair, fixed, broken, no_pose)


def paired_comparisons(rows: Sequence[Row]) -> list[Comparison]:
    """Every two methods of one evaluation compared on the samples both scored (B = the later)."""
    methods = list(dict.fromkeys(r.method for r in rows))
    return [compare(rows, x, rows, y, x, y) for i, x in enumerate(methods) for y in methods[i + 1:]]


# -- what-if ----------------------------------------------------------------------------------------

@dataclass
class WhatIf:
    """Per method, Step Acc@0.15d and SLA-AUC as measured and with each error component removed
    (:func:`pvra_viz.metrics.whatif.whatif_summary`), and per variant the samples it would fix."""

    methods: list[str]
    summaries: dict[str, dict]                    # method -> whatif_summary
    fixes: dict[tuple[str, str], Cell]            # (method, variant) -> failing samples that would pass

    def markdown(self) -> str:
        from pvra_viz.metrics.whatif import VARIANTS, variant_label

        lines = ["| estimate | " + " | ".join(f"{md_text(m)}: Acc@0.15d / SLA-AUC (fixes)" for m in self.methods) + " |",
                 "|---|" + "---|" * len(self.methods)]
        for v in VARIANTS:
            cells = []
            for m in self.methods:
                fig = self.summaries[m][v]
                fixes = "" if v == "measured" else f" ({len(self.fixes.get((m, v), ()))})"
                cells.append(f"{_fmt(fig[ACC_KEY])} / {_fmt(fig['sla_auc'])}{fixes}")
            lines.append(f"| {variant_label(v)} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def whatif(rows: Sequence[Row]) -> WhatIf | None:
    """The what-if table of an evaluation; None when samples.csv has no what-if columns."""
    from pvra_viz.metrics.whatif import VARIANTS, variant_label, whatif_summary

    if not any(getattr(r, f"e_step_{v}", None) is not None for r in rows for v in VARIANTS[1:]):
        return None
    methods = list(dict.fromkeys(r.method for r in rows))
    summaries = {m: whatif_summary([r for r in rows if r.method == m]) for m in methods}
    fixes: dict[tuple[str, str], Cell] = {}
    for m in methods:
        failing = [r for r in rows if r.method == m and r.e_step is not None and not r.passed]
        for v in VARIANTS[1:]:
            keys = tuple((m, r.sample_id) for r in failing
                         if getattr(r, f"e_step_{v}", None) is not None and getattr(r, f"e_step_{v}") < HEADLINE_THRESHOLD)
            if keys:
                fixes[(m, v)] = Cell(f"{m}: the {len(keys)} failing samples that pass with the {variant_label(v)}", keys)
    return WhatIf(methods, summaries, fixes)


def keys_of(ids: Iterable[str], method: str) -> tuple[Key, ...]:
    """Sample ids of one method as keys (the metrics engine's fixed-by / broken-by lists)."""
    return tuple((method, str(sid)) for sid in ids)
