"""Issue 27.3: an evaluation that fails before it writes anything leaves no empty timestamped
folder behind (the Evaluation view's run and the start-up background run); a folder the user
named, or one with files in it, is kept."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pvra_viz.io import remove_if_empty
from pvra_viz.kits.catalog import load_kit
from pvra_viz.viewer.app import ViewerApp
from tests.viewer.headless_tab import headless_tab

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "demo_tiny"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(out),
                    "--views-per-step", "1", "--width", "96", "--height", "72", "--seed", "3", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    return out


def test_a_run_that_fails_at_once_leaves_no_folder(tiny_dataset, tmp_path):
    evaluations = tmp_path / "evaluations"
    app = ViewerApp(load_kit("demo"), port=0, data=str(tiny_dataset), annotations_root=tmp_path / "annotations",
                    evaluations_root=evaluations)
    try:
        with headless_tab(app) as session:
            panel = session.panels["Evaluation"]
            panel.gt_box.value = False
            panel.more.value = "bad=/no/such/predictions.csv"  # fails in evaluate, before any file is written
            assert panel.start()  # opens the Dataset view's dataset (the app's --data) on Run
            panel._thread.join(timeout=60)
            assert "Evaluation failed" in panel.status.content and "/no/such/predictions.csv" in panel.status.content
            assert not evaluations.exists() or not any(evaluations.iterdir()), list(evaluations.iterdir())
    finally:
        app.stop()


def test_remove_if_empty_keeps_anything_with_files(tmp_path):
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "samples.csv").write_text("x")
    (tmp_path / "empty").mkdir()
    assert not remove_if_empty(tmp_path / "kept") and (tmp_path / "kept" / "samples.csv").exists()
    assert remove_if_empty(tmp_path / "empty") and not (tmp_path / "empty").exists()
    assert not remove_if_empty(tmp_path / "never-made")
