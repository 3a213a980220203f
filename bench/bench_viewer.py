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

Also measures what one frame of the whole view costs the browser (``get_render`` at 1100 x 760),
as shipped (default lights, no shadows) against the same view with viser's shadows on (the
reference: viser's default), and how much of the picture changes at 1100 x 760 when only every second point is
sent: the number of points the browser needs at that size.

A frame (or the page) that does not come within ``--wait-s`` seconds, or a run longer than
``--budget-s``, stops the bench: it prints the figures measured so far, then a line
``{"stopped": "<why>", ...}``, and exits with status 3 (bench/_common.py).

    .venv/bin/python bench/bench_viewer.py [--samples 24] [--drawn 8] [--budget-s 300] [--wait-s 60]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import (Budget, add_budget_options, dataset_view, emit, emit_timings, run,  # noqa: E402
                           synth_dataset)

KEYS = ("total", "load", "points", "ground_truth", "images", "info")
PAGE_W, PAGE_H = 1100, 760
CONDITIONS = ("next", "jump", "next_server_only", "jump_server_only")


def main() -> int:
    """Time the Dataset view's sample switches; print one JSON line per figure (see the docstring)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=24, help="switches of each kind, server only")
    parser.add_argument("--drawn", type=int, default=8, help="switches of each kind with the browser drawing (0: none)")
    parser.add_argument("--no-points-needed", action="store_true", help="skip the half-points picture comparison")
    parser.add_argument("--frames", type=int, default=3, help="frames timed per lighting for the frame cost (0: none)")
    add_budget_options(parser)
    args = parser.parse_args()
    budget = Budget(args.budget_s)
    # Filled as they are measured, so that a bench that stops early still prints them.
    runs: dict[str, list[dict]] = {label: [] for label in CONDITIONS}
    got: dict = {}

    def measure() -> None:
        with tempfile.TemporaryDirectory() as tmp:
            data = synth_dataset(Path(tmp) / "bench640", max(2, args.samples // 4), budget)
            with dataset_view(data, budget, args.wait_s, PAGE_W, PAGE_H) as (app, session, panel):
                if args.frames:
                    got["frame_ms"] = _frame_cost(budget, args.wait_s, session, args.frames)
                switch_all(args, budget, session, panel, runs, got)

    def report() -> None:
        for label in CONDITIONS:
            timings = runs[label]
            for key in KEYS if timings else ():
                extra = {}
                if key == "total":
                    extra = dict(goal_ms=15 if label.startswith("next") else 30, points_shown=got["points_shown"],
                                 thread_cpu_ms=round(float(np.median([t["thread_cpu"] for t in timings])), 2))
                emit_timings(f"dataset_view_{label}_{key}_ms", [t[key] for t in timings], resolution="640x480", **extra)
        if "recolour_ms" in got:
            emit("dataset_view_toggle_layer_ms", got["toggle_ms"], "ms")
            emit("dataset_view_recolour_ms", got["recolour_ms"], "ms", digits=2, points=got["points_shown"])
        if "frame_ms" in got:
            shipped, shadows = got["frame_ms"]["shipped"], got["frame_ms"]["shadows"]
            emit_timings("dataset_view_frame_ms", shipped, view=f"{PAGE_W}x{PAGE_H}", lights="default, no shadows")
            emit_timings("dataset_view_frame_with_shadows_ms", shadows, view=f"{PAGE_W}x{PAGE_H}", lights="viser's default")
            print(json.dumps({"name": "dataset_view_frame_ratio_to_shadows", "unit": "ratio",
                              "value": round(float(np.median(shipped) / np.median(shadows)), 3)}), flush=True)
        if "points_needed" in got:
            print(json.dumps(got["points_needed"]), flush=True)
        emit("bench_viewer_wall_s", budget.elapsed(), "s", digits=1,
             switches=sum(len(r) for r in runs.values()), load_average_1min=os.getloadavg()[0])

    return run("bench_viewer", budget, measure, report)


def switch_all(args, budget: Budget, session, panel, runs: dict, got: dict) -> None:
    """The four conditions' switches, a layer toggle and a recolour, into ``runs`` and ``got``."""
    keys = [(s, i) for s in panel.dataset.steps for i in range(panel.dataset.count(s))][: args.samples]
    rng = random.Random(0)
    jumps = [keys[rng.randrange(len(keys))] for _ in range(3 * len(keys))]
    jumps = [k for a, k in zip([None] + jumps, jumps) if a is None or abs(a[1] - k[1]) > 1 or a[0] != k[0]]
    jumps = jumps[: len(keys)]

    def idle_worker(forget: bool) -> None:
        """Wait until the tab's loader has finished its background work (a person clicks
        after a moment); for a jump, then forget every loaded sample."""
        pf = panel.prefetcher

        def idle() -> bool:
            with pf._lock:
                return all(f.done() for f in pf._futures.values())

        budget.wait_until(idle, "the tab's sample loader to finish its background work", args.wait_s, poll_s=0.01)
        if forget:
            with pf._lock:
                pf._futures.clear()

    def switch_times(label: str, order, settle_s: float, jump: bool, skip_first: bool = False) -> None:
        for n, (s, i) in enumerate(order):
            # A person clicks once the browser has drawn the last sample; without the wait the
            # software-rendering browser competes for the same 2 cores and the figure measures it.
            budget.call(f"a frame from the browser before switch {n + 1} ({label})", args.wait_s,
                        lambda timeout: session.client.get_render(120, 160, timeout=timeout))
            time.sleep(settle_s)
            idle_worker(forget=jump)
            cpu0 = time.thread_time()
            timings = dict(panel.show(s, i))
            # CPU time of the switching thread: what the switch costs, without the waits for
            # a core that a busy machine adds to the wall time (the RGB decode thread excluded).
            timings["thread_cpu"] = (time.thread_time() - cpu0) * 1e3
            if not (skip_first and n == 0):
                runs[label].append(timings)

    panel.show(*keys[0])  # warm-up (imports, first mesh scenes)
    got["points_shown"] = len(panel.shown.cloud)
    if not args.no_points_needed:
        got["points_needed"] = _points_needed(budget, args.wait_s, session, panel)
    if args.drawn:
        switch_times("next", keys[1: args.drawn + 1], 0.2, jump=False)
        switch_times("jump", jumps[: args.drawn], 0.2, jump=True)
    session.view.value = "Assembly"
    budget.wait_until(lambda: not panel.root_frame.visible, "the Dataset view to hide", args.wait_s)
    # The first is a jump from the last drawn one, not a Next.
    switch_times("next_server_only", keys, 0.05, jump=False, skip_first=True)
    switch_times("jump_server_only", jumps, 0.05, jump=True)
    # A display toggle: must not reload anything.
    t0 = time.perf_counter()
    panel.toggles["CAD models"].value = False
    panel.toggles["CAD models"].value = True
    got["toggle_ms"] = (time.perf_counter() - t0) * 1e3 / 2
    t0 = time.perf_counter()
    panel.colour_by.value = "rgb"
    got["recolour_ms"] = (time.perf_counter() - t0) * 1e3
    got["points_shown"] = len(panel.shown.cloud)


def _frame_cost(budget: Budget, wait_s: float, session, n: int) -> dict[str, list[float]]:
    """Milliseconds for the browser to draw and return one frame of the whole view, with the lights
    as shipped and with viser's default shadows (alternating, so drift hits both alike)."""
    scene = session.client.scene
    times: dict[str, list[float]] = {"shipped": [], "shadows": []}

    def one(label: str) -> None:
        scene.configure_default_lights(enabled=True, cast_shadow=label == "shadows")
        budget.call("a frame to settle the lights", wait_s, lambda timeout:
                    session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=timeout))
        t = time.perf_counter()
        budget.call(f"a frame ({label})", wait_s, lambda timeout:
                    session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=timeout))
        times[label].append((time.perf_counter() - t) * 1e3)

    for _ in range(n):
        one("shadows")
        one("shipped")
    return times


def _points_needed(budget: Budget, wait_s: float, session, panel) -> dict:
    """Pixels of the browser's own 1100 x 760 view (camera at the sample's) that change when only
    every second point (a checkerboard of pixels) is sent, the point size unchanged."""
    cam = session.client.camera

    def frame():
        """A frame once the picture has settled: nodes fade in, and a busy machine stretches that."""
        kw = dict(wxyz=np.asarray(cam.wxyz), position=np.asarray(cam.position), fov=float(cam.fov))
        last = None
        for _ in range(8):
            img = budget.call("a frame of the whole view from the browser", wait_s, lambda timeout:
                              session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=timeout, **kw))
            img = img[..., :3].astype(int)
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
    sys.exit(main())
