"""``refine-X`` in the app: typed into the Method field it loads like any built-in, runs on the
shown sample and draws its boxes where the refined poses are."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pvra_viz.metrics.errors import score_sample
from tests.browser.helpers import input_for, wait_until

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def annotations(tmp_path) -> Path:
    root = tmp_path / "annotations"
    shutil.copytree(ROOT / "annotations" / "demo", root / "demo")
    return root


def test_refine_x_is_loaded_by_name_and_drawn(app_factory, open_page, small_dataset, annotations):
    app = app_factory(data=small_dataset, annotations_root=annotations)
    page, session = open_page(app)
    page.set_default_timeout(60_000)
    page.get_by_label("View").click()
    page.get_by_role("option", name="Dataset", exact=True).click()
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=60, what="the first sample")
    input_for(page, "Method").fill("refine-gt")
    page.get_by_role("button", name="Load method").click()
    page.get_by_text("refine-gt: boxes").wait_for(timeout=30_000)
    assert [m.name for m in app.methods.methods()] == ["refine-gt"]
    wait_until(lambda: "refine-gt" in panel.predictions.results, timeout_s=120, what="refine-gt's prediction")
    prediction = panel.predictions.results["refine-gt"].prediction
    assert prediction.has_pose, prediction.failure
    assert "refine" in prediction.info  # the refinement ran, and says per part what it kept
    score = score_sample(panel.shown.sample, prediction)
    assert score.e_step < 0.05
    # The caption names the method and its score, as for any method.
    wait_until(lambda: "refine-gt" in panel.predictions.caption.content, timeout_s=30, what="the caption")
