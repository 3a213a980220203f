"""Shared by the bench scripts: one JSON line per figure, median timings, the time budget of a bench
that waits on a browser, and the set-ups the scripts share (headless Chromium on the app, a
generated 640x480 dataset, a viser server with no browser for one panel).

A bench that waits on a browser finishes within its budget or stops early: every wait on the
browser has its own timeout (``--wait-s``) and all of them together the script's ``--budget-s``.
A wait that times out raises ``Stopped``; ``run`` then prints the figures measured so far, one JSON
line ``{"stopped": "<why>", ...}``, and the script exits with ``STOPPED_EXIT`` (a stop is not a
success: its figures are partial).
"""

from __future__ import annotations

import concurrent.futures
import glob
import json
import os
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager, redirect_stdout
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from pvra_viz.allocator import keep_freed_memory  # noqa: E402

# The benches measure what `pvra-viz` and `python app.py` get: malloc keeping freed image memory.
keep_freed_memory()

# The exit status of a bench that stopped early (1 stays a crash with a traceback).
STOPPED_EXIT = 3
DEFAULT_BUDGET_S = 300.0  # bench_viewer, the longest, took 180-220 s on a quiet 2-core machine
# A frame of 300k points drawn in software took 23 s at load 8 on 2 cores, seconds on a quiet machine.
DEFAULT_WAIT_S = 60.0

# One list for the browser tests (tests/browser/conftest.py) and the benches.
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]


def emit(name: str, value: float, unit: str, digits: int = 3, **extra) -> None:
    """Print one figure as a JSON line (name, value, unit, and e.g. reference, ratio = ours / reference)."""
    print(json.dumps({"name": name, "value": round(value, digits), "unit": unit, **extra}), flush=True)


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of fn() in ms, after warm-up calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000.0)
    return float(np.median(times))


def emit_timings(name: str, values_ms, **extra) -> None:
    """Print the median of a list of timings (ms) with its p90 and count; nothing for an empty list
    (a bench that stopped before measuring it)."""
    if len(values_ms):
        emit(name, float(np.median(values_ms)), "ms (median)", digits=2,
             p90_ms=round(float(np.percentile(values_ms, 90)), 2), samples=len(values_ms), **extra)


# ---- the time budget ---------------------------------------------------------------------------


class Stopped(Exception):
    """A wait timed out or the budget ran out; the message says what was awaited."""


class Budget:
    """The overall time a bench may take, and waits bounded by both their own timeout and it."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.started = time.monotonic()

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def left(self) -> float:
        return self.seconds - self.elapsed()

    def allow(self, what: str, timeout_s: float) -> float:
        """Seconds a wait for ``what`` may take: its own timeout or what is left of the budget,
        whichever is less. Stopped when nothing is left."""
        left = self.left()
        if left <= 0:
            raise Stopped(f"the {self.seconds:g} s budget ran out before waiting for {what}")
        return min(timeout_s, left)

    def _timed_out(self, what: str, allowed: float, timeout_s: float) -> Stopped:
        if allowed < timeout_s:  # cut short by the budget, not by the wait's own timeout
            return Stopped(f"the {self.seconds:g} s budget ran out waiting for {what}")
        return Stopped(f"timed out after {timeout_s:g} s waiting for {what}")

    def wait_until(self, predicate, what: str, timeout_s: float, poll_s: float = 0.05):
        """predicate()'s first true value, polled every ``poll_s``; Stopped if none comes in time."""
        allowed = self.allow(what, timeout_s)
        deadline = time.monotonic() + allowed
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() >= deadline:
                raise self._timed_out(what, allowed, timeout_s)
            time.sleep(poll_s)

    def call(self, what: str, timeout_s: float, fn):
        """fn(timeout) for a blocking call that takes a timeout in seconds and raises TimeoutError
        when it runs out (viser's get_render, a future's result); Stopped then."""
        allowed = self.allow(what, timeout_s)
        try:
            return fn(allowed)
        except (TimeoutError, concurrent.futures.TimeoutError):  # one class from Python 3.11 on
            raise self._timed_out(what, allowed, timeout_s) from None


def add_budget_options(parser, budget_s: float = DEFAULT_BUDGET_S, wait_s: float = DEFAULT_WAIT_S) -> None:
    """``--budget-s`` and ``--wait-s`` for a bench that waits on a browser."""
    parser.add_argument("--budget-s", type=float, default=budget_s,
                        help=f"stop after this long, printing what was measured (default {budget_s:g})")
    parser.add_argument("--wait-s", type=float, default=wait_s,
                        help=f"stop when one thing awaited from the browser takes longer (default {wait_s:g})")


def run(bench: str, budget: Budget, measure, report) -> int:
    """measure() fills what report() prints. When measure stops (Stopped), report what it measured,
    then one JSON line saying why. Returns the exit status: 0, or STOPPED_EXIT after a stop."""
    try:
        measure()
        why = None
    except Stopped as stop:  # the with-blocks inside measure have closed the browser and the app
        why = str(stop)
    report()
    if why is None:
        return 0
    print(json.dumps({"stopped": why, "bench": bench, "after_s": round(budget.elapsed(), 1),
                      "budget_s": budget.seconds, "load_average_1min": round(os.getloadavg()[0], 2)}), flush=True)
    return STOPPED_EXIT


# ---- set-ups -----------------------------------------------------------------------------------


def chromium_path() -> str | None:
    """Debian's Chromium (the tests and benches download no browser)."""
    return shutil.which("chromium") or (os.path.exists("/usr/bin/chromium") and "/usr/bin/chromium") or None


def chromium_cpu_s() -> float:
    """CPU seconds (user + system) of every running Chromium process."""
    total = 0
    for proc in glob.glob("/proc/[0-9]*"):
        try:
            with open(f"{proc}/cmdline", "rb") as f:
                if b"chromium" not in f.read():
                    continue
            with open(f"{proc}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except (OSError, IndexError, ValueError):  # a process that ended meanwhile
            continue
    return total / os.sysconf("SC_CLK_TCK")


@contextmanager
def chromium():
    """Headless Chromium through playwright, closed afterwards."""
    from playwright.sync_api import sync_playwright

    path = chromium_path()
    if path is None:
        raise SystemExit("no chromium on PATH: `make system` installs it")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def page_call(budget: Budget, what: str, timeout_s: float, action):
    """action(timeout_ms) for a playwright call that takes a timeout; a timeout there stops the bench."""
    from playwright.sync_api import TimeoutError as PageTimeout

    def call(timeout: float):
        try:
            return action(timeout * 1000)
        except PageTimeout:  # playwright's own class, not the built-in one Budget.call catches
            raise TimeoutError from None

    return budget.call(what, timeout_s, call)


def open_page(browser, app, budget: Budget, wait_s: float, width: int = 1100, height: int = 760):
    """A page on the app, returned once its client session exists, as (page, session)."""
    page = browser.new_page(viewport={"width": width, "height": height})
    before = set(app.sessions)
    page_call(budget, "the app's page to load", wait_s, lambda ms: page.goto(f"{app.url}/?fixedDpr=1", timeout=ms))
    new = budget.wait_until(lambda: set(app.sessions) - before, "the page's client session", wait_s)
    return page, app.sessions[new.pop()]


def synth_dataset(out: Path, views_per_step: int, budget: Budget) -> Path:
    """The demo kit's noisy 640x480 samples (seed 1), generated with `pvra-viz synth` into ``out``."""

    def synth(timeout_s: float) -> None:
        try:
            subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(out),
                            "--views-per-step", str(views_per_step), "--width", "640", "--height", "480",
                            "--seed", "1", "--noise", "--quiet"], cwd=ROOT, check=True, capture_output=True,
                           timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise TimeoutError from None
        except subprocess.CalledProcessError as failed:  # its output was captured: show why
            sys.stderr.write(failed.stderr.decode(errors="replace"))
            raise

    # Real work, not a wait on the browser: only the budget bounds it.
    budget.call("`pvra-viz synth` to generate the dataset", budget.seconds, synth)
    return out


def viser_to_stderr():
    """viser prints its banner and "Server stopped" on stdout whatever ``verbose`` says: sent to
    stderr while a server starts or stops, stdout holds only the figures' JSON lines."""
    return redirect_stdout(sys.stderr)


@contextmanager
def dataset_view(data: Path, budget: Budget, wait_s: float, width: int = 1100, height: int = 760):
    """The app on ``data`` (the demo kit) open in headless Chromium, the Dataset view shown and its
    first sample drawn; yields (app, session, panel). A real client, so every message is serialised
    and sent."""
    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.viewer.app import ViewerApp

    with viser_to_stderr():
        app = ViewerApp(demo_kit(), port=0, data=data, annotations_root=ROOT / "annotations")
    try:
        with chromium() as browser:
            _, session = open_page(browser, app, budget, wait_s, width, height)
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            budget.wait_until(lambda: panel.shown.sample is not None, "the Dataset view's first sample", wait_s)
            yield app, session, panel
    finally:
        with viser_to_stderr():
            app.stop()


class PanelSession:
    """Enough of a ClientSession for panels on a viser server with no browser (so a figure has no
    websocket send in it)."""

    def __init__(self, server, view: str) -> None:
        self.client = server
        self.app = type("App", (), {"evaluation_dir": None})()
        self.panels = {}
        self.on_disconnect = []
        self.view = type("View", (), {"value": view})()

    def notify(self, *a, **k) -> None:
        pass


@contextmanager
def panel_session(view: str):
    """A PanelSession on a viser server of its own (no browser), the server stopped afterwards."""
    import viser

    with viser_to_stderr():
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield PanelSession(server, view)
    finally:
        with viser_to_stderr():
            server.stop()
