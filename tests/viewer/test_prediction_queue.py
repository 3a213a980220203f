"""The prediction queue under many quick clicks: bounded, the shown sample first, and work for
samples no tab shows any more dropped (never run, its sample freed)."""

from __future__ import annotations

import gc
import threading
import weakref

from pvra_viz.viewer.prediction_methods import PRIORITY_PREFETCH, PRIORITY_SHOWN, PredictionRunner

WAIT_S = 60


class FakeSample:
    def __init__(self) -> None:
        self.rgb = bytearray(1024)  # stands in for a sample's images (held by a queued job)


class SlowPredictions:
    """Jobs for a fake predictor: the first one blocks until released (a slow network working on
    the first click), every run is recorded in order. Each job holds a 'sample' (weakly tracked)."""

    def __init__(self) -> None:
        self.ran: list[str] = []
        self.started = threading.Event()
        self.release = threading.Event()
        self.samples: dict[str, weakref.ref] = {}

    def job(self, sample_id: str):
        sample = FakeSample()
        self.samples[sample_id] = weakref.ref(sample)

        def run():
            if not self.started.is_set():
                self.started.set()
                self.release.wait(WAIT_S)
            self.ran.append(sample_id)
            return (sample_id, len(sample.rgb))

        return run


def key(sample_id: str) -> tuple:
    return ("dataset", sample_id, "method", 1)


def test_300_quick_clicks_run_the_shown_sample_next_and_drop_the_others():
    runner = PredictionRunner(max_queued=8)
    slow = SlowPredictions()
    tab, other_tab = object(), object()
    try:
        first = runner.get(key("s0"), slow.job("s0"), PRIORITY_SHOWN, viewer=tab)
        assert slow.started.wait(WAIT_S)  # the worker is busy with the first click
        kept = runner.get(key("s5"), slow.job("s5"), PRIORITY_SHOWN, viewer=other_tab)  # another tab stays on s5
        futures = {}
        for i in range(1, 300):  # Next, Next, Next... as fast as one can click
            futures[f"s{i}"] = runner.get(key(f"s{i}"), slow.job(f"s{i}"), PRIORITY_SHOWN, viewer=tab)
            neighbour = f"s{i + 1}"  # and the panel prefetches the neighbour
            futures.setdefault(neighbour, runner.get(key(neighbour), slow.job(neighbour), PRIORITY_PREFETCH, viewer=tab))
            assert runner.queued() <= 8
        shown = futures["s299"]
        slow.release.set()
        assert first.result(WAIT_S) == ("s0", 1024)
        assert shown.result(WAIT_S) == ("s299", 1024)
        assert kept.result(WAIT_S) == ("s5", 1024)
        prefetch = futures["s300"]
        assert prefetch.result(WAIT_S) == ("s300", 1024)
        # The running one finished, then what is on screen (latest first), then its prefetch.
        assert slow.ran[:2] == ["s0", "s299"]
        assert sorted(slow.ran) == sorted(["s0", "s299", "s5", "s300"])
        dropped = [sid for sid, f in futures.items() if sid not in ("s299", "s300", "s5")]
        assert all(futures[sid].cancelled() for sid in dropped)
        gc.collect()
        assert [sid for sid in dropped if slow.samples[sid]() is not None] == []  # their samples are freed
    finally:
        slow.release.set()
        runner.stop()


def test_a_full_queue_drops_the_oldest_prefetch_and_a_shown_request_overtakes_it():
    runner = PredictionRunner(max_queued=4)
    slow = SlowPredictions()
    try:
        runner.get(key("busy"), slow.job("busy"))
        assert slow.started.wait(WAIT_S)
        prefetches = [runner.get(key(f"p{i}"), slow.job(f"p{i}"), PRIORITY_PREFETCH) for i in range(10)]
        assert runner.queued() == 4
        shown = runner.get(key("shown"), slow.job("shown"), PRIORITY_SHOWN)
        assert runner.queued() == 4
        slow.release.set()
        assert shown.result(WAIT_S) == ("shown", 1024)
        for f in prefetches[7:]:
            f.result(WAIT_S)
        assert all(f.cancelled() for f in prefetches[:7])  # the oldest went first
        assert slow.ran == ["busy", "shown", "p9", "p8", "p7"]  # the latest asked runs first
        # A dropped one asked for again runs then.
        assert runner.get(key("p0"), slow.job("p0"), PRIORITY_SHOWN).result(WAIT_S) == ("p0", 1024)
    finally:
        slow.release.set()
        runner.stop()


def test_a_closed_tab_leaves_nothing_queued_that_only_it_wanted():
    runner = PredictionRunner()
    slow = SlowPredictions()
    tab, other_tab = object(), object()
    try:
        runner.get(key("busy"), slow.job("busy"))
        assert slow.started.wait(WAIT_S)
        mine = runner.get(key("a"), slow.job("a"), PRIORITY_SHOWN, viewer=tab)
        shared = runner.get(key("b"), slow.job("b"), PRIORITY_PREFETCH, viewer=tab)
        assert runner.get(key("b"), slow.job("b"), PRIORITY_SHOWN, viewer=other_tab) is shared
        runner.withdraw(tab)
        assert mine.cancelled() and not shared.cancelled()
        slow.release.set()
        assert shared.result(WAIT_S) == ("b", 1024)
        assert slow.ran == ["busy", "b"]
    finally:
        slow.release.set()
        runner.stop()


def test_a_row_clicked_while_the_last_ones_prediction_runs_is_drawn_at_once(tmp_path):
    """The Failures/Evaluation 3D area has one worker per tab; it waited up to two minutes on a
    row's prediction before seeing that a later row was clicked."""
    import time
    import types
    from concurrent.futures import Future

    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.viewer.headless_tab import headless_tab

    app = ViewerApp(load_kit("demo"), port=0, annotations_root=tmp_path / "ann", evaluations_root=tmp_path / "ev")
    never = Future()  # a prediction that takes its time (a CPU network on a busy machine)
    try:
        with headless_tab(app) as session:
            ds = app.dataset("demo")
            app.methods.get = lambda name: object()
            app.methods.prediction = lambda dataset, sample, method, **k: never
            scene = session.panels["Failures"].scene

            def row(sid):
                return types.SimpleNamespace(sample_id=sid, method="m", e_step=0.3, passed=False, failure=None)

            scene.show(row(ds.global_id(1, 0)), ds)
            time.sleep(1.0)  # drawn, now waiting for its prediction
            scene.show(row(ds.global_id(1, 1)), ds)  # it too waits for its prediction, once drawn
            deadline = time.monotonic() + 30  # before: drawn only after the first row's 120 s wait
            while (scene.sample is None or scene.sample.id != ds.global_id(1, 1)) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert scene.sample.id == ds.global_id(1, 1)
    finally:
        never.set_result(None)
        app.stop()
