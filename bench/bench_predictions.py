"""Predictions in the Dataset view: what a method costs a sample switch (issue 10's speed goals).

Prints one JSON line per figure. Generates a 640x480 dataset with `pvra-viz synth`, opens the
app in headless Chromium (a real client: messages are serialised and sent) with the Dataset view
hidden in the browser afterwards (the *server only* condition of bench_viewer.py: the browser no
longer draws 300k points in software on the same 2 cores), and times, in one run:

- ``next_ground_truth``: DatasetPanel.show on Next with no method loaded (the reference);
- ``next_cached_predictions``: the same switches with a method loaded whose predictions are all
  cached (what Next finds after the prefetch): goal no slower than the reference (ratio <= 1);
- ``new_sample_until_boxes``: a jump to a sample neither loaded nor predicted, from the click
  until the method's boxes are sent: goal <= 150 ms with the demo checkpoint. Without the demo
  checkpoint (issue 9 not landed) an untrained checkpoint of the same preset runs instead: the
  same network, the same compute; the line says which.

    .venv/bin/python bench/bench_predictions.py [--samples 16]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _checkpoint(tmp: Path) -> tuple[Path, str]:
    from pvra_viz.predictors.pvra import demo_checkpoint_path

    return demo_checkpoint_path(), "demo checkpoint"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=16, help="switches of each kind")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.browser.conftest import CHROMIUM_ARGS

    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "bench640"
        subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                        "--views-per-step", str(max(2, args.samples // 4 + 1)), "--width", "640", "--height", "480",
                        "--seed", "1", "--noise", "--quiet"], cwd=ROOT, check=True, capture_output=True)
        checkpoint, which = _checkpoint(tmp)
        app = ViewerApp(demo_kit(), port=0, data=data, annotations_root=ROOT / "annotations")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            page.goto(f"{app.url}/?fixedDpr=1")
            while not app.sessions:
                time.sleep(0.05)
            session = next(iter(app.sessions.values()))
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            while panel.shown.sample is None:
                time.sleep(0.05)
            session.view.value = "Assembly"  # server only: see the docstring
            dataset = panel.dataset
            keys = [(s, i) for s in dataset.steps for i in range(dataset.count(s))][: args.samples + 1]

            def settle() -> None:
                """Wait until the tab's sample prefetcher and the method worker are idle."""
                deadline = time.time() + 60
                while time.time() < deadline:
                    with panel.prefetcher._lock:
                        busy = any(not f.done() for f in panel.prefetcher._futures.values())
                    with app.methods.runner._lock:
                        busy = busy or any(not f.done() for f in app.methods.runner._futures.values())
                    if not busy:
                        return
                    time.sleep(0.01)

            hook_ms: list[float] = []

            def next_switches() -> list[float]:
                panel.show(*keys[0])
                out = []
                hook_ms.clear()
                for key in keys[1:]:
                    settle()
                    out.append(panel.show(*key)["total"])
                    hook_ms.append(panel.predictions.last_shown_ms)
                return out

            gt_only = next_switches()
            method = app.methods.load("checkpoint", str(checkpoint), dataset=dataset, kit=dataset.kit)
            for s, i in keys:  # every prediction cached, as Next finds it after the prefetch
                app.methods.prediction(dataset, dataset.sample(s, i), method).result()
            cached = next_switches()

            # A jump to a sample neither loaded nor predicted: from the click until its boxes are sent.
            until_boxes, run_ms = [], []
            for s, i in keys[1:]:
                settle()
                with panel.prefetcher._lock:
                    panel.prefetcher._futures.clear()
                app.methods.runner.forget(lambda key: True)
                t0 = time.perf_counter()
                panel.show(s, i)
                while method.name not in panel.predictions.drawn_at:
                    time.sleep(0.0005)
                until_boxes.append((panel.predictions.drawn_at[method.name] - t0) * 1e3)
                run_ms.append(panel.predictions.results[method.name].run_ms)
            browser.close()
        app.stop()

    def line(name, values, **extra):
        print(json.dumps({"name": name, "value": round(statistics.median(values), 2), "unit": "ms (median)",
                          "p90_ms": round(float(np.percentile(values, 90)), 2), "samples": len(values),
                          "resolution": "640x480", **extra}), flush=True)

    line("dataset_view_next_ground_truth_total_ms", gt_only, note="no method loaded: the reference")
    line("dataset_view_next_cached_predictions_total_ms", cached, method=which,
         ratio_to_ground_truth=round(statistics.median(cached) / statistics.median(gt_only), 3), goal_ratio=1.0)
    line("dataset_view_next_cached_predictions_hook_ms", hook_ms, method=which,
         note="of which drawing the cached predictions (boxes, CAD, caption, inspector)")
    line("dataset_view_new_sample_until_boxes_ms", until_boxes, method=which, goal_ms=150)
    line("dataset_view_new_sample_predict_ms", run_ms, method=which,
         note="of which predict() on the worker thread (scored after the boxes are sent)")
    print(json.dumps({"name": "bench_predictions_wall_s", "value": round(time.perf_counter() - started, 1), "unit": "s"}))


if __name__ == "__main__":
    main()
