"""Table 2 and the paired comparisons as the reports show them: one row of cells per figure, the
markdown lines, the legend under the table.

report.md, report.html and ``pvra-viz evaluate``'s terminal print all show these tables; they sit
here, below both report modules, so that :mod:`~pvra_viz.metrics.report` (which writes every file,
report.html included) and :mod:`~pvra_viz.metrics.report_html` import them from one place.
"""

from __future__ import annotations

from pvra_viz.markup import md_text
from pvra_viz.metrics.accuracy import ACC_THRESHOLDS, AUC_ROWS, HEADLINE_THRESHOLD
from pvra_viz.metrics.evaluate import EvaluationResult
from pvra_viz.metrics.intervals import N_RESAMPLES, pairwise_comparisons


def comparisons(result: EvaluationResult) -> list[dict]:
    """The paired comparison of every two methods of the evaluation."""
    return pairwise_comparisons({m: result.scores_of(m) for m in result.method_names})


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _fci(x, ci) -> str:
    """``0.893 [0.856, 0.925]``: a figure with its 95 % interval (the figure alone without one)."""
    return _f(x) if x is None or not ci else f"{x:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


def table_rows(summaries: dict[str, dict]) -> list[tuple[str, list[str]]]:
    """(label, one cell per method) for Table 2's rows."""
    names = list(summaries)
    rows = [("Samples", [f"{summaries[m]['evaluated']} / {summaries[m]['samples']}" for m in names]),
            ("SSA", [_fci(summaries[m]["ssa"], summaries[m].get("ssa_ci95")) for m in names])]
    for key, label, _ in AUC_ROWS:
        cells = []
        for m in names:
            a = summaries[m][key]
            cells.append(f"{_fci(a['bop']['value'], a['bop'].get('ci95'))} ({_f(a['bop']['with_failures'])}); "
                         f"∫ {_f(a['integral']['value'])} ({_f(a['integral']['with_failures'])})")
        rows.append((label, cells))
    for k in ACC_THRESHOLDS:
        label = f"Step Acc@{k:.2f}d" + (" (headline)" if k == HEADLINE_THRESHOLD else "")
        rows.append((label, [f"{_fci(summaries[m]['step_acc'][f'{k:.2f}']['value'], summaries[m]['step_acc'][f'{k:.2f}'].get('ci95'))} "
                             f"({_f(summaries[m]['step_acc'][f'{k:.2f}']['with_failures'])})" for m in names]))
    return rows


def format_table(summaries: dict[str, dict]) -> list[str]:
    """Table 2 as markdown lines (one column per method)."""
    lines = ["| metric | " + " | ".join(md_text(m) for m in summaries) + " |", "|---|" + "---|" * len(summaries)]
    lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in table_rows(summaries)]
    return lines


TABLE_LEGEND = (
    "Samples: samples with both poses / readable samples. Each accuracy and AUC: over the evaluated samples, "
    "in brackets with every failure counted as a miss. AUC over 0 to 0.50 d: first BOP's definition (the mean "
    "of the accuracies at 0.05, 0.10, ..., 0.50), then ∫ the exact integral, mean(max(0.5 - e, 0) / 0.5). "
    "SSA = (IoU_target + IoU_base) / 2 over the points each method labelled; a role absent from both ground "
    "truth and prediction is left out of that sample's mean (a method without roles shows -). "
    f"In square brackets: the 95 % bootstrap interval over samples ({N_RESAMPLES} seeded resamples)."
)
