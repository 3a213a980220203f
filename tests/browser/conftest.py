"""Real-browser harness: the app on a free port, opened in headless Chromium (Debian's), and
helpers to read what the browser draws.

Fixtures:
- ``browser``: one Chromium per test session (playwright, system executable).
- ``app_factory(kit=None, data=None, annotations_root=tmp)``: a running ViewerApp on a free
  port, stopped after the test.
- ``open_page(app, width=1100, height=760)``: a page on the app, returned once its
  ClientSession exists, as ``(page, session)``.
Helpers (import from ``tests.browser.helpers``): ``render``, ``look_at``, ``project``, ``hue_mask``.

In CI (CI set in the environment) a missing Chromium fails the run; locally it skips.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

# The benches launch Chromium the same way: one list of flags, beside their set-up (a light module).
from bench._common import CHROMIUM_ARGS, chromium_path

# A browser test takes 1-3 minutes on a loaded 2-core machine; past this it is stuck (a deadlock
# once froze one for 17 minutes), and pytest-timeout prints every thread's stack and ends the run.
BROWSER_TEST_TIMEOUT_S = 600


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "tests/browser" in str(item.fspath).replace(os.sep, "/"):
            item.add_marker(pytest.mark.browser)
            if item.get_closest_marker("timeout") is None:
                item.add_marker(pytest.mark.timeout(BROWSER_TEST_TIMEOUT_S))


@pytest.fixture(scope="session")
def browser():
    path = chromium_path()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if path is None or sync_playwright is None:
        reason = "Chromium (/usr/bin/chromium) or the playwright package is missing; run `make test` to install them"
        if os.environ.get("CI"):
            pytest.fail(f"browser tests must run in CI: {reason}")
        pytest.skip(reason)
    with sync_playwright() as p:
        # Without WebGL's multisampling: the software renderer spent most of the suite's CPU on
        # drawing every frame four times over (the predictions tests: its process used 84 of 87 s,
        # 52 without). The tests judge colours, shapes and positions, which do not depend on it.
        b = p.chromium.launch(executable_path=path, args=[*CHROMIUM_ARGS, "--webgl-antialiasing-mode=none"])
        yield b
        b.close()


@pytest.fixture
def app_factory(tmp_path, tmp_path_factory):
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp

    apps = []

    def make(kit=None, data=None, annotations_root: Path | None = None, **options):
        kit = load_kit(kit) if kit is None or isinstance(kit, (str, Path)) else kit
        # The tests' evaluation folders live under pytest's temporary root: the app may write there.
        options.setdefault("evaluations_root", tmp_path_factory.getbasetemp())
        app = ViewerApp(kit, host=options.pop("host", "127.0.0.1"), port=0, data=data,
                        annotations_root=annotations_root or (tmp_path / "annotations"), **options)
        apps.append(app)
        return app

    yield make
    for app in apps:
        app.stop()


@pytest.fixture
def open_page(browser):
    contexts = []

    def open_(app, width: int = 1100, height: int = 760):
        context = browser.new_context(viewport={"width": width, "height": height})
        contexts.append(context)
        page = context.new_page()
        before = set(app.sessions)
        page.goto(f"{app.url}/?fixedDpr=1")
        deadline = time.time() + 30
        while time.time() < deadline:
            new = set(app.sessions) - before
            if new:
                return page, app.sessions[new.pop()]
            time.sleep(0.05)
        raise TimeoutError(f"no client session appeared for {app.url} within 30 s")

    yield open_
    for context in contexts:
        context.close()


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """The demo kit at 320x240, 3 views per step (seed 3), generated once for the browser tests."""
    out = tmp_path_factory.mktemp("data") / "demo_small"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(out),
                    "--views-per-step", "3", "--width", "320", "--height", "240", "--seed", "3"],
                   cwd=Path(__file__).resolve().parents[2], check=True, capture_output=True, timeout=300)
    return out
