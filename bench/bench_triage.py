"""Failure triage benchmarks: one JSON line per figure.

    .venv/bin/python bench/bench_triage.py [--rows 2000] [--repeats 30]

Goal (issue 10): the Failures table with 2,000 rows filters and sorts in under 50 ms.
The rows are a synthetic samples.csv of one method (e_step drawn at random, 5 % without a pose,
4 steps, 4 target parts); figures are median ms:
- triage_read_csv_2000: reading samples.csv into rows (once per Open evaluation).
- triage_rank_2000: the default view (every row of the method ranked worst first).
- triage_filter_2000: a step, outcome "fail", a target part and an e_step range at once, ranked.
- triage_compare_2000: the samples where one method passes and another fails (2 x 2,000 rows).
- failures_refresh_2000: the Failures view's whole refresh on a filter change (filter, rank and
  relabel the page's row buttons; a viser server with no browser, so the websocket send is not
  in it).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import emit, median_ms, panel_session  # noqa: E402
from pvra_viz import triage  # noqa: E402

TARGETS = {1: "sun_gear", 2: "housing", 3: "carrier", 4: "cover"}


def write_table(path: Path, n: int, methods=("A", "B"), seed: int = 0) -> Path:
    """A synthetic samples.csv of ``n`` rows per method (also bench_evaluation_view's)."""
    rng = np.random.default_rng(seed)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "sample_id", "step", "target", "base", "mssd_target_mm", "mssd_assembly_mm", "e_target",
                    "e_assembly", "e_step", "pass", "iou_target", "iou_base", "time_s", "failure"])
        for m in methods:
            for i in range(n):
                step = 1 + i % 4
                sid = f"stage_{step}/{i // 4}"
                if rng.random() < 0.05:
                    w.writerow([m, sid, step, TARGETS[step], "motor", "", "", "", "", "", 0, "", "", 0.1, "voting failed"])
                    continue
                e = float(rng.gamma(2.0, 0.06))
                w.writerow([m, sid, step, TARGETS[step], "motor", e * 40, e * 40, e, e, e, int(e < 0.15), 0.9, 0.8, 0.1, ""])
    return path


def main() -> None:
    """Time reading, ranking, filtering and comparing a synthetic samples.csv; one JSON line per figure."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    n = args.rows
    with tempfile.TemporaryDirectory() as tmp:
        path = write_table(Path(tmp) / "samples.csv", n)
        emit(f"triage_read_csv_{n}", median_ms(lambda: triage.read_samples_csv(path), args.repeats), "ms",
             rows=2 * n, goal="once per Open evaluation")
        rows = triage.read_samples_csv(path)
        default = triage.Filter(method="A")
        emit(f"triage_rank_{n}", median_ms(lambda: triage.filter_rows(rows, default), args.repeats), "ms", goal="< 50 ms")
        narrow = triage.Filter(method="A", steps=frozenset({2}), outcome="fail", target="housing", e_min=0.15, e_max=0.6)
        emit(f"triage_filter_{n}", median_ms(lambda: triage.filter_rows(rows, narrow), args.repeats), "ms", goal="< 50 ms")
        emit(f"triage_compare_{n}", median_ms(lambda: triage.disagreements(rows, "A", "B"), args.repeats), "ms",
             goal="< 50 ms")

        from pvra_viz.viewer.failures.panel import FailuresPanel

        with panel_session("Failures") as session:
            panel = FailuresPanel(session)
            panel.open_folder(Path(tmp))
            outcomes = iter(["fail", "all"] * (args.repeats + 10))

            def refresh():
                panel.outcome.value = next(outcomes)  # fires the panel's own on_update, as a click does
            emit(f"failures_refresh_{n}", median_ms(refresh, args.repeats), "ms", goal="< 50 ms")


if __name__ == "__main__":
    main()
