"""``refine-X`` in every command: ``evaluate`` (beside X, X run once), ``predict`` (records that
``evaluate`` then scores) and ``figure`` (a row of tiles), on the demo dataset."""

from __future__ import annotations

import csv
import json

import numpy as np

from pvra_viz.cli import main
from pvra_viz.datasets.demo_data import demo_dataset_path


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_evaluate_scores_refine_x_beside_x_and_runs_x_once(tmp_path, monkeypatch):
    from pvra_viz.datasets import open_dataset
    from pvra_viz.metrics.evaluate import evaluate
    from pvra_viz.predictors import oracle
    from pvra_viz.predictors.methods import resolve_methods

    out = tmp_path / "eval"
    assert main(["evaluate", str(demo_dataset_path()), "--pred", "gt", "--pred", "refine-gt", "--limit", "4",
                 "--out", str(out), "--quiet"]) == 0
    rows = _rows(out / "samples.csv")
    assert sorted({r["method"] for r in rows}) == ["gt", "refine-gt"]
    refined = [r for r in rows if r["method"] == "refine-gt"]
    assert len(refined) == 4 and all(r["e_step"] and float(r["e_step"]) < 0.03 for r in refined)
    assert "refine-gt" in json.dumps(json.loads((out / "report.json").read_text())["methods"])
    assert "refine-gt" in (out / "report.md").read_text()

    # Scoring runs gt once per sample: refine-gt takes gt's prediction.
    calls = []
    real = oracle.GroundTruthPredictor.predict

    def counting(self, sample):
        calls.append(sample.id)
        return real(self, sample)

    monkeypatch.setattr(oracle.GroundTruthPredictor, "predict", counting)
    dataset = open_dataset(demo_dataset_path())
    result = evaluate(dataset, resolve_methods(["gt", "refine-gt"], dataset), limit=4)
    assert len(calls) == 4 and len(result.scores_of("refine-gt")) == 4


def test_predict_writes_refine_x_records_that_evaluate_scores(tmp_path):
    records = tmp_path / "refined.jsonl"
    assert main(["predict", "--pred", "refine-gt", "--data", str(demo_dataset_path()), "--limit", "2",
                 "--out", str(records), "--quiet"]) == 0
    lines = [json.loads(x) for x in records.read_text().splitlines() if x.strip()]
    assert len(lines) == 2
    out = tmp_path / "eval"
    assert main(["evaluate", str(demo_dataset_path()), "--pred", f"mine={records}", "--limit", "2",
                 "--out", str(out), "--quiet"]) == 0
    scored = [r for r in _rows(out / "samples.csv") if r["method"] == "mine"]
    assert len(scored) == 2 and all(float(r["e_step"]) < 0.03 for r in scored)


def test_figure_draws_a_refine_x_row(tmp_path):
    import cv2

    fig = tmp_path / "fig.png"
    assert main(["figure", str(demo_dataset_path()), "--samples", "stage_2/0", "--pred", "gt", "--pred", "refine-gt",
                 "--out", str(fig)]) == 0
    img = cv2.imread(str(fig))
    assert img is not None and img.shape[0] > 0
    one = tmp_path / "one.png"
    assert main(["figure", str(demo_dataset_path()), "--samples", "stage_2/0", "--pred", "gt", "--out", str(one)]) == 0
    assert cv2.imread(str(one)).shape[0] < img.shape[0]  # the refine-gt row is there
