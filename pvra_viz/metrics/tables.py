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


def _fci(x, ci, n: int | None = None, digits: int = 3) -> str:
    """``0.893 [0.856, 0.925]``: a figure with its 95 % interval (the figure alone without one),
    the interval's ends to ``digits`` decimals (2 for the bootstrap's: its Monte-Carlo error is
    about 0.001). An interval of zero width is never shown as certain: it says why."""
    if x is None or not ci:
        return _f(x)
    text = f"{x:.3f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    if ci[0] == ci[1]:
        text += " (n = 1: no spread to measure)" if n == 1 else f" (every one of the {n} samples alike)"
    return text


def table_rows(summaries: dict[str, dict]) -> list[tuple[str, list[str]]]:
    """(label, one cell per method) for Table 2's rows. Every figure of a column is over the same
    samples: those with both poses (Samples), and in brackets every readable one."""
    names = list(summaries)
    rows = [("Samples", [f"{summaries[m]['evaluated']} / {summaries[m]['samples']}" for m in names]),
            ("Target / assembly poses", [f"{summaries[m].get('evaluated_target', '-')} / "
                                         f"{summaries[m].get('evaluated_assembly', '-')}" for m in names]),
            ("SSA", [_fci(summaries[m]["ssa"], summaries[m].get("ssa_ci95"), summaries[m].get("evaluated_roles"), 2)
                     for m in names])]
    for key, label, _ in AUC_ROWS:
        cells = []
        for m in names:
            a = summaries[m][key]
            cells.append(f"{_fci(a['bop']['value'], a['bop'].get('ci95'), summaries[m]['evaluated'], 2)} "
                         f"({_f(a['bop']['with_failures'])}); "
                         f"∫ {_f(a['integral']['value'])} ({_f(a['integral']['with_failures'])})")
        rows.append((label, cells))
    for k in ACC_THRESHOLDS:
        label = f"Step Acc@{k:.2f}d" + (" (headline)" if k == HEADLINE_THRESHOLD else "")
        cells = []
        for m in names:
            acc = summaries[m]["step_acc"][f"{k:.2f}"]
            cells.append(f"{_fci(acc['value'], acc.get('ci95'), summaries[m]['evaluated'])} ({_f(acc['with_failures'])})")
        rows.append((label, cells))
    return rows


def format_table(summaries: dict[str, dict]) -> list[str]:
    """Table 2 as markdown lines (one column per method)."""
    lines = ["| metric | " + " | ".join(md_text(m) for m in summaries) + " |", "|---|" + "---|" * len(summaries)]
    lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in table_rows(summaries)]
    return lines


def table_legend(accuracy_interval: str = "wilson") -> str:
    """The text under Table 2, naming the intervals it carries."""
    accuracy = ("Clopper-Pearson's exact interval" if accuracy_interval == "clopper-pearson"
                else "Wilson's score interval")
    return (
        "Samples: samples with both poses / readable samples; every accuracy and AUC of a column is over the "
        "samples with both poses, and in brackets over every readable sample with each failure counted as a miss "
        "(a sample with one pose only is a failure in every row). Target / assembly poses: the samples with each "
        "pose. AUC over 0 to 0.50 d: first BOP's definition (the mean of the accuracies at 0.05, 0.10, ..., "
        "0.50), then ∫ the exact integral, mean(max(0.5 - e, 0) / 0.5). SSA = (IoU_target + IoU_base) / 2 over "
        "the points each method labelled; a role absent from both ground truth and prediction is left out of "
        "that sample's mean (a method without roles shows -). In square brackets the 95 % interval: for an "
        f"accuracy {accuracy} (three decimals), for an AUC and SSA the percentile bootstrap over samples "
        f"({N_RESAMPLES:,} seeded resamples; two decimals, its Monte-Carlo error is about 0.001).")


