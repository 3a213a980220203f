"""Viewer benchmarks: server-side work to switch samples in the Dataset view.

Prints one JSON line per figure. Generates a 640x480 dataset with `pvra-viz synth` into a
temporary folder, opens the app in headless Chromium (a real client, so the messages really
are serialised and sent), every layer as shipped, and times DatasetPanel.show (load,
back-project, colour, send).

Two conditions:
- *drawn*: the Dataset view is shown in the browser, which draws every switch in software
  (SwiftShader, on the same 2 cores). Before each switch the script waits for the browser's
  frame, as a person clicking would; such a frame of 300k points takes seconds, so this runs
  ``--drawn`` switches of each kind (default 8).
- *server only*: the view hidden in the browser: every message is still built and sent to the
  connected browser, which no longer draws 300k points (a GPU browser would not use the CPU for
  that). ``--samples`` switches of each kind (default 24).

Also measures how much of the picture changes at 1100 x 760 when only every second point is
sent: the number of points the browser needs at that size.

    .venv/bin/python bench/bench_viewer.py [--samples 24] [--drawn 8]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KEYS = ("total", "load", "points", "ground_truth", "images", "info")
PAGE_W, PAGE_H = 1100, 760


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=24, help="switches of each kind, server only")
    parser.add_argument("--drawn", type=int, default=8, help="switches of each kind with the browser drawing (0: none)")
    parser.add_argument("--no-points-needed", action="store_true", help="skip the half-points picture comparison")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.browser.conftest import CHROMIUM_ARGS

    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bench640"
        subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                        "--views-per-step", str(max(2, args.samples // 4)), "--width", "640", "--height", "480",
                        "--seed", "1", "--noise", "--quiet"], cwd=ROOT, check=True, capture_output=True)
        app = ViewerApp(demo_kit(), port=0, data=data, annotations_root=ROOT / "annotations")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": PAGE_W, "height": PAGE_H})
            page.goto(f"{app.url}/?fixedDpr=1")
            while not app.sessions:
                time.sleep(0.05)
            session = next(iter(app.sessions.values()))
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            while panel.shown.sample is None:
                time.sleep(0.05)
            keys = [(s, i) for s in panel.dataset.steps for i in range(panel.dataset.count(s))][: args.samples]
            rng = random.Random(0)
            jumps = [keys[rng.randrange(len(keys))] for _ in range(3 * len(keys))]
            jumps = [k for a, k in zip([None] + jumps, jumps) if a is None or abs(a[1] - k[1]) > 1 or a[0] != k[0]]
            jumps = jumps[: len(keys)]

            def idle_worker(forget: bool) -> None:
                """Wait until the tab's loader has finished its background work (a person clicks
                after a moment); for a jump, then forget every loaded sample."""
                pf = panel.prefetcher
                deadline = time.time() + 30
                while time.time() < deadline:
                    with pf._lock:
                        busy = [f for f in pf._futures.values() if not f.done()]
                    if not busy:
                        break
                    time.sleep(0.01)
                if forget:
                    with pf._lock:
                        pf._futures.clear()

            stalled: list = []

            def switch_times(order, settle_s: float, jump: bool):
                out = []
                for s, i in order:
                    # A person clicks once the browser has drawn the last sample; without the wait the
                    # software-rendering browser competes for the same 2 cores and the figure measures it.
                    try:
                        session.client.get_render(120, 160, timeout=120)
                    except TimeoutError:  # a machine so busy that no frame came: switch anyway, say so
                        stalled.append((s, i))
                    time.sleep(settle_s)
                    idle_worker(forget=jump)
                    cpu0 = time.thread_time()
                    timings = dict(panel.show(s, i))
                    # CPU time of the switching thread: what the switch costs, without the waits for
                    # a core that a busy machine adds to the wall time (the RGB decode thread excluded).
                    timings["thread_cpu"] = (time.thread_time() - cpu0) * 1e3
                    out.append(timings)
                return out

            panel.show(*keys[0])  # warm-up (imports, first mesh scenes)
            points_needed = None if args.no_points_needed else _points_needed(session, panel)
            drawn_next = switch_times(keys[1: args.drawn + 1], 0.2, jump=False) if args.drawn else []
            drawn_jump = switch_times(jumps[: args.drawn], 0.2, jump=True) if args.drawn else []
            session.view.value = "Assembly"
            wait = time.time() + 10
            while panel.root_frame.visible and time.time() < wait:
                time.sleep(0.05)
            server_next = switch_times(keys, 0.05, jump=False)[1:]  # the first is a jump from the last one
            server_jump = switch_times(jumps, 0.05, jump=True)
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
    for label, runs in (("next", drawn_next), ("jump", drawn_jump), ("next_server_only", server_next),
                        ("jump_server_only", server_jump)):
        goal = 15 if label.startswith("next") else 30
        for key in KEYS if runs else ():
            median = statistics.median(t[key] for t in runs)
            fig = {"name": f"dataset_view_{label}_{key}_ms", "value": round(median, 2), "unit": "ms (median)",
                   "samples": len(runs), "resolution": "640x480"}
            if key == "total":
                fig.update(goal_ms=goal, points_shown=n_points, p90_ms=round(float(np.percentile([t[key] for t in runs], 90)), 2),
                           thread_cpu_ms=round(statistics.median(t["thread_cpu"] for t in runs), 2))
            print(json.dumps(fig), flush=True)
    print(json.dumps({"name": "dataset_view_toggle_layer_ms", "value": round(toggle_ms, 3), "unit": "ms"}))
    print(json.dumps({"name": "dataset_view_recolour_ms", "value": round(recolour_ms, 2), "unit": "ms",
                      "points": n_points}))
    if points_needed is not None:
        print(json.dumps(points_needed))
    print(json.dumps({"name": "bench_viewer_wall_s", "value": round(time.perf_counter() - started, 1), "unit": "s",
                      "switches": len(drawn_next) + len(drawn_jump) + len(server_next) + len(server_jump),
                      "load_average_1min": os.getloadavg()[0], "frames_timed_out": len(stalled)}))


def _points_needed(session, panel) -> dict:
    """Pixels of the browser's own 1100 x 760 view (camera at the sample's) that change when only
    every second point (a checkerboard of pixels) is sent, the point size unchanged."""
    cam = session.client.camera

    def frame():
        """A frame once the picture has settled: nodes fade in, and a busy machine stretches that."""
        kw = dict(wxyz=np.asarray(cam.wxyz), position=np.asarray(cam.position), fov=float(cam.fov))
        last = None
        for _ in range(8):
            img = session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=120, **kw)[..., :3].astype(int)
            if last is not None and (np.abs(img - last).sum(2) > 30).mean() < 0.002:
                return img
            last = img
            time.sleep(0.3)
        return last

    cloud = panel.shown.cloud
    full = frame()
    v, u = np.divmod(cloud.pixel, panel.shown.sample.width)
    half = (u + v) % 2 == 0
    colours = panel._colours(panel.colour_by.value)
    panel.layers.set_cloud(cloud.xyz[half], colours[half], panel.point_size_mm.value / 1000)
    halved = frame()
    panel.layers.set_cloud(cloud.xyz, colours, panel.point_size_mm.value / 1000)
    changed = np.abs(full - halved).sum(2) > 30
    scene = full.sum(2) > 0
    return {"name": "dataset_view_half_points_pixels_changed", "value": round(float(changed[scene].mean()), 4),
            "unit": "fraction of drawn pixels", "points": int(len(cloud)), "points_half": int(half.sum()),
            "view": f"{PAGE_W}x{PAGE_H}", "image": f"{panel.shown.sample.width}x{panel.shown.sample.height}"}


if __name__ == "__main__":
    main()
