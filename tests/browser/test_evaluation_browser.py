"""The Evaluation and Failures views in a real browser, on a generated dataset scored with the
ground-truth oracle (`gt`) and a BOP results CSV of ground-truth poses perturbed by known amounts
(until the PVRA checkpoint exists; keep these tests then)."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pvra_viz.predictors import Prediction
from pvra_viz import roles
from tests.browser.helpers import hue_mask, input_for, render, wait_until

ROOT = Path(__file__).resolve().parents[2]
T_MS = 30000
PAGE_TIMEOUT_MS = 60000  # a click waits for the page's next frames; software WebGL on 2 busy cores can take seconds


@pytest.fixture
def open_page(open_page):
    """The harness's open_page, with room for a loaded machine."""
    def open_(app, *args, **kwargs):
        page, session = open_page(app, *args, **kwargs)
        page.set_default_timeout(PAGE_TIMEOUT_MS)
        return page, session
    return open_


@pytest.fixture(scope="module")
def scored(tmp_path_factory) -> dict:
    """A small dataset, a perturbed BOP CSV and `pvra-viz evaluate` run on both (gt and pert)."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.synth import SynthConfig, generate
    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.predictors.bop_csv import write_bop_csv

    base = tmp_path_factory.mktemp("eval")
    data = base / "data"
    generate(demo_kit(), data, SynthConfig(views_per_step=3, width=320, height=240, seed=7), progress=False)
    ds = open_dataset(data)
    preds = []
    for k, (step, index) in enumerate(ds.keys()):
        s = ds.sample(step, index)
        T = s.T_cam_part[s.target].copy()
        T[:3, 3] += np.array([1.0, 0.0, 0.0]) * (0.002 + 0.0025 * k)  # 2 mm, 4.5 mm, ... off: some pass, some fail
        T_base = s.T_cam_part[s.base]
        preds.append(Prediction(s.id, "pert", T, T_base @ s.kit.T_base_target(s.target), T_cam_base=T_base))
    csv_path = write_bop_csv(base / "pert.csv", preds, ds)
    out = base / "cli"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(data), "--pred", "gt",
                        "--pred", f"pert={csv_path}", "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return {"data": data, "csv": csv_path, "cli": out, "base": base}


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _table(markdown: str, heading: str) -> list[str]:
    """The markdown table lines under a heading of report.md (or the panel's copy of it)."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip("#").strip() == heading)
    table = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    return table


def test_evaluation_in_the_panel_gives_the_numbers_of_pvra_viz_evaluate(app_factory, open_page, scored, tmp_path):
    app = app_factory(data=scored["data"])
    page, session = open_page(app)
    _pick(page, "View", "Evaluation")
    panel = session.panels["Evaluation"]
    assert panel.gt_box.value  # nothing loaded: the oracle is ticked
    input_for(page, "More methods").fill(f"pert={scored['csv']}")
    input_for(page, "Output folder").fill(str(tmp_path / "app_out"))
    wait_until(lambda: panel.more.value.startswith("pert=") and panel.out_text.value.endswith("app_out"),
               what="the typed inputs to reach the server")
    page.get_by_role("button", name="Run evaluation").click()
    page.get_by_text("Done (12 of 12 samples").wait_for(timeout=60000)

    # The Table 2 the panel shows is the command's, line for line, overall and per step.
    cli_md = (scored["cli"] / "report.md").read_text()
    for heading in ("All steps", "Step 1", "Step 4"):
        assert _table(panel.report.content, heading) == _table(cli_md, heading)
    # ...and the browser draws those numbers: every cell of the command's Acc@0.15 row is in the page.
    # (An "@" stands behind an invisible word joiner in our markdown: GFM would make it a mailto link.)
    acc_row = next(line for line in _table(cli_md, "All steps") if "Acc\u2060@0.15" in line).replace("\u2060", "")
    cells = [c.strip() for c in acc_row.strip("|").split("|")]
    table_text = page.locator("table").filter(has_text="Step Acc").first.inner_text().replace("\u2060", "")
    assert "Step Acc@0.15d (headline)" in table_text
    for cell in cells[1:]:
        assert cell in table_text, (cell, table_text)
    # The per-sample files match too (run times aside).
    app_rows, cli_rows = _rows(tmp_path / "app_out" / "samples.csv"), _rows(scored["cli"] / "samples.csv")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]  # noqa: E731
    assert strip(app_rows) == strip(cli_rows)
    # The threshold curves are drawn: the oracle's accuracy is 1 from the first threshold on.
    assert panel.plot is not None
    data = [np.asarray(d, float) for d in panel.plot.data]
    assert np.all(data[1][1:] == 1.0) and data[3][0] == 0.0 and data[3][-1] == 1.0
    assert page.get_by_text("Step accuracy against threshold").is_visible()
    # The Failures view opened the result.
    assert session.panels["Failures"].folder_path == (tmp_path / "app_out").resolve()


class Slow:
    """A method that takes its time, so that Stop can be pressed mid-run."""

    name = "slow"

    def predict(self, sample) -> Prediction:
        time.sleep(0.4)
        return Prediction(sample.id, self.name, None, None, failure="slow method gives no pose")


def test_progress_and_stop(app_factory, open_page, scored, tmp_path):
    app = app_factory(data=scored["data"])
    if not hasattr(app, "methods"):
        pytest.skip("the app has no method registry yet (issue 10 part 1)")
    app.methods.add(Slow(), "test: slow")
    page, session = open_page(app)
    _pick(page, "View", "Evaluation")
    panel = session.panels["Evaluation"]
    wait_until(lambda: "slow" in panel.method_boxes, what="the slow method's checkbox")
    page.get_by_role("checkbox", name="gt (ground-truth oracle)").uncheck()
    input_for(page, "Output folder").fill(str(tmp_path / "stopped"))
    wait_until(lambda: panel.out_text.value.endswith("stopped") and not panel.gt_box.value, what="inputs")
    page.get_by_role("button", name="Run evaluation").click()
    page.get_by_text(re.compile(r"Scored \d+ / 12 samples")).wait_for(timeout=T_MS)  # the progress line, in the page
    wait_until(lambda: panel.progress.value >= 100 * 2 / 12, what="two samples scored")
    assert panel.progress.visible and panel.progress.value < 100
    page.get_by_role("button", name="Stop").click()
    page.get_by_text("Done (stopped early").wait_for(timeout=T_MS)
    report = json.loads((tmp_path / "stopped" / "report.json").read_text())
    assert report["stopped"] is True and 2 <= report["n_scored"] < 12
    assert len(_rows(tmp_path / "stopped" / "samples.csv")) == report["n_scored"]


def _worst(cli: Path, method: str) -> str:
    rows = [r for r in _rows(cli / "samples.csv") if r["method"] == method]
    return max(rows, key=lambda r: float(r["e_step"]))["sample_id"]


def _open_failures(page, session, folder: Path):
    _pick(page, "View", "Failures")
    panel = session.panels["Failures"]
    input_for(page, "Evaluation folder").fill(str(folder))
    wait_until(lambda: panel.path.value == str(folder), what="the typed folder")
    page.get_by_role("button", name="Open evaluation").click()
    wait_until(lambda: panel.folder_path == folder.resolve(), what="the evaluation to open")
    page.get_by_text("samples of method").wait_for(timeout=T_MS)  # the list is drawn
    return panel


def test_failures_worst_first_opens_the_sample_and_tags_survive_a_restart(app_factory, open_page, scored):
    cli = scored["cli"]
    app = app_factory(data=scored["data"])
    page, session = open_page(app)
    panel = _open_failures(page, session, cli)
    assert panel.method.value == "pert"  # the oracle (first column) passes everywhere: not the default
    worst = _worst(cli, "pert")
    first = page.get_by_role("button", name=f"1. {worst} ")
    first.wait_for(timeout=T_MS)
    first.click()  # shown in the Failures view's own 3D area (tests/browser/test_failures_walk.py) ...
    wait_until(lambda: panel.selected is not None and panel.selected.sample_id == worst, what="the row selected")
    page.get_by_role("button", name="Show in Dataset view").click()  # ... and in the Dataset view
    wait_until(lambda: session.view.value == "Dataset", what="the Dataset view")
    dataset_panel = session.panels["Dataset"]
    wait_until(lambda: dataset_panel.shown.sample is not None and dataset_panel.shown.sample.id == worst,
               timeout_s=30, what=f"sample {worst} in the Dataset view")
    page.get_by_text(f"{worst}").first.wait_for(timeout=T_MS)
    if hasattr(app, "methods"):  # the row's method is loaded from report.json and shown with its boxes
        wait_until(lambda: app.methods.get("pert") is not None, what="the pert method to load")

    # Back in the Failures view: tag the sample, write a note, save.
    _pick(page, "View", "Failures")
    page.get_by_role("button", name="occluded", exact=True).click()
    wait_until(lambda: panel.notes.get(worst).tags == ["occluded"], what="the tag")
    page.get_by_role("button", name=f"1. {worst} (").filter(has_text="[occluded]").wait_for(timeout=T_MS)
    note = page.locator("xpath=//label[normalize-space(text())='Note']/ancestor::div[.//textarea][1]//textarea").first
    note.fill("motor hides half the gear")
    wait_until(lambda: panel.note_text.value == "motor hides half the gear", what="the typed note")
    page.get_by_role("button", name="Save tags and note").click()
    wait_until(lambda: "motor hides" in (cli / "triage.json").read_text() if (cli / "triage.json").exists() else False,
               what="triage.json")
    saved = json.loads((cli / "triage.json").read_text())
    assert saved["samples"][worst] == {"tags": ["occluded"], "note": "motor hides half the gear"}

    # A server restart: a new app reads the tags and the note back from the evaluation folder.
    page.close()  # the old tab would go on drawing its 3D area, slowing the new one's software WebGL
    app.stop()
    app2 = app_factory(data=scored["data"])
    page2, session2 = open_page(app2)
    panel2 = _open_failures(page2, session2, cli)
    assert panel2.notes is not panel.notes
    row = page2.get_by_role("button", name=f"1. {worst} (")
    row.filter(has_text="[occluded]").wait_for(timeout=T_MS)
    _pick(page2, "Tagged", "occluded")
    wait_until(lambda: [r.sample_id for r in panel2.shown] == [worst], what="the tag filter")
    row.click()
    wait_until(lambda: panel2.note_text.value == "motor hides half the gear", what="the note, reloaded")


def _note_box(page):
    return page.locator("xpath=//label[normalize-space(text())='Note']/ancestor::div[.//textarea][1]//textarea").first


def test_two_tabs_see_each_others_tags_and_a_note_is_not_silently_overwritten(app_factory, open_page, scored, tmp_path):
    import shutil

    folder = tmp_path / "eval"
    shutil.copytree(scored["cli"], folder)
    (folder / "triage.json").unlink(missing_ok=True)
    app = app_factory(data=scored["data"])
    (page1, s1), (page2, s2) = open_page(app), open_page(app)
    p1, p2 = _open_failures(page1, s1, folder), _open_failures(page2, s2, folder)
    worst = _worst(folder, "pert")
    p1.click_row(0)  # both tabs select the worst sample (the click itself is tested above)
    p2.click_row(0)
    _pick(page1, "View", "Failures")
    _pick(page2, "View", "Failures")
    # A tag in tab 2 shows in tab 1's list.
    page2.get_by_role("button", name="bad label", exact=True).click()
    page1.get_by_role("button", name=f"1. {worst} (").filter(has_text="[bad label]").wait_for()
    # Both tabs write a note at once: tab 2 saves first; tab 1's Save is refused once, saying so.
    _note_box(page1).fill("from tab 1")
    wait_until(lambda: p1.note_text.value == "from tab 1", what="tab 1's note")
    _note_box(page2).fill("from tab 2")
    wait_until(lambda: p2.note_text.value == "from tab 2", what="tab 2's note")
    page2.get_by_role("button", name="Save tags and note").click()
    wait_until(lambda: p2.notes.get(worst).note == "from tab 2", what="tab 2's save")
    page1.get_by_role("button", name="Save tags and note").click()
    page1.get_by_text("Note changed elsewhere").wait_for()
    saved = json.loads((folder / "triage.json").read_text())["samples"][worst]
    assert saved["note"] == "from tab 2" and saved["tags"] == ["bad label"]
    assert p1.tags_text.value == "bad label"  # tab 1 had not touched the tags: they followed tab 2's
    # Saving again is the user's choice: now tab 1's note replaces it.
    page1.get_by_role("button", name="Save tags and note").click()
    wait_until(lambda: json.loads((folder / "triage.json").read_text())["samples"][worst]["note"] == "from tab 1",
               what="tab 1's second save")
    assert json.loads((folder / "triage.json").read_text())["samples"][worst]["tags"] == ["bad label"]
    # A note nobody else touched follows the other tab's save (tab 2 had not edited it since).
    wait_until(lambda: p2.note_text.value == "from tab 1", what="tab 2's field to follow")


def test_failures_filters_compare_and_export(app_factory, open_page, scored):
    cli = scored["cli"]
    rows = [r for r in _rows(cli / "samples.csv") if r["method"] == "pert"]
    app = app_factory(data=scored["data"])
    page, session = open_page(app)
    panel = _open_failures(page, session, cli)
    ranked = [r["sample_id"] for r in sorted(rows, key=lambda r: -float(r["e_step"]))]
    assert [r.sample_id for r in panel.shown] == ranked

    _pick(page, "Outcome", "pass")
    passing = [r["sample_id"] for r in sorted(rows, key=lambda r: -float(r["e_step"])) if r["pass"] == "1"]
    wait_until(lambda: [r.sample_id for r in panel.shown] == passing, what="outcome = pass")
    assert 0 < len(passing) < len(rows)
    page.get_by_text(f"{len(passing)} of {len(rows)} samples").wait_for(timeout=T_MS)
    _pick(page, "Outcome", "all")
    _pick(page, "Step", "3")
    wait_until(lambda: {r.step for r in panel.shown} == {3} and len(panel.shown) == 3, what="step 3")
    _pick(page, "Step", "all")
    input_for(page, "Error range").fill("0.1-0.2")
    wait_until(lambda: panel.e_range.value == "0.1-0.2", what="the typed range")
    in_range = [r["sample_id"] for r in sorted(rows, key=lambda r: -float(r["e_step"])) if 0.1 <= float(r["e_step"]) <= 0.2]
    wait_until(lambda: [r.sample_id for r in panel.shown] == in_range, what="the e_step range")
    input_for(page, "Error range").fill("")
    wait_until(lambda: len(panel.shown) == len(rows), what="the range cleared")

    # Compare: the samples where the oracle passes and pert fails = pert's failures.
    _pick(page, "Compare", "gt passes, pert fails")
    failing = [r["sample_id"] for r in sorted(rows, key=lambda r: -float(r["e_step"])) if r["pass"] == "0"]
    wait_until(lambda: [r.sample_id for r in panel.shown] == failing, what="the comparison")

    # Export: the shown list as a CSV of sample ids, in the shown order.
    with page.expect_download(timeout=T_MS) as dl:
        page.get_by_role("button", name="Export CSV of these sample ids").click()
    with open(dl.value.path(), newline="") as f:
        exported = list(csv.DictReader(f))
    assert [r["sample_id"] for r in exported] == failing
    assert dl.value.suggested_filename == "failures_pert.csv"


def test_views_untouched_defaults(app_factory, open_page, scored):
    """Failures and Evaluation as a new user meets them: nothing open, nothing drawn; and with an
    evaluation given at start (app.evaluation_dir), the Failures view opens it, every filter off."""
    app = app_factory(data=scored["data"])
    page, session = open_page(app)
    _pick(page, "View", "Failures")
    failures = session.panels["Failures"]
    page.get_by_text("No evaluation open").wait_for(timeout=T_MS)
    assert failures.folder_path is None and not any(b.visible for b in failures.row_buttons)
    assert failures.export_button.disabled and failures.save_button.disabled and not failures.quick_tags.visible
    assert (failures.method.value, failures.compare.value, failures.step.value, failures.outcome.value,
            failures.failure.value, failures.target.value, failures.e_range.value, failures.tag_filter.value) == \
        ("-", "off", "all", "all", "any", "any", "", "any")
    _pick(page, "View", "Evaluation")
    evaluation = session.panels["Evaluation"]
    assert evaluation.gt_box.value and evaluation.steps.value == "all" and evaluation.limit.value == 0
    assert evaluation.out_text.value == "" and evaluation.stop_button.disabled and not evaluation.progress.visible
    assert evaluation.plot is None and evaluation.report.content == ""
    assert page.get_by_role("button", name="Run evaluation").is_enabled()
    # The analysis panel waits for an evaluation: nothing of it in the page yet.
    assert not evaluation.analysis.folder.visible and not evaluation.analysis.compare_folder.visible
    assert evaluation.analysis.hist_plot is None and evaluation.analysis.hist_bin.value == "-"
    assert page.get_by_role("button", name="Open bin in Failures").count() == 0
    # With no evaluation open neither view draws a 3D scene: after the Dataset view has drawn a sample, the
    # Failures view shows none of its points or boxes.
    _pick(page, "View", "Dataset")
    dataset_panel = session.panels["Dataset"]
    wait_until(lambda: dataset_panel.shown.sample is not None, timeout_s=60, what="the first sample")
    sample = dataset_panel.shown.sample
    camera = (np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))  # the sample's camera
    fov = float(2 * np.arctan2(sample.height / 2, sample.K[1, 1]))
    seen = render(session, 240, 320, camera, fov)
    assert hue_mask(seen, roles.BASE_RGB, 8, 0.5, 0.6).sum() > 30  # the Dataset view draws the base's points
    _pick(page, "View", "Failures")
    wait_until(lambda: not dataset_panel.root_frame.visible, what="the Dataset view's scene to hide")
    hidden = render(session, 240, 320, camera, fov)
    assert hue_mask(hidden, roles.BASE_RGB, 8, 0.5, 0.6).sum() < 5
    assert hue_mask(hidden, roles.TARGET_BOX_RGB, 12).sum() < 5

    app2 = app_factory(data=scored["data"])
    app2.evaluation_dir = str(scored["cli"])
    page2, session2 = open_page(app2)
    _pick(page2, "View", "Failures")
    panel = session2.panels["Failures"]
    worst = _worst(scored["cli"], "pert")
    page2.get_by_role("button", name=f"1. {worst} ").wait_for(timeout=T_MS)
    assert (panel.method.value, panel.compare.value, panel.step.value, panel.outcome.value, panel.e_range.value) == \
        ("pert", "off", "all", "all", "")
    assert len(panel.shown) == 12 and sum(b.visible for b in panel.row_buttons) == 12


def _expected_bin(rows: list[dict], method: str, sample_id: str) -> list[str]:
    """The ids of ``method`` in the 0.025 d wide e_step bin of ``sample_id`` (errors of 0.5 d and
    more share one bin), computed here from samples.csv, not by the app's code."""
    def bin_of(e: float) -> int:
        return min(int(e // 0.025), 20)
    mine = [r for r in rows if r["method"] == method and r["e_step"]]
    b = bin_of(float(next(r for r in mine if r["sample_id"] == sample_id)["e_step"]))
    return sorted(r["sample_id"] for r in mine if bin_of(float(r["e_step"])) == b)


def _listed_ids(page, panel, n: int) -> list[str]:
    """The sample ids the Failures view's row buttons show in the browser (n rows expected)."""
    wait_until(lambda: len(panel.shown) == n, timeout_s=30, what=f"{n} rows in the Failures list")
    ids = []
    for k in range(1, n + 1):
        button = page.get_by_role("button", name=re.compile(rf"^{k}\. \S+ \(step "))
        button.wait_for(timeout=T_MS)
        ids.append(re.match(rf"^{k}\. (\S+) ", button.inner_text().strip()).group(1))
    assert not page.get_by_role("button", name=re.compile(rf"^{n + 1}\. ")).is_visible()
    return sorted(ids)


def _pert_evaluation(scored: dict, out: Path, offsets_mm) -> Path:
    """`pvra-viz evaluate` of pert poses shifted by other amounts (a second checkpoint, as it were)."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.predictors.bop_csv import write_bop_csv

    ds = open_dataset(scored["data"])
    preds = []
    for k, (step, index) in enumerate(ds.keys()):
        s = ds.sample(step, index)
        T = s.T_cam_part[s.target].copy()
        T[:3, 3] += np.array([1.0, 0.0, 0.0]) * offsets_mm[k] * 1e-3
        T_base = s.T_cam_part[s.base]
        preds.append(Prediction(s.id, "pert", T, T_base @ s.kit.T_base_target(s.target), T_cam_base=T_base))
    csv_path = write_bop_csv(out.parent / f"{out.name}.csv", preds, ds)
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(scored["data"]), "--pred", "gt",
                        "--pred", f"pert={csv_path}", "--out", str(out), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def test_analysis_bins_cells_and_comparison_open_exactly_their_samples(app_factory, open_page, scored, tmp_path):
    cli = scored["cli"]
    rows = _rows(cli / "samples.csv")
    app = app_factory(data=scored["data"])
    page, session = open_page(app)
    _pick(page, "View", "Evaluation")
    panel = session.panels["Evaluation"]
    analysis = panel.analysis
    assert not analysis.folder.visible  # nothing to analyse yet
    assert panel.load(str(cli))  # (loading through the page is tested above)
    page.get_by_text("e_step per sample").first.wait_for(timeout=T_MS)  # the histogram, drawn by plotly

    # A histogram bin: the one holding pert's worst sample, to the Failures list of exactly its samples.
    worst = _worst(cli, "pert")
    expected = _expected_bin(rows, "pert", worst)
    option = next(o for o in analysis.hist_bin.options if o.startswith("pert: ") and o.endswith(f"({len(expected)})")
                  and worst in [k[1] for k in analysis.choices[id(analysis.hist_bin)][o][1].keys])
    _pick(page, "Histogram bin", option)
    page.get_by_role("button", name="Open bin in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    failures = session.panels["Failures"]
    assert _listed_ids(page, failures, len(expected)) == expected

    # A table cell: pert at step 3, the 3 samples of that step.
    _pick(page, "View", "Evaluation")
    step3 = sorted(r["sample_id"] for r in rows if r["method"] == "pert" and r["step"] == "3")
    assert len(step3) == 3
    target3 = next(r["target"] for r in rows if r["step"] == "3")
    # The table as the browser draws it: pert's step-3 cell is evaluated / samples, then Acc@0.15d.
    acc3 = np.mean([r["pass"] == "1" for r in rows if r["method"] == "pert" and r["step"] == "3"])
    table = page.locator("table").filter(has_text="target").filter(has_text=target3).first
    table.wait_for(timeout=T_MS)
    assert f"3 / 3 · {acc3:.3f}" in table.inner_text()
    _pick(page, "Table cell", f"pert: step 3, {target3} (3)")
    page.get_by_role("button", name="Open cell in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    assert _listed_ids(page, failures, 3) == step3

    # Another evaluation (the pert offsets reversed): the scatter, and what B fixes and breaks.
    n = len([r for r in rows if r["method"] == "pert"])
    other = _pert_evaluation(scored, tmp_path / "other", [2.0 + 2.5 * (n - 1 - k) for k in range(n)])
    rows_b = _rows(other / "samples.csv")
    passed = lambda rs: {r["sample_id"] for r in rs if r["method"] == "pert" and r["pass"] == "1"}  # noqa: E731
    fixed, broken = sorted(passed(rows_b) - passed(rows)), sorted(passed(rows) - passed(rows_b))
    assert fixed and broken
    _pick(page, "View", "Evaluation")
    input_for(page, "Other evaluation folder (B)").fill(str(other))
    wait_until(lambda: analysis.other_text.value == str(other), what="the typed folder")
    page.get_by_role("button", name="Compare", exact=True).click()
    page.get_by_text("A (x) against B (y)").first.wait_for(timeout=T_MS)  # the scatter
    assert len(analysis.comparison.sample_ids) == n  # one point per sample
    page.get_by_text(f"fixed by B: {len(fixed)}").first.wait_for(timeout=T_MS)
    _pick(page, "Comparison list", f"fixed by B (A fails, B passes) ({len(fixed)})")
    page.get_by_role("button", name="Open comparison list in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    assert _listed_ids(page, failures, len(fixed)) == fixed
    assert failures.folder_path == cli.resolve()  # A's rows: why A failed there
    _pick(page, "View", "Evaluation")
    _pick(page, "Comparison list", f"broken by B (A passes, B fails) ({len(broken)})")
    page.get_by_role("button", name="Open comparison list in Failures").click()
    wait_until(lambda: failures.folder_path == other.resolve(), what="B opened in the Failures view")
    assert _listed_ids(page, failures, len(broken)) == broken


class Confused:
    """The ground truth, except: view 0 of each step labels its target points as base, and view 1
    estimates the target 50 mm off (a translation error that the what-if removes)."""

    name = "confused"

    def __init__(self) -> None:
        from pvra_viz.predictors.oracle import GroundTruthPredictor

        self.gt = GroundTruthPredictor("confused", n_points=2000)

    def predict(self, sample) -> Prediction:
        p = self.gt.predict(sample)
        view = int(sample.id.rsplit("/", 1)[-1])
        if view == 0:
            p.role = np.where(p.role == roles.ROLE_TARGET, roles.ROLE_BASE, p.role).astype(p.role.dtype)
        if view == 1:
            p.T_cam_target = p.T_cam_target.copy()
            p.T_cam_target[:3, 3] += np.array([0.05, 0.0, 0.0])
        return p


def test_analysis_confusion_whatif_and_paired_lists_open_exactly_their_samples(app_factory, open_page, scored, tmp_path):
    app = app_factory(data=scored["data"])
    if not hasattr(app, "methods"):
        pytest.skip("the app has no method registry")
    app.methods.add(Confused(), "test: confused")
    page, session = open_page(app)
    _pick(page, "View", "Evaluation")
    panel = session.panels["Evaluation"]
    wait_until(lambda: "confused" in panel.method_boxes, what="the method's checkbox")
    page.get_by_role("checkbox", name="gt (ground-truth oracle)").check()
    input_for(page, "Output folder").fill(str(tmp_path / "confused_eval"))
    wait_until(lambda: panel.gt_box.value and panel.out_text.value.endswith("confused_eval"), what="the inputs")
    page.get_by_role("button", name="Run evaluation").click()
    page.get_by_text("Done (12 of 12 samples").wait_for(timeout=120000)
    rows = _rows(tmp_path / "confused_eval" / "samples.csv")
    view = lambda r: int(r["sample_id"].rsplit("/", 1)[-1])  # noqa: E731
    mislabelled = sorted(r["sample_id"] for r in rows if r["method"] == "confused" and view(r) == 0)
    shifted = sorted(r["sample_id"] for r in rows if r["method"] == "confused" and view(r) == 1)
    assert len(mislabelled) == len(shifted) == 4
    assert {r["sample_id"] for r in rows if r["method"] == "confused" and r["pass"] == "0"} == set(shifted)
    failures = session.panels["Failures"]

    # The confusion matrix as the page shows it: every target point of view 0 counted as base.
    n_target_as_base = sum(int(r["roles_target_as_base"]) for r in rows if r["method"] == "confused")
    assert n_target_as_base > 0
    methods = list(dict.fromkeys(r["method"] for r in rows))  # one matrix per method, in this order
    matrix = page.locator("table").filter(has_text="true \\ predicted").nth(methods.index("confused"))
    matrix.wait_for(timeout=T_MS)
    assert f"{n_target_as_base:,}" in matrix.inner_text()
    _pick(page, "Confusion cell", "confused: target as base (4)")
    page.get_by_role("button", name="Open confusion cell in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    assert _listed_ids(page, failures, 4) == mislabelled

    # What-if: the 50 mm shift is all translation; removing it from the target pose passes them.
    _pick(page, "View", "Evaluation")
    page.get_by_text("What-if, all steps: the failing samples each removal makes pass").wait_for(timeout=T_MS)
    _pick(page, "What-if cell", "confused: translation removed (target pose) (4)")
    page.get_by_role("button", name="Open what-if samples in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    assert _listed_ids(page, failures, 4) == shifted

    # The paired comparison: the oracle passes everywhere, so the shifted views are exactly where
    # they disagree (A and B in samples.csv's order of methods).
    _pick(page, "View", "Evaluation")
    if methods[0] == "confused":
        text, option = "fixed by B: 4", "confused -> gt: fixed by gt (4)"
    else:
        text, option = "broken by B: 4", "gt -> confused: broken by confused (4)"
    page.get_by_text(text).first.wait_for(timeout=T_MS)
    _pick(page, "Paired list", option)
    page.get_by_role("button", name="Open paired list in Failures").click()
    wait_until(lambda: session.view.value == "Failures", what="the Failures view")
    assert _listed_ids(page, failures, 4) == shifted
    assert {r.method for r in failures.shown} == {"confused"}  # the failing method's rows: why it failed
