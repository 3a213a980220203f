"""Viewer benchmarks: server-side work to switch samples in the Dataset view.

Prints one JSON line per figure. Generates a 640x480 dataset with `pvra-viz synth` into a
temporary folder, opens the app in headless Chromium (a real client, so the messages really
are serialised and sent), every layer as shipped, and times DatasetPanel.show (load,
back-project, colour, send).

Two conditions:
- *drawn*: the Dataset view is shown in the browser, which draws every switch in software
  (SwiftShader, on the same 2 cores). Before each switch the script waits for the browser's
  frame, as a person clicking would; such a frame takes seconds, so this runs
  ``--drawn`` switches of each kind (default 8).
- *server only*: the view hidden in the browser: every message is still built and sent to the
  connected browser, which no longer draws the points (a GPU browser would not use the CPU for
  that). ``--samples`` switches of each kind (default 24), and as many steps of the Severity
  slider under the ``depth_noise`` corruption (issue 28: no more server time than Next).

Also measures what the browser spends on the view, as shipped ("Points shown" at its default: every
pixel of the step's target and base, and of the rest a grid of at most 120k of the image's pixels,
every 2nd row and column of these 640x480 frames) against every pixel's point (the reference:
"all", what the view showed before): one frame of the whole view (``get_render`` at 1100 x 760),
and the CPU seconds per second of every Chromium process while the tab sits idle (viser draws a
frame a second); and how much of the picture at 1100 x 760 differs between the two
(``--no-points-needed`` skips it). ``--layers``: the same frame and idle figures with each of the
view's layers switched off in turn, and with all of them off (where the browser's time goes).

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

from bench._common import (Budget, add_budget_options, chromium_cpu_s, dataset_view, emit, emit_timings,  # noqa: E402
                           run, synth_dataset)

KEYS = ("total", "load", "points", "ground_truth", "images", "info")
PAGE_W, PAGE_H = 1100, 760
CONDITIONS = ("next", "jump", "next_server_only", "jump_server_only", "severity_server_only")


def main() -> int:
    """Time the Dataset view's sample switches; print one JSON line per figure (see the docstring)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=24, help="switches of each kind, server only")
    parser.add_argument("--drawn", type=int, default=8, help="switches of each kind with the browser drawing (0: none)")
    parser.add_argument("--no-points-needed", action="store_true", help="skip the grid-against-all picture comparison")
    parser.add_argument("--frames", type=int, default=3, help="frames timed per condition for the frame cost (0: none)")
    parser.add_argument("--idle-s", type=float, default=8.0, help="seconds of idle tab measured per condition")
    parser.add_argument("--layers", action="store_true", help="also the frame and idle cost without each layer")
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
                    got["frame_ms"], got["idle_cpu"], got["frame_points"] = _frame_cost(
                        budget, args.wait_s, session, panel, args.frames, args.idle_s)
                if args.layers:
                    got["layers"] = _layer_costs(budget, args.wait_s, session, panel, args.idle_s)
                switch_all(args, budget, session, panel, runs, got)

    def report() -> None:
        for label in CONDITIONS:
            timings = runs[label]
            for key in KEYS if timings else ():
                extra = {}
                if key == "total":
                    extra = dict(goal_ms=15 if label.startswith(("next", "severity")) else 30, points_shown=got["points_shown"],
                                 thread_cpu_ms=round(float(np.median([t["thread_cpu"] for t in timings])), 2))
                emit_timings(f"dataset_view_{label}_{key}_ms", [t[key] for t in timings], resolution="640x480", **extra)
        if runs["severity_server_only"] and runs["next_server_only"]:
            # Issue 28: a step of the Severity slider costs no more server time than Next: the CPU
            # time of the switching thread (its work) and the wall time (which a background
            # load on the other core can stretch), each against Next's in the same run.
            for what, key in (("cpu", "thread_cpu"), ("wall", "total")):
                severity = float(np.median([t[key] for t in runs["severity_server_only"]]))
                next_ = float(np.median([t[key] for t in runs["next_server_only"]]))
                emit(f"dataset_view_severity_step_vs_next_{what}", severity / next_, "ratio", digits=3,
                     reference=f"Next {next_:.1f} ms ({what}, server only)", severity_ms=round(severity, 1),
                     goal="ratio <= 1.0", corruption="depth_noise")
        if "recolour_ms" in got:
            emit("dataset_view_toggle_layer_ms", got["toggle_ms"], "ms")
            emit("dataset_view_recolour_ms", got["recolour_ms"], "ms", digits=2, points=got["points_shown"])
        if got.get("frame_ms"):
            frames, idle, points = got["frame_ms"], got["idle_cpu"], got["frame_points"]
            for label, name in (("shipped", "dataset_view_frame_ms"), ("all", "dataset_view_frame_all_points_ms")):
                emit_timings(name, frames[label], view=f"{PAGE_W}x{PAGE_H}", points=points[label])
            if frames["shipped"] and frames["all"]:
                ratio = float(np.median(frames["shipped"]) / np.median(frames["all"]))
                emit("dataset_view_frame_ratio_to_all_points", ratio, "ratio")
            for label, name in (("shipped", "dataset_view_idle_chromium_cpu_s_per_s"),
                                ("all", "dataset_view_idle_all_points_chromium_cpu_s_per_s")):
                if idle[label]:
                    emit(name, float(np.median(idle[label])), "CPU s / s", points=points[label])
        for label, (frame_ms, idle_cpu) in got.get("layers", {}).items():
            emit("dataset_view_frame_ms", frame_ms, "ms", digits=0, layers=label)
            if idle_cpu is not None:
                emit("dataset_view_idle_chromium_cpu_s_per_s", idle_cpu, "CPU s / s", layers=label)
        if "grid_pixels_changed" in got:
            print(json.dumps(got["grid_pixels_changed"]), flush=True)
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
        got["grid_pixels_changed"] = _grid_pixels_changed(budget, args.wait_s, session, panel)
    if args.drawn:
        switch_times("next", keys[1: args.drawn + 1], 0.2, jump=False)
        switch_times("jump", jumps[: args.drawn], 0.2, jump=True)
    session.view.value = "Assembly"
    budget.wait_until(lambda: not panel.root_frame.visible, "the Dataset view to hide", args.wait_s)
    # The first is a jump from the last drawn one, not a Next.
    switch_times("next_server_only", keys, 0.05, jump=False, skip_first=True)
    switch_times("jump_server_only", jumps, 0.05, jump=True)
    # Severity steps under a corruption (the view still hidden): each a step of the slider, as a
    # person drags it, after the tab's loader is idle (as for Next).
    panel.corruption.value = "depth_noise"  # severity 3: a jump, not timed
    for severity in ([4, 5, 4, 3, 2, 1, 2, 3] * args.samples)[: args.samples]:
        time.sleep(0.05)
        idle_worker(forget=False)
        cpu0 = time.thread_time()
        panel.severity.value = severity
        timings = dict(panel.shown.timings_ms)
        timings["thread_cpu"] = (time.thread_time() - cpu0) * 1e3
        runs["severity_server_only"].append(timings)
    panel.corruption.value = "none (clean)"
    # A display toggle: must not reload anything.
    t0 = time.perf_counter()
    panel.toggles["CAD models"].value = False
    panel.toggles["CAD models"].value = True
    got["toggle_ms"] = (time.perf_counter() - t0) * 1e3 / 2
    t0 = time.perf_counter()
    panel.colour_by.value = "rgb"
    got["recolour_ms"] = (time.perf_counter() - t0) * 1e3
    got["points_shown"] = len(panel.shown.cloud)


def _frame_and_idle(budget: Budget, wait_s: float, session, what: str, idle_s: float) -> tuple[float, float | None]:
    """(frame ms, idle Chromium CPU s / s or None) of the view as it is now: a frame that draws the
    last change, then one timed frame of the whole view (the browser drawing and returning it),
    then ``idle_s`` seconds of the tab left alone (0: not measured)."""
    def frame() -> float:
        t = time.perf_counter()
        budget.call(f"a frame ({what})", wait_s, lambda timeout:
                    session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=timeout))
        return (time.perf_counter() - t) * 1e3

    frame()
    frame_ms = frame()
    if idle_s <= 0:
        return frame_ms, None
    c0, t0 = chromium_cpu_s(), time.perf_counter()
    time.sleep(min(idle_s, budget.left()))
    return frame_ms, (chromium_cpu_s() - c0) / (time.perf_counter() - t0)


def _frame_cost(budget: Budget, wait_s: float, session, panel, n: int, idle_s: float):
    """({condition: frame ms}, {condition: idle Chromium CPU s / s}, {condition: points}) with
    "Points shown" as shipped and at "all", alternating so that drift hits both alike."""
    default = panel.point_count.value
    times: dict[str, list[float]] = {"shipped": [], "all": []}
    idle: dict[str, list[float]] = {"shipped": [], "all": []}
    points: dict[str, int] = {}
    try:
        for _ in range(n):
            for label in ("all", "shipped"):
                panel.point_count.value = default if label == "shipped" else "all"  # redraws the points
                points[label] = len(panel.shown.cloud)
                frame_ms, idle_cpu = _frame_and_idle(budget, wait_s, session, f"points {label}", idle_s)
                times[label].append(frame_ms)
                if idle_cpu is not None:
                    idle[label].append(idle_cpu)
    finally:
        panel.point_count.value = default
    return times, idle, points


def _layer_costs(budget: Budget, wait_s: float, session, panel, idle_s: float) -> dict[str, tuple[float, float]]:
    """{"all on" | "without <layer>" | "all off": (frame ms, idle Chromium CPU s / s)}, "Points shown"
    as shipped."""
    got = {"all on": _frame_and_idle(budget, wait_s, session, "all on", idle_s)}
    try:
        for label, box in panel.toggles.items():
            box.value = False
            try:
                got[f"without {label}"] = _frame_and_idle(budget, wait_s, session, f"without {label}", idle_s)
            finally:
                box.value = True
        for box in panel.toggles.values():
            box.value = False
        got["all off"] = _frame_and_idle(budget, wait_s, session, "all off", idle_s)
    finally:
        for box in panel.toggles.values():
            box.value = True
    return got


def _grid_pixels_changed(budget: Budget, wait_s: float, session, panel) -> dict:
    """Pixels of the browser's own 1100 x 760 view (camera at the sample's) that differ between
    "Points shown" as shipped (a pixel grid, its points drawn larger) and every pixel's point."""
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

    default = panel.point_count.value
    shipped, shipped_points = frame(), len(panel.shown.cloud)
    panel.point_count.value = "all"
    try:
        every, every_points = frame(), len(panel.shown.cloud)
    finally:
        panel.point_count.value = default
    changed = np.abs(shipped - every).sum(2) > 30
    scene = every.sum(2) > 0
    return {"name": "dataset_view_grid_pixels_changed", "value": round(float(changed[scene].mean()), 4),
            "unit": "fraction of drawn pixels", "points": shipped_points, "points_all": every_points,
            "view": f"{PAGE_W}x{PAGE_H}", "image": f"{panel.shown.sample.width}x{panel.shown.sample.height}"}


if __name__ == "__main__":
    sys.exit(main())
