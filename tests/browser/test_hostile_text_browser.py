"""Issue 27.1 in a real browser: strings from files and from the page are shown as text in every
view, never as markup. The same hostile strings (an iframe ``srcdoc`` with script, ``<img
onerror>``, a ``javascript:`` link, markdown link and image syntax, an autolink, table pipes, a
very long line) go into everything a user opens: an evaluation folder's samples.csv (method,
sample id, failure), report.json (method spec), triage.json (tags, note), a dataset folder's name,
a kit's name and part names, a path typed into a field, a checkpoint that does not load. Every
element the page makes is watched from its first frame (a MutationObserver installed before the
app's own script): none may carry the marker in an attribute, no script may run, and the text
itself must be on the page."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.browser.helpers import input_for, wait_until

ROOT = Path(__file__).resolve().parents[2]
NEMA17 = ROOT.parent / "shared" / "cad" / "nema17"
T_MS = 60_000
MARK = "pvraxss"  # every hostile string carries it in what would become an attribute
HOSTILE = (f'<img src=x onerror="window.__{MARK}=1" data-{MARK}=1>'
           f'<iframe srcdoc="<script>parent.__{MARK}=2</script>" data-{MARK}=1></iframe>'
           f" [{MARK} link](javascript:window.__{MARK}=3) ![{MARK}](http://127.0.0.1:9/{MARK}.png)"
           f" www.{MARK}.example | cell | `tick` *em*")
HOSTILE_NAME = f'<img src=x onerror="window.__{MARK}=4" data-{MARK}=1>'  # also a folder's name (no slash)
LONG_LINE = f"{MARK}-" * 1500
FORMULA = '=HYPERLINK("http://127.0.0.1:9/pvraxss","open me")'  # runs when the CSV is opened in a spreadsheet

# Records what the page makes, before the app's own code runs: any element whose attributes
# carry the marker, any script's effect (window.__pvraxss), the title.
WATCH = """
window.__made = [];
new MutationObserver((records) => {
  for (const r of records) for (const node of r.addedNodes) {
    if (node.nodeType !== 1) continue;
    for (const el of [node, ...node.querySelectorAll('*')]) {
      for (const a of el.attributes) {
        // The marker as an attribute's name, or in an attribute that loads or runs something. (An
        // input's value or an option's label holding the text is text, as it should be.)
        const loads = /^(on|src|href|srcdoc|action|formaction|style|xlink:href|poster|data$)/.test(a.name);
        if (a.name.includes("%(mark)s") || (loads && a.value.includes("%(mark)s"))) window.__made.push(el.tagName + " " + a.name + " " + el.outerHTML.slice(0, 300));
      }
    }
  }
}).observe(document, {childList: true, subtree: true});
""" % {"mark": MARK}


def watched_tab(app, browser):
    """(context, page, session) of a tab on ``app`` with the watch installed before the app's code."""
    context = browser.new_context(viewport={"width": 1100, "height": 760})
    context.add_init_script(WATCH)
    page = context.new_page()
    page.set_default_timeout(T_MS)
    before = set(app.sessions)
    page.goto(f"{app.url}/?fixedDpr=1")
    session = wait_until(lambda: [app.sessions[k] for k in set(app.sessions) - before], timeout_s=30,
                         what="the tab's session")[0]
    return context, page, session


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def assert_nothing_made(page, where: str) -> None:
    made = page.evaluate("window.__made")
    ran = page.evaluate(f"window.__{MARK} === undefined ? null : window.__{MARK}")
    frames = page.evaluate("document.querySelectorAll('iframe').length")
    assert not made and ran is None and frames == 0, f"{where}: elements {made[:5]}, script ran: {ran}, iframes: {frames}"


def shown_as_text(page, text: str) -> None:
    page.get_by_text(text, exact=False).first.wait_for(timeout=T_MS)


@pytest.fixture(scope="module")
def hostile_evaluation(tmp_path_factory) -> dict:
    """A dataset in a folder with a hostile name, evaluated, then every text field of the output
    made hostile as a colleague's shared folder could be."""
    base = tmp_path_factory.mktemp("hostile")
    data = base / HOSTILE_NAME
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                    "--views-per-step", "1", "--width", "160", "--height", "120", "--seed", "3", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    out = base / "evaluation"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(data), "--pred", "gt", "--out", str(out),
                        "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    method = f"gt {HOSTILE_NAME}"
    with open(out / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for i, row in enumerate(rows):
        row["method"] = method
        row["failure"] = HOSTILE if i == 0 else FORMULA if i == 2 else LONG_LINE
        row["e_step"] = "" if i < 3 else row["e_step"]  # no pose: listed first, with the failure in the label
    rows[1]["sample_id"] = HOSTILE_NAME
    with open(out / "samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    report = json.loads((out / "report.json").read_text())
    report["methods"][0].update(name=method, spec=HOSTILE)
    (out / "report.json").write_text(json.dumps(report))
    (out / "triage.json").write_text(json.dumps({"version": 1, "samples": {
        rows[0]["sample_id"]: {"tags": [HOSTILE_NAME], "note": HOSTILE}}}))
    (out / "manifest.json").unlink(missing_ok=True)  # a hand-edited folder: the app opens it all the same
    return {"data": data, "out": out, "first": rows[0]["sample_id"], "method": method}


def test_files_of_a_shared_evaluation_show_as_text_in_every_view(app_factory, browser, hostile_evaluation):
    app = app_factory(data=str(hostile_evaluation["data"]), evaluation_dir=str(hostile_evaluation["out"]))
    context, page, session = watched_tab(app, browser)
    try:
        title = page.title()

        # Failures: the rows (method, failure, tag in the label), the selected row's table, the note.
        _pick(page, "View", "Failures")
        failures = session.panels["Failures"]
        wait_until(lambda: failures.rows, timeout_s=60, what="the evaluation's rows")
        shown_as_text(page, HOSTILE_NAME)  # the method in the summary and the rows
        failures.click_row(0)
        shown_as_text(page, "[pvraxss link](javascript:")
        shown_as_text(page, "www.pvraxss.example | cell | `tick` *em*")
        assert_nothing_made(page, "Failures, the first row")
        row_with_long_failure = next(k for k, r in enumerate(failures.shown) if r.failure == LONG_LINE)
        failures.click_row(row_with_long_failure)
        shown_as_text(page, "more characters)")  # the long line is cut, and says so
        hostile_id = next(k for k, r in enumerate(failures.shown) if r.sample_id == HOSTILE_NAME)
        failures.click_row(hostile_id)  # its sample cannot be found in the dataset: an error quoting the id
        wait_until(lambda: "Cannot show" in failures.scene_status.content or "ground truth only" in
                   failures.scene_status.content, timeout_s=60, what="the scene's message about the id")
        assert_nothing_made(page, "Failures, the row with a hostile id")

        # Export: a cell that a spreadsheet would run as a formula is quoted (OWASP), the rest as they are.
        with page.expect_download(timeout=T_MS) as download:
            page.get_by_role("button", name="Export CSV of these sample ids").click()
        with open(download.value.path(), newline="") as f:
            exported = list(csv.DictReader(f))
        assert "'" + FORMULA in [r["failure"] for r in exported]
        assert HOSTILE in [r["failure"] for r in exported] and HOSTILE_NAME in [r["sample_id"] for r in exported]

        # Evaluation: the report (method, spec, dataset path), the analysis tables.
        _pick(page, "View", "Evaluation")
        evaluation = session.panels["Evaluation"]
        evaluation.load(str(hostile_evaluation["out"]))
        wait_until(lambda: evaluation.report.content, timeout_s=60, what="the report")
        shown_as_text(page, "javascript:window.__pvraxss=3")  # the spec, as text
        assert_nothing_made(page, "Evaluation")
        # GFM links anything shaped like an address: the table's own "Step Acc@0.15d" must stay text.
        page.get_by_text("Step Acc", exact=False).first.wait_for()
        assert page.locator('a[href^="mailto:"]').count() == 0

        # Dataset: the folder's hostile name in the info line; a hostile path typed that does not
        # exist; a checkpoint typed that cannot load.
        _pick(page, "View", "Dataset")
        dataset = session.panels["Dataset"]
        wait_until(lambda: dataset.dataset is not None, timeout_s=60, what="the dataset")
        shown_as_text(page, HOSTILE_NAME)
        dataset.open(str(hostile_evaluation["data"] / HOSTILE))
        wait_until(lambda: "Cannot open" in dataset.dataset_info.content, timeout_s=30, what="the error")
        input_for(page, "Method").fill(f"/nowhere/{HOSTILE_NAME}.pt")
        page.get_by_role("button", name="Load method").click()
        page.get_by_text("Cannot load method").first.wait_for()
        assert_nothing_made(page, "Dataset")
        assert page.title() == title
    finally:
        context.close()


def test_a_kit_with_hostile_names_shows_them_as_text(app_factory, browser, tmp_path):
    if not (NEMA17 / "Nema17.ply").is_file():
        pytest.skip("the real Nema17 meshes (../shared/cad/nema17) are not here")
    motor, gear = f"motor {HOSTILE_NAME}", "gear [x](javascript:alert(1))"
    kit = {"name": f"kit {HOSTILE_NAME}", "units": "m",
           "parts": [{"name": motor, "mesh": str(NEMA17 / "Nema17.ply")}, {"name": gear, "mesh": str(NEMA17 / "sun_gear.ply")}],
           "order": [motor, gear], "assembled": {gear: {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 58.5]}}}
    (tmp_path / "kit.json").write_text(json.dumps(kit))
    app = app_factory()
    context, page, session = watched_tab(app, browser)
    try:
        session.open_kit(str(tmp_path / "kit.json"))
        assembly = session.panels["Assembly"]
        wait_until(lambda: "kit" in assembly.kit_info.content, timeout_s=60, what="the kit's line")
        shown_as_text(page, f"kit {HOSTILE_NAME}")
        shown_as_text(page, gear)
        assert_nothing_made(page, "Assembly")
        _pick(page, "View", "Keypoints")
        keypoints = session.panels["Keypoints"]
        wait_until(lambda: keypoints.status.content, timeout_s=60, what="the Keypoints view's status")
        shown_as_text(page, HOSTILE_NAME)  # the kit / part line, or the error naming the unsafe name
        assert_nothing_made(page, "Keypoints")
    finally:
        context.close()


def test_the_watch_sees_markup_when_text_is_not_escaped(app_factory, browser):
    """The detector itself: the same string put into markdown unescaped makes elements it reports
    (so the tests above would fail with the escaping helper removed)."""
    app = app_factory()
    context, page, session = watched_tab(app, browser)
    try:
        session.panels["Assembly"].kit_info.content = HOSTILE
        wait_until(lambda: page.evaluate("window.__made.length") > 0, timeout_s=30, what="the watch to see markup")
        made = " ".join(page.evaluate("window.__made"))
        assert re.search(r"IMG|IFRAME", made), made
    finally:
        context.close()
