"""Issue 26: intervals a reader can trust on small cells, and one sample set per column.

- The accuracy's 95 % interval covers the true accuracy at least 93 % of the time on simulated
  cells of 12 and 40 samples at true accuracies 0.90 and 0.97 (where the percentile bootstrap
  covered 72 % and 68 %), through the figures a report prints (``summarise``), seeded.
- The bootstrap's ends (AUCs, SSA) are converged: other seeds move them by at most one step of
  the figure.
- Every row of a method's column is over the same samples, and the counts are printed in
  report.md, report.html and the app; a NaN in a hand-edited samples.csv is a message naming
  the row.
"""

from __future__ import annotations

import html
import json

import numpy as np
import pytest

from pvra_viz.markup import md_document
from pvra_viz.metrics.errors import SampleScore
from pvra_viz.metrics.evaluate import EvaluationResult, MethodInfo
from pvra_viz.metrics.intervals import bootstrap_ci, per_sample_figures, proportion_ci
from pvra_viz.metrics.report import load_evaluation, write_report
from pvra_viz.metrics.summary import summarise
from pvra_viz.metrics.tables import table_rows
from pvra_viz.triage import TriageError, read_samples_csv

CELLS = 2000


def _coverage(n: int, p: float, method: str, seed: int = 26) -> float:
    hits = np.random.default_rng([seed, n, int(p * 100)]).binomial(n, p, size=CELLS)
    covered = 0
    for k in hits:
        lo, hi = proportion_ci(int(k), n, method)
        covered += lo <= p <= hi
    return covered / CELLS


@pytest.mark.parametrize("n, p", [(12, 0.90), (40, 0.90), (12, 0.97), (40, 0.97), (200, 0.90)])
def test_the_accuracy_interval_covers_the_truth_on_small_cells(n, p):
    assert _coverage(n, p, "wilson") >= 0.93
    assert _coverage(n, p, "clopper-pearson") >= 0.95  # the exact one never undercovers


def _scores(e_steps, method="m"):
    return [SampleScore(f"stage_1/{i}", method, 1, "t", "b", e_target=e, e_assembly=e, e_step=e)
            for i, e in enumerate(e_steps)]


def test_the_reports_carry_that_interval_and_it_is_never_zero_width():
    """What report.md prints for a cell in which every sample passes: not [1, 1]."""
    rng = np.random.default_rng(3)
    covered = 0
    for _ in range(300):  # through summarise itself, as evaluate reports it
        e = np.where(rng.random(12) < 0.9, 0.05, 0.30)
        ci = summarise(_scores(e.tolist()))["step_acc"]["0.15"]["ci95"]
        covered += ci[0] <= 0.9 <= ci[1]
    assert covered / 300 >= 0.93
    all_pass = summarise(_scores([0.01] * 12))["step_acc"]["0.15"]
    assert all_pass["value"] == 1.0 and all_pass["ci95"][0] < 0.8 and all_pass["ci95"][1] == 1.0
    one = summarise(_scores([0.01]))
    assert one["step_acc"]["0.15"]["ci95"][0] < 0.25  # n = 1 says almost nothing
    cells = dict(table_rows({"m": one}))
    assert "(n = 1: no spread to measure)" in cells["SLA-AUC"][0]  # a bootstrap of one sample: said so
    cells = dict(table_rows({"m": summarise(_scores([0.01] * 12))}))
    assert "(every one of the 12 samples alike)" in cells["SLA-AUC"][0]


@pytest.mark.parametrize("n, max_spread", [(40, 0.0026), (200, 0.0011)])
def test_the_bootstrap_ends_are_converged(n, max_spread):
    """10,000 resamples: 20 other seeds move an end of BOP's AUC by at most one step of the
    figure (1 / (10 n)) at n = 40, and by 0.001 at n = 200."""
    e = np.abs(np.random.default_rng(1).normal(0.08, 0.06, size=n))
    x = per_sample_figures(e)["auc_bop"]
    ends = np.array([bootstrap_ci(x, seed=s) for s in range(20)])
    assert (ends.max(axis=0) - ends.min(axis=0)).max() <= max_spread


def _mixed_result() -> EvaluationResult:
    """One method with both poses on 3 samples, a target pose only on 2, an assembled pose only on 1."""
    scores = []
    for i, (e_t, e_a) in enumerate([(0.02, 0.04), (0.06, 0.10), (0.01, 0.30), (0.03, None), (0.40, None), (None, 0.05)]):
        both = e_t is not None and e_a is not None
        scores.append(SampleScore(f"stage_1/{i}", "half", 1, "t", "b", e_target=e_t, e_assembly=e_a,
                                  e_step=(e_t + e_a) / 2 if both else None,
                                  failure=None if both else "one pose only"))
    return EvaluationResult(dataset="/data/x", layout="6dapose", split=None, kit="demo", steps=[1], limit=None,
                            methods=[MethodInfo("half", "half=x.csv", "bop_csv", "x.csv")], scores=scores, n_samples=6)


def test_every_row_of_a_column_is_over_the_same_samples_and_the_counts_are_shown(tmp_path):
    result = _mixed_result()
    s = result.overall()["half"]
    assert (s["samples"], s["evaluated"], s["evaluated_target"], s["evaluated_assembly"]) == (6, 3, 5, 4)
    both_t, both_a = np.array([0.02, 0.06, 0.01]), np.array([0.04, 0.10, 0.30])
    auc = lambda e: float(np.mean(1 - np.minimum(e, 0.5) / 0.5))  # noqa: E731  (the exact integral)
    assert s["target_auc"]["integral"]["value"] == pytest.approx(auc(both_t))  # not over the 5 target poses
    assert s["assembly_auc"]["integral"]["value"] == pytest.approx(auc(both_a))  # not over the 4
    with_failures = lambda e: float(np.sum(1 - np.minimum(e, 0.5) / 0.5)) / 6  # noqa: E731
    assert s["target_auc"]["integral"]["with_failures"] == pytest.approx(with_failures(both_t))
    assert s["step_acc"]["0.15"]["value"] == pytest.approx(2 / 3)

    write_report(result, tmp_path / "eval")
    md = (tmp_path / "eval" / "report.md").read_text()
    page = (tmp_path / "eval" / "report.html").read_text()
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert "| Samples | 3 / 6 |" in md and "| Target / assembly poses | 5 / 4 |" in md
    assert "Target / assembly poses" in page and ">5 / 4<" in page
    assert report["overall"]["half"]["evaluated_target"] == 5
    # The same figures everywhere, also after the folder is read back (the app's path).
    from pvra_viz.viewer.evaluation.panel import report_for_panel

    panel = report_for_panel(load_evaluation(tmp_path / "eval"))
    for label, cells in table_rows(result.overall()):
        line = md_document(f"| {label} | {cells[0]} |")  # (an "@" behind a word joiner: no mailto link)
        assert line in md and line in panel, line
        assert html.escape(cells[0]) in page, cells[0]


def test_a_nan_in_a_hand_edited_samples_csv_names_the_row(tmp_path):
    write_report(_mixed_result(), tmp_path / "eval")
    path = tmp_path / "eval" / "samples.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    row = lines[2].split(",")
    row[header.index("e_step")] = "nan"
    lines[2] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"samples\.csv: line 3 \(sample 'stage_1/1', method 'half'\): column 'e_step' is 'nan'"):
        load_evaluation(tmp_path / "eval")
    with pytest.raises(TriageError, match=r"samples\.csv: line 3: column 'e_step' is 'nan'"):
        read_samples_csv(path)
