"""Evaluation view analysis benchmarks: one JSON line per figure.

    .venv/bin/python bench/bench_evaluation_view.py [--samples 1724] [--repeats 30]

Goal (issue 17): from a click on a histogram bin to the filtered list in the Failures view
<= 100 ms server side. The rows are a synthetic samples.csv (bench_triage's: e_step drawn at
random, 5 % without a pose, 4 steps) of 3 methods; figures are median ms:
- analysis_show_<n>: the analysis panel on a new evaluation (read samples.csv, histogram, part
  table, confusion, the plot and tables sent to no browser).
- bin_to_failures_<n>: a histogram bin chosen and *Open bin in Failures* pressed, until the Failures
  view has drawn exactly that bin's rows (its button callbacks fired as a click does; a viser server
  with no browser, so the websocket send is not in it). The bins alternate between two of the
  largest, so every repeat redraws the list.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import emit, median_ms, panel_session  # noqa: E402
from bench.bench_triage import write_table  # noqa: E402


def main() -> None:
    """Time the analysis panel on a new evaluation and a histogram bin opened in Failures."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=1724)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    n = args.samples
    from pvra_viz.viewer.evaluation.analysis import EvaluationAnalysis
    from pvra_viz.viewer.failures.panel import FailuresPanel

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_table(folder / "samples.csv", n, methods=("A", "B", "C"))
        with panel_session("Evaluation") as session:
            failures = session.panels["Failures"] = FailuresPanel(session)
            panel = EvaluationAnalysis(session)
            panel.set_active(True)  # the Evaluation view open: the plots are sent (to no browser)
            emit(f"analysis_show_{n}", median_ms(lambda: panel.show(folder), args.repeats), "ms",
                 rows=3 * n, goal="once per evaluation shown")
            failures.open_folder(folder)
            options = sorted(panel.choices[id(panel.hist_bin)], key=lambda o: -len(panel.choices[id(panel.hist_bin)][o][1]))
            picks = iter([options[0], options[1]] * (args.repeats + 10))

            def bin_to_failures():
                option = next(picks)
                panel.hist_bin.value = option
                panel.hist_open.value = True  # fires the button's on_click, as a click does
                want = panel.choices[id(panel.hist_bin)][option][1].keys
                assert {(r.method, r.sample_id) for r in failures.shown} == set(want)
            emit(f"bin_to_failures_{n}", median_ms(bin_to_failures, args.repeats), "ms", rows=3 * n,
                 goal="<= 100 ms server side")


if __name__ == "__main__":
    main()
