"""Viewer benchmarks: server-side work to switch samples in the Dataset view.

Prints one JSON line per figure. Generates a 640x480 dataset with `pvra-viz synth` into a
temporary folder, opens the app in headless Chromium (a real client, so the messages really
are serialised and sent), and times DatasetPanel.show (load, back-project, colour, send).

    .venv/bin/python bench/bench_viewer.py [--samples 24]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=24)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.browser.conftest import CHROMIUM_ARGS

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bench640"
        subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                        "--views-per-step", str(max(2, args.samples // 4)), "--width", "640", "--height", "480",
                        "--seed", "1", "--noise"], cwd=ROOT, check=True, capture_output=True)
        app = ViewerApp(demo_kit(), port=0, data=data, annotations_root=ROOT / "annotations")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            page.goto(app.url)
            while not app.sessions:
                time.sleep(0.05)
            session = next(iter(app.sessions.values()))
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            keys = [(s, i) for s in panel.dataset.steps for i in range(panel.dataset.count(s))][: args.samples]
            panel.show(*keys[0])  # warm-up (imports, first mesh scenes)

            def switch_times(order):
                out = []
                for s, i in order:
                    # A person clicks once the browser has drawn the last sample; without the wait the
                    # software-rendering browser competes for the same 2 cores and the figure measures it.
                    session.client.get_render(120, 160, timeout=60)
                    time.sleep(0.2)
                    out.append(panel.show(s, i))
                return out

            timings = switch_times(keys)  # Next, Next, ...: the neighbours are prefetched
            rng = __import__("random").Random(0)
            jumps = [keys[rng.randrange(len(keys))] for _ in range(len(keys))]
            jumps = [k for a, k in zip([None] + jumps, jumps) if a is None or abs(a[1] - k[1]) > 1 or a[0] != k[0]]
            jump_timings = switch_times(jumps)  # jumps: nothing prefetched
            # The same switches with the Dataset view hidden in the browser: every message is still
            # built and sent, but the software renderer no longer draws 300k points on one of the
            # two cores (a GPU browser would not use the CPU for that).
            session.view.value = "Assembly"
            wait = time.time() + 10
            while panel.root_frame.visible and time.time() < wait:
                time.sleep(0.05)
            server_next = switch_times(keys)
            server_jump = switch_times(jumps)
            # A display toggle: must not reload anything.
            t0 = time.perf_counter()
            panel.toggles["CAD models"].value = False
            panel.toggles["CAD models"].value = True
            toggle_ms = (time.perf_counter() - t0) * 1e3 / 2
            t0 = time.perf_counter()
            panel.colour_by.value = "rgb"
            recolour_ms = (time.perf_counter() - t0) * 1e3
            n_points = len(panel.shown.cloud)
            browser.close()
        app.stop()
    for label, runs in (("next", timings), ("jump", jump_timings), ("next_server_only", server_next),
                        ("jump_server_only", server_jump)):
        for key in ("total", "load", "points", "ground_truth", "images", "info"):
            median = statistics.median(t[key] for t in runs)
            fig = {"name": f"dataset_view_{label}_{key}_ms", "value": round(median, 2), "unit": "ms (median)",
                   "samples": len(runs), "resolution": "640x480"}
            if key == "total":
                fig.update(goal_ms=30, points_shown=n_points)
            print(json.dumps(fig))
    print(json.dumps({"name": "dataset_view_toggle_layer_ms", "value": round(toggle_ms, 3), "unit": "ms"}))
    print(json.dumps({"name": "dataset_view_recolour_ms", "value": round(recolour_ms, 2), "unit": "ms",
                      "points": n_points}))


if __name__ == "__main__":
    main()
