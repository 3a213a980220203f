"""The start-up background evaluation without a browser: what it writes and where, that it stops,
and that the command line turns it off (--no-auto-evaluate, or --evaluation DIR)."""

from __future__ import annotations

import argparse
import threading

import pytest

from pvra_viz import triage
from pvra_viz.datasets import open_dataset
from pvra_viz.viewer.evaluation.auto_evaluate import start_auto_evaluation
from pvra_viz.viewer.prediction_methods import MethodRegistry
from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)
from tests.viewer.perturbed_predictor import PerturbedPredictor


class _App:
    """What start_auto_evaluation reads of a ViewerApp."""

    def __init__(self, root) -> None:
        self.lock = threading.RLock()
        self.sessions = {}
        self.methods = MethodRegistry()
        self.evaluations_root = root


def test_writes_the_loaded_methods_rows_into_the_evaluation_root(tiny_6dapose, tmp_path):  # noqa: F811
    app = _App(tmp_path / "evaluations")
    assert start_auto_evaluation(app, open_dataset(tiny_6dapose)) is None  # nothing loaded: nothing to do
    app.methods.add(PerturbedPredictor(n_points=500, annotations_root="annotations"), "test")
    dataset = open_dataset(tiny_6dapose)
    seen = []
    job = start_auto_evaluation(app, dataset)
    job.listen(lambda j: seen.append((j.state, j.done)))
    job.thread.join(timeout=300)
    try:
        assert app.auto_evaluation is job and job.state == "done", (job.state, job.error)
        assert job.out_dir.parent == app.evaluations_root and job.out_dir.name.startswith("auto-")
        rows = triage.read_samples_csv(job.out_dir / "samples.csv")
        assert {r.method for r in rows} == {"perturbed"} and len(rows) == len(dataset) == job.total
        assert (job.out_dir / "report.json").is_file()
        assert seen[-1] == ("done", len(dataset)) and "Background evaluation of perturbed" in job.status_text()
    finally:
        app.methods.stop()


def test_stop_before_any_sample_is_a_failure_said_in_words(tiny_6dapose, tmp_path):  # noqa: F811
    app = _App(tmp_path / "evaluations")
    app.methods.add(PerturbedPredictor(n_points=500, annotations_root="annotations"), "test")
    from pvra_viz.viewer.evaluation.auto_evaluate import AutoEvaluation

    job = AutoEvaluation(open_dataset(tiny_6dapose), [], tmp_path / "out", ["perturbed"])
    job.stop()
    job.start().thread.join(timeout=60)
    assert job.state == "failed" and "stopped before any sample" in job.error
    assert "failed" in job.status_text() and not (tmp_path / "out").exists()
    app.methods.stop()


def test_command_line_turns_it_off():
    from pvra_viz.commands.app import add_arguments, auto_evaluate_wanted

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert auto_evaluate_wanted(parser.parse_args([]))  # `python app.py`: on
    assert not auto_evaluate_wanted(parser.parse_args(["--no-auto-evaluate"]))
    assert not auto_evaluate_wanted(parser.parse_args(["--evaluation", "somewhere"]))  # the caller's own


def test_the_apps_batch_reaches_the_methods_and_scores_as_one_at_a_time(tiny_6dapose, tmp_path):  # noqa: F811
    """``python app.py --batch B``: the background evaluation hands each method B samples at once
    (a checkpoint's network runs them as one batch), with the rows of a one-at-a-time run."""
    class Batching(PerturbedPredictor):
        sizes: list[int] = []

        def predict_batch(self, samples):
            Batching.sizes.append(len(samples))
            return [self.predict(s) for s in samples]

    rows = {}
    for batch in (1, 3):
        app = _App(tmp_path / f"evaluations{batch}")
        app.evaluation_batch = batch
        app.methods.add(Batching(n_points=500, annotations_root="annotations"), "test")
        Batching.sizes = []
        job = start_auto_evaluation(app, open_dataset(tiny_6dapose))
        job.thread.join(timeout=300)
        try:
            assert job.state == "done", job.error
            rows[batch] = sorted((r.sample_id, r.step, r.e_step, r.mssd_target_mm, r.iou_target)
                                 for r in triage.read_samples_csv(job.out_dir / "samples.csv"))
        finally:
            app.methods.stop()
        if batch == 3:
            assert max(Batching.sizes) == 3 and sum(Batching.sizes) == len(rows[3])
    assert rows[1] == rows[3]


def test_the_app_refuses_a_device_it_cannot_use_in_one_line(capsys):
    from pvra_viz.cli import main

    assert main(["app", "--device", "nonsense-device", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device 'nonsense-device'" in err[0]


def test_the_evaluation_views_run_hands_the_engine_the_apps_batch(tiny_6dapose, tmp_path, monkeypatch):  # noqa: F811
    """The Evaluation view's *Run* goes through ``evaluate`` with the app's ``--batch``."""
    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.metrics import evaluate as engine
    from pvra_viz.viewer.app import ViewerApp
    from tests.viewer.headless_tab import headless_tab

    seen = []
    real = engine.evaluate
    monkeypatch.setattr(engine, "evaluate", lambda *a, **kw: seen.append(kw.get("batch")) or real(*a, **kw))
    app = ViewerApp(demo_kit(), port=0, data=str(tiny_6dapose), annotations_root=tmp_path / "annotations",
                    evaluations_root=tmp_path / "evaluations", evaluation_batch=3)
    try:
        with headless_tab(app) as session:
            panel = session.panels["Evaluation"]
            panel.gt_box.value = True
            assert panel.start()
            panel._thread.join(timeout=120)
            assert seen == [3], (seen, panel.status.content)
            assert "Evaluation failed" not in panel.status.content
    finally:
        app.stop()
    with pytest.raises(ValueError, match="evaluation batch 0"):
        ViewerApp(demo_kit(), port=0, annotations_root=tmp_path / "annotations", evaluation_batch=0)
