"""What a software-rendered tab costs the machine: opening the app's page, sitting idle, and one
frame, as shipped (default lights, no shadows, no environment map, an ambient light) against
viser's default environment map (the reference: the app's calls that replace it patched out).

Prints one JSON line per figure. Opens ``python app.py``'s first view (Assembly, the demo kit) in
headless Chromium (SwiftShader: WebGL on the same 2 cores, as in the browser tests and on a
machine without a GPU) at 1100 x 760, ``--rounds`` times per condition, alternating:
- ``page_open_chromium_cpu_s``: CPU seconds of every Chromium process from opening the page
  until ``--open-s`` seconds later (the page, its shaders, the scene, the environment map's
  prefiltering when there is one);
- ``page_idle_chromium_cpu_s_per_s``: the same per second over the next ``--idle-s`` seconds, no
  input (viser draws a frame a second, and after every change);
- ``page_frame_ms``: one frame of the whole view (``get_render`` at 1100 x 760), median of 3.

    .venv/bin/python bench/bench_page.py [--rounds 2] [--open-s 20] [--idle-s 10] [--budget-s 300]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import (Budget, add_budget_options, chromium, chromium_cpu_s, emit, open_page, run,  # noqa: E402
                           viser_to_stderr)

PAGE_W, PAGE_H = 1100, 760
CONDITIONS = ("shipped", "environment_map")


@contextmanager
def viser_default_environment():
    """Tabs opened inside keep viser's default environment map: the app's replacement is skipped."""
    from viser._scene_api import SceneApi

    saved = SceneApi.configure_environment_map, SceneApi.add_light_ambient
    SceneApi.configure_environment_map = lambda self, *a, **k: None
    SceneApi.add_light_ambient = lambda self, *a, **k: None
    try:
        yield
    finally:
        SceneApi.configure_environment_map, SceneApi.add_light_ambient = saved


def main() -> int:
    """Time a tab's page, idle and frame costs, as shipped and with viser's environment map."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2, help="pages opened per condition (alternating)")
    parser.add_argument("--open-s", type=float, default=20.0, help="seconds counted from opening the page")
    parser.add_argument("--idle-s", type=float, default=10.0, help="seconds of idle counted after that")
    add_budget_options(parser)
    args = parser.parse_args()
    budget = Budget(args.budget_s)
    got: dict[str, dict[str, list[float]]] = {c: {"open": [], "idle": [], "frame": []} for c in CONDITIONS}

    def one(browser, app, condition: str) -> None:
        c0 = chromium_cpu_s()
        t0 = time.perf_counter()
        with viser_default_environment() if condition == "environment_map" else nullcontext():
            page, session = open_page(browser, app, budget, args.wait_s, PAGE_W, PAGE_H)
            time.sleep(max(0.0, args.open_s - (time.perf_counter() - t0)))
        got[condition]["open"].append(chromium_cpu_s() - c0)
        c1 = chromium_cpu_s()
        time.sleep(args.idle_s)
        got[condition]["idle"].append((chromium_cpu_s() - c1) / args.idle_s)
        frames = []
        for _ in range(3):
            t = time.perf_counter()
            budget.call(f"a frame ({condition})", args.wait_s, lambda timeout:
                        session.client.get_render(PAGE_H, PAGE_W, transport_format="png", timeout=timeout))
            frames.append((time.perf_counter() - t) * 1e3)
        got[condition]["frame"].append(sorted(frames)[1])
        page.context.close()

    def measure() -> None:
        from pvra_viz.kits.demo import demo_kit
        from pvra_viz.viewer.app import ViewerApp

        with viser_to_stderr():
            app = ViewerApp(demo_kit(), port=0, annotations_root=ROOT / "annotations")
        try:
            with chromium() as browser:
                for _ in range(args.rounds):
                    for condition in CONDITIONS:
                        one(browser, app, condition)
        finally:
            with viser_to_stderr():
                app.stop()

    def report() -> None:
        import numpy as np

        for key, name, unit in (("open", "page_open_chromium_cpu_s", "CPU s"),
                                ("idle", "page_idle_chromium_cpu_s_per_s", "CPU s / s"),
                                ("frame", "page_frame_ms", "ms")):
            ours, ref = got["shipped"][key], got["environment_map"][key]
            if not ours:
                continue
            extra = {"view": f"{PAGE_W}x{PAGE_H}", "rounds": len(ours)}
            if ref:
                extra.update(reference="viser's default environment map", reference_value=round(float(np.median(ref)), 3),
                             ratio=round(float(np.median(ours) / np.median(ref)), 3))
            emit(name, float(np.median(ours)), unit, **extra)
        emit("bench_page_wall_s", budget.elapsed(), "s", digits=1, load_average_1min=os.getloadavg()[0])

    return run("bench_page", budget, measure, report)


if __name__ == "__main__":
    raise SystemExit(main())
