"""Issue 28.3 in a real browser: a ``pvra-viz robustness`` folder typed into the Evaluation view
shows its table (methods x corruptions at the chosen severity, marked by the drop) and its curves;
a cell opens the Failures view on exactly the samples that passed clean and fail corrupted, drawn
through the corruption."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pvra_viz import triage
from tests.browser.helpers import input_for, set_slider, wait_until

ROOT = Path(__file__).resolve().parents[2]
T_MS = 60_000


@pytest.fixture(scope="module")
def robustness_run(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("robust")
    data = base / "data"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                    "--views-per-step", "2", "--width", "160", "--height", "120", "--seed", "5", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    out = base / "rob"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "robustness", str(data), "--pred", "gt", "--pred", "icp-gt",
                        "--corruptions", "depth_noise,occlusion", "--severities", "1,5", "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return {"data": data, "out": out}


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_a_robustness_folder_shows_its_table_and_a_cell_opens_in_failures(app_factory, open_page, robustness_run):
    app = app_factory(data=robustness_run["data"])
    page, session = open_page(app)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Evaluation")
    evaluation = session.panels["Evaluation"]
    section = evaluation.robustness
    assert not section.folder.visible  # untouched: nothing of it until a robustness folder is opened
    input_for(page, "Evaluation folder").fill(str(robustness_run["out"]))
    wait_until(lambda: evaluation.load_text.value == str(robustness_run["out"]), what="the typed folder")
    page.get_by_role("button", name="Load evaluation").click()
    wait_until(lambda: section.result is not None, timeout_s=60, what="the robustness run")
    page.get_by_text("Loaded the robustness run", exact=False).first.wait_for()
    # The table at the highest severity the run has: gt never moves, icp-gt falls under the occluder.
    assert section.severity.value == 5
    page.get_by_text("Severity 5", exact=True).first.wait_for()
    table = page.locator("table").filter(has_text="occlusion").first
    text = table.inner_text()
    assert "clean" in text and "depth_noise" in text and "mCE" in text and "icp-gt" in text
    assert "🟢 1.000" in text  # gt: within 0.05 of clean everywhere
    result = section.result
    drop = result.drop("icp-gt", "occlusion", 5)
    assert f"{result.cell('icp-gt', 'occlusion', 5).acc:.3f}" in text and f"({drop:+.3f})" in text
    set_slider(page, "Table severity", "Home")
    page.get_by_text("Severity 1", exact=True).first.wait_for()
    curves = section.curves.image
    assert curves.shape[0] > 100 and curves.std() > 10  # the picture of the run, not the blank placeholder

    # The cell: the samples icp-gt passes clean and fails under the occluder at severity 5.
    out = robustness_run["out"]
    clean = {r.sample_id for r in triage.read_samples_csv(out / "clean" / "samples.csv") if r.method == "icp-gt" and r.passed}
    occluded = [r for r in triage.read_samples_csv(out / "occlusion-5" / "samples.csv") if r.method == "icp-gt"]
    broken = sorted(r.sample_id for r in occluded if not r.passed and r.sample_id in clean)
    choice = "icp-gt: occlusion-5: every sample"
    _pick(page, "Robustness cell", choice)
    # Chosen, the cell's worst sample is drawn in the Evaluation view's own 3D area, read through
    # the corruption its evaluation ran on.
    worst = triage.rank(occluded)[0]
    scene = evaluation.scene
    wait_until(lambda: scene.sample is not None and scene.sample.id == worst.sample_id
               and scene.sample.extras.get("corruption", {}).get("name") == "occlusion", timeout_s=60,
               what="the cell's worst sample in the Evaluation view")
    assert scene.frame.visible and scene.row.method == "icp-gt"
    page.get_by_text("the worst of icp-gt on occlusion-5", exact=False).first.wait_for()
    choice = "icp-gt: occlusion-5: broken by the corruption"
    _pick(page, "Robustness cell", choice)
    page.get_by_role("button", name="Open cell in Failures").click()
    failures = session.panels["Failures"]
    wait_until(lambda: session.view.value == "Failures" and failures.only is not None, timeout_s=60,
               what="the Failures view on the cell")
    assert failures.folder_path == (out / "occlusion-5").resolve()
    assert sorted(r.sample_id for r in failures.shown) == broken
    page.get_by_text(f"the {len(broken)} samples that pass clean and fail here", exact=False).first.wait_for()
    if broken:  # the sample drawn through the corruption its evaluation ran on
        failures.click_row(0)
        wait_until(lambda: failures.scene.sample is not None, timeout_s=60, what="the sample drawn")
        assert failures.scene.sample.extras["corruption"] == {"name": "occlusion", "severity": 5, "seed": 0}
