"""report.html opened from disk in headless Chromium (issue 17): Table 2 with its intervals, the
what-if table, the images loaded (curves, histograms, the 8 worst samples of each method as
figure tiles), and nothing fetched from the network."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pvra_viz.predictors import Prediction

ROOT = Path(__file__).resolve().parents[2]
PAGE_TIMEOUT_MS = 60000


@pytest.fixture(scope="module")
def evaluation(small_dataset, tmp_path_factory) -> Path:
    """`pvra-viz evaluate` of gt and of ground-truth poses shifted 2, 4.5, 7, ... mm (some fail)."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.predictors.bop_csv import write_bop_csv

    base = tmp_path_factory.mktemp("report_html")
    ds = open_dataset(small_dataset)
    preds = []
    for k, (step, index) in enumerate(ds.keys()):
        s = ds.sample(step, index)
        T = s.T_cam_part[s.target].copy()
        T[:3, 3] += np.array([1.0, 0.0, 0.0]) * (0.002 + 0.0025 * k)
        T_base = s.T_cam_part[s.base]
        preds.append(Prediction(s.id, "pert", T, T_base @ s.kit.T_base_target(s.target), T_cam_base=T_base))
    csv_path = write_bop_csv(base / "pert.csv", preds, ds)
    out = base / "eval"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(small_dataset), "--pred", "gt",
                        "--pred", f"pert={csv_path}", "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def test_report_html_opens_offline_with_table_and_tiles(browser, evaluation):
    from pvra_viz.metrics.report import load_evaluation
    from pvra_viz.metrics.report_html import worst_scores

    result = load_evaluation(evaluation)
    context = browser.new_context(viewport={"width": 1300, "height": 900})
    fetched = []

    def refuse(route):  # anything but the file itself is a leak: record it and fail it
        fetched.append(route.request.url)
        route.abort()

    context.route(lambda url: not url.startswith("file://"), refuse)
    try:
        page = context.new_page()
        page.set_default_timeout(PAGE_TIMEOUT_MS)
        page.goto((evaluation / "report.html").as_uri(), wait_until="load")
        overall = page.locator("table.table2.overall").inner_text()
        assert "Step Acc@0.15d (headline)" in overall
        # gt: every sample passes, which is not a certainty: Wilson's interval reaches below 1.
        gt_acc = result.overall()["gt"]["step_acc"]["0.15"]
        assert gt_acc["ci95"][0] < 1.0 and f"1.000 [{gt_acc['ci95'][0]:.3f}, 1.000] (1.000)" in overall
        assert "Target / assembly poses" in overall
        pert_acc = result.overall()["pert"]["step_acc"]["0.15"]
        lo, hi = pert_acc["ci95"]
        assert f"{pert_acc['value']:.3f} [{lo:.3f}, {hi:.3f}]" in overall
        assert "translation removed (both poses)" in page.locator("table.whatif").first.inner_text()
        assert "gt -> pert" in page.locator("table.comparisons").inner_text()
        images = page.eval_on_selector_all(
            "img", "els => els.map(e => [e.className, e.complete && e.naturalWidth, e.alt])")
        by_class = {}
        for cls, width, alt in images:
            assert width and width > 0, f"image {alt!r} did not load"
            by_class.setdefault(cls, []).append(alt)
        assert len(by_class["curves"]) == 1 and len(by_class["histogram"]) == 1
        # The 8 worst samples of each method, worst first, as the qualitative figure's tiles.
        for m in ("gt", "pert"):
            expected = [s.sample_id for s in worst_scores(result, m)]
            assert len(expected) == 8
            assert [a for a in by_class["tile-image"] if a.startswith(f"{m} on ")] == [f"{m} on {sid}" for sid in expected]
        captions = page.locator("figure.tile figcaption").all_inner_texts()
        assert any("e_step = " in c and "fail" in c for c in captions)
        assert fetched == []
    finally:
        context.close()
