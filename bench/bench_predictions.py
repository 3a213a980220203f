"""Predictions in the Dataset view: what a method costs a sample switch (issue 10's speed goals).

Prints one JSON line per figure. Generates a 640x480 dataset with `pvra-viz synth`, opens the
app in headless Chromium (a real client: messages are serialised and sent) with the Dataset view
hidden in the browser afterwards (the *server only* condition of bench_viewer.py: the browser no
longer draws 300k points in software on the same 2 cores), and times, in one run:

- ``next_ground_truth``: DatasetPanel.show on Next with no method loaded (the reference);
- ``next_cached_predictions``: the same switches with a method loaded whose predictions are all
  cached (what Next finds after the prefetch): goal no slower than the reference (ratio <= 1);
- ``new_sample_until_boxes``: a jump to a sample neither loaded nor predicted, from the click
  until the method's boxes are sent: goal <= 150 ms with the demo checkpoint;
- ``new_sample_until_boxes_during_startup_evaluation``: the same jumps while the start-up
  evaluation (what ``python app.py`` runs in the background, ``viewer/evaluation/auto_evaluate.py``) scores
  the method on the dataset, with the ratio to the previous figure: what the first look costs the
  first view a user opens. The jumps stop when the evaluation ends (the count is printed).

A wait (the page, the loader, a prediction) longer than ``--wait-s`` seconds (twice that for
the loader and the method), or a run longer than ``--budget-s``, stops the bench: it prints the
figures measured so far, then a line ``{"stopped": "<why>", ...}``, and exits with status 3
(bench/_common.py).

    .venv/bin/python bench/bench_predictions.py [--samples 16] [--budget-s 300] [--wait-s 60]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import (Budget, add_budget_options, dataset_view, emit, emit_timings, run,  # noqa: E402
                           synth_dataset)


def main() -> int:
    """Time sample switches with and without a method's predictions; one JSON line per figure."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=16, help="switches of each kind")
    add_budget_options(parser)
    args = parser.parse_args()
    from pvra_viz.predictors.pvra import demo_checkpoint_path

    budget = Budget(args.budget_s)
    checkpoint, which = demo_checkpoint_path(), "demo checkpoint"
    # Filled as they are measured, so that a bench that stops early still prints them.
    got: dict[str, list[float]] = {"gt_only": [], "cached": [], "hook": [], "until_boxes": [], "run": [],
                                   "during_startup": [], "startup_s": [], "startup_samples": []}

    def measure() -> None:
        with tempfile.TemporaryDirectory() as tmp:
            data = synth_dataset(Path(tmp) / "bench640", max(2, args.samples // 4 + 1), budget)
            with dataset_view(data, budget, args.wait_s) as (app, session, panel):
                session.view.value = "Assembly"  # server only: see the docstring
                switch_all(args, budget, app, panel, checkpoint, got)

    def report() -> None:
        emit_timings("dataset_view_next_ground_truth_total_ms", got["gt_only"], resolution="640x480",
                     note="no method loaded: the reference")
        ratio = {}
        if got["gt_only"] and got["cached"]:
            ratio = dict(ratio_to_ground_truth=round(float(np.median(got["cached"]) / np.median(got["gt_only"])), 3))
        emit_timings("dataset_view_next_cached_predictions_total_ms", got["cached"], resolution="640x480",
                     method=which, **ratio, goal_ratio=1.0)
        emit_timings("dataset_view_next_cached_predictions_hook_ms", got["hook"], resolution="640x480", method=which,
                     note="of which drawing the cached predictions (boxes, CAD, caption, inspector)")
        emit_timings("dataset_view_new_sample_until_boxes_ms", got["until_boxes"], resolution="640x480",
                     method=which, goal_ms=150)
        emit_timings("dataset_view_new_sample_predict_ms", got["run"], resolution="640x480", method=which,
                     note="of which predict() on the worker thread (scored after the boxes are sent)")
        ratio = {}
        if got["until_boxes"] and got["during_startup"]:
            ratio = dict(ratio_to_new_sample_until_boxes=round(
                float(np.median(got["during_startup"]) / np.median(got["until_boxes"])), 3))
        emit_timings("dataset_view_new_sample_until_boxes_during_startup_evaluation_ms", got["during_startup"],
                     resolution="640x480", method=which, **ratio,
                     note="jumps while the start-up evaluation (lowest CPU priority) scores the method")
        if got["startup_s"]:
            emit("startup_evaluation_s", got["startup_s"][0], "s", digits=1, method=which,
                 samples=int(got["startup_samples"][0]), note="the start-up evaluation's wall time, the jumps beside it")
        emit("bench_predictions_wall_s", budget.elapsed(), "s", digits=1)

    return run("bench_predictions", budget, measure, report)


def switch_all(args, budget: Budget, app, panel, checkpoint: Path, got: dict) -> None:
    """Next without a method, Next with cached predictions, jumps until the boxes (alone, then
    beside the start-up evaluation): into ``got``."""
    dataset = panel.dataset
    keys = [(s, i) for s in dataset.steps for i in range(dataset.count(s))][: args.samples + 1]

    def settle() -> None:
        """Wait until the tab's sample prefetcher and the method worker are idle."""
        def idle() -> bool:
            with panel.prefetcher._lock:
                busy = any(not f.done() for f in panel.prefetcher._futures.values())
            with app.methods.runner._lock:
                return not (busy or any(not f.done() for f in app.methods.runner._futures.values()))

        budget.wait_until(idle, "the sample loader and the method worker to be idle", 2 * args.wait_s, poll_s=0.01)

    def next_switches(into: list[float], hook_ms: list[float] | None = None) -> None:
        panel.show(*keys[0])
        for key in keys[1:]:
            settle()
            into.append(panel.show(*key)["total"])
            if hook_ms is not None:
                hook_ms.append(panel.predictions.last_shown_ms)

    next_switches(got["gt_only"])
    method = app.methods.load("checkpoint", str(checkpoint), dataset=dataset, kit=dataset.kit)
    for s, i in keys:  # every prediction cached, as Next finds it after the prefetch
        future = app.methods.prediction(dataset, dataset.sample(s, i), method)
        budget.call(f"the prediction of {s}/{i} to cache", 2 * args.wait_s, future.result)
    next_switches(got["cached"], got["hook"])

    def jump(s: int, i: int) -> float:
        """A jump to a sample neither loaded nor predicted: ms from the click until its boxes are sent."""
        with panel.prefetcher._lock:
            panel.prefetcher._futures.clear()
        app.methods.runner.forget(lambda key: True)
        t0 = time.perf_counter()
        panel.show(s, i)
        # The figure is the time stamp the panel took when it sent the boxes, not the end of this wait.
        budget.wait_until(lambda: method.name in panel.predictions.drawn_at, f"the boxes of {s}/{i}", 2 * args.wait_s,
                          poll_s=0.0005)
        return (panel.predictions.drawn_at[method.name] - t0) * 1e3

    for s, i in keys[1:]:
        settle()
        got["until_boxes"].append(jump(s, i))
        got["run"].append(panel.predictions.results[method.name].run_ms)

    # The same jumps beside the start-up evaluation of every sample (python app.py's first look).
    from pvra_viz.viewer.evaluation.auto_evaluate import start_auto_evaluation

    settle()
    with tempfile.TemporaryDirectory() as evaluations:
        app.evaluations_root = Path(evaluations)  # the bench writes nothing into the user's cache
        t_start = time.perf_counter()
        job = start_auto_evaluation(app, dataset)
        n = 0
        while not job.finished:
            s, i = keys[1 + n % (len(keys) - 1)]
            got["during_startup"].append(jump(s, i))  # no settling: a user clicks on
            n += 1
        budget.wait_until(lambda: job.finished, "the start-up evaluation", 10 * args.wait_s)
        got["startup_s"].append(time.perf_counter() - t_start)
        got["startup_samples"].append(job.total)
        if job.state != "done":
            raise RuntimeError(f"the start-up evaluation ended '{job.state}': {job.error}")


if __name__ == "__main__":
    sys.exit(main())
