"""The Dataset view under concurrent clicks: a tab never freezes (a lock held while waiting on
work that needs it), whatever order background work finishes in.

The panel runs in a real ClientSession (a websocket client that speaks viser's protocol, see
headless_tab.py); buttons are pressed by setting their value, as viser does for a click.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import traceback
from pathlib import Path

import pytest

from pvra_viz.kits.catalog import load_kit
from pvra_viz.viewer.app import ViewerApp
from tests.viewer.headless_tab import headless_tab

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 120  # generous for a loaded 2-core machine; a freeze never ends, so any bound tells


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "demo_tiny"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(out),
                    "--views-per-step", "3", "--width", "96", "--height", "72", "--seed", "3", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    return out


def all_stacks() -> str:
    frames = sys._current_frames()
    return "\n".join(f"--- {t.name}\n" + "".join(traceback.format_stack(frames[t.ident]))
                     for t in threading.enumerate() if t.ident in frames)


def in_thread(fn, name: str) -> threading.Thread:
    thread = threading.Thread(target=fn, name=name, daemon=True)
    thread.start()
    return thread


def test_next_right_after_go_to_id_does_not_freeze_the_tab(tiny_dataset):
    """The reproduced freeze: Go to id computes the jumped-to sample's reprojection figures in the
    background (slowed down here on purpose); Next, pressed before they are done, waits for its
    prefetched sample, queued behind those figures. The figures' arrival must not need anything
    Next holds."""
    app = ViewerApp(load_kit("demo"), port=0, data=str(tiny_dataset))
    figures_started, release_figures = threading.Event(), threading.Event()
    real_summary = app.reprojection_summary
    slowed: set[str] = set()  # sample ids whose figures take long

    def slow_summary(sample):
        if sample.id in slowed:
            figures_started.set()
            release_figures.wait(WAIT_S)
        return real_summary(sample)

    app.reprojection_summary = slow_summary  # the panel's prefetcher is made with the tab, after this
    try:
        with headless_tab(app) as session:
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            assert panel.dataset is not None and panel.shown.sample is not None
            # Not a neighbour of the first sample shown: the jump loads it afresh.
            jumped_id, next_id = panel.dataset.global_id(2, 0), panel.dataset.global_id(2, 1)
            slowed.add(jumped_id)

            next_waits = threading.Event()
            real_get = panel.prefetcher.get

            def get(dataset, step, index, n_points):
                if (step, index) == (2, 1):
                    next_waits.set()  # Next is about to wait for its prefetched sample
                return real_get(dataset, step, index, n_points)

            panel.prefetcher.get = get

            def go_to_id() -> None:
                panel.global_id.value = jumped_id
                panel.go_button.value = True  # a click

            jump = in_thread(go_to_id, "test-go-to-id")
            jump.join(WAIT_S)
            assert not jump.is_alive(), "Go to id did not return:\n" + all_stacks()
            assert figures_started.wait(WAIT_S)
            assert panel.shown.sample.id == jumped_id
            assert "computing..." in panel.sample_info.content  # its figures are still on their way

            press_next = in_thread(lambda: setattr(panel.next_button, "value", True), "test-next")
            assert next_waits.wait(WAIT_S), "Next never asked for its sample:\n" + all_stacks()
            release_figures.set()  # the jump's figures arrive while Next waits
            press_next.join(WAIT_S)
            assert not press_next.is_alive(), "the tab froze (Next never returned):\n" + all_stacks()

            # The tab still answers: it shows the next sample, whose figures follow.
            assert panel.shown.sample.id == next_id
            assert f"**`{next_id}`**" in panel.sample_info.content
            panel.applier.flush(WAIT_S)
            for _ in range(3):  # its figures come from the prefetch (done), then go through the applier
                if "computing..." not in panel.sample_info.content:
                    break
                panel.applier.flush(WAIT_S)
            assert "computing..." not in panel.sample_info.content
            assert "GT reprojection (target):" in panel.sample_info.content
            panel.prev_button.value = True  # and answers the next click too
            assert panel.shown.sample.id == jumped_id
    finally:
        release_figures.set()
        app.stop()


def test_a_busy_tab_does_not_stall_predictions_for_everyone(tiny_dataset):
    """The same shape in the predictions: a result arriving for a tab whose lock is held (a long
    redraw, or a wait) must not hold up the shared worker, which runs every tab's predictions."""
    from pvra_viz.predictors.oracle import GroundTruthPredictor

    app = ViewerApp(load_kit("demo"), port=0, data=str(tiny_dataset))
    gate = threading.Event()

    class SlowOracle:
        name = "slow-oracle"

        def __init__(self) -> None:
            self.truth = GroundTruthPredictor("slow-oracle")

        def predict(self, sample):
            gate.wait(WAIT_S)
            return self.truth.predict(sample)

    try:
        with headless_tab(app) as session:
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            shown = panel.shown.sample
            app.methods.add(SlowOracle(), "test")  # the tab asks for it on the shown sample at once
            assert "slow-oracle" in panel.predictions.running
            other = panel.dataset.sample(3, 1)
            with panel._lock:  # the tab is busy while its prediction arrives
                gate.set()
                later = app.methods.prediction(panel.dataset, other, app.methods.get("slow-oracle"))
                try:
                    later.result(WAIT_S)  # another tab's (or the evaluation's) prediction still runs
                except TimeoutError:
                    pytest.fail("the shared prediction worker is stuck on a busy tab:\n" + all_stacks())
            panel.applier.flush(WAIT_S)
            panel.applier.flush(WAIT_S)  # the caption follows once scored
            assert panel.predictions.sample is shown and "slow-oracle" not in panel.predictions.running
            assert "**slow-oracle**: T/A:" in panel.predictions.caption.content
    finally:
        gate.set()
        app.stop()


def test_next_while_a_method_runs_predicts_the_sample_on_screen_first(tiny_dataset):
    """Go to a sample while a slow method is busy, then Next at once: when the method is free it
    runs the sample now on screen, not the one skipped over, and the tab draws it."""
    from pvra_viz.predictors.oracle import GroundTruthPredictor

    app = ViewerApp(load_kit("demo"), port=0, data=str(tiny_dataset))
    gate = threading.Event()

    class GatedOracle:
        name = "gated"

        def __init__(self) -> None:
            self.truth = GroundTruthPredictor("gated")
            self.calls: list[str] = []

        def predict(self, sample):
            self.calls.append(sample.id)
            gate.wait(WAIT_S)  # busy until the test lets it go
            return self.truth.predict(sample)

    method = GatedOracle()
    try:
        with headless_tab(app) as session:
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            app.methods.add(method, "test")  # starts on the first sample and stays busy there
            panel.go(2, 0)
            panel.next_button.value = True  # Next right away: the tab answers while the method is busy
            assert panel.shown.sample.id == panel.dataset.global_id(2, 1)
            assert "gated" in panel.predictions.running
            pending = panel.predictions.pending["gated"]
            gate.set()
            pending.result(WAIT_S)
            assert method.calls[1] == panel.dataset.global_id(2, 1)  # the shown sample went first
            panel.applier.flush(WAIT_S)
            assert "gated" in panel.predictions.results and "gated" not in panel.predictions.running
            assert (0, "target") in panel.predictions.layers.boxes
    finally:
        gate.set()
        app.stop()
