"""The label check in the Failures view, in a real browser (issue 29.4): an evaluation whose
folder holds check-labels' labels.csv opens with it; the row of the sample whose label is wrong
says so, the *Labels* filter keeps it alone, its details list the suspect pose, and *Correct the
label in Annotate* opens its image in the Annotate view on that part. There Snap corrects it and
Save writes the correction beside the dataset's scene_gt.json, which stays as it was."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from pvra_viz.metrics.mssd import mssd_m
from tests.browser.helpers import wait_until
from tests.datasets.conftest import nema17_bop, nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[2]
T_MS = 60_000
SHIFT_MM = 12.0


def _pick(page, label: str, option: str, tries: int = 3) -> None:
    """Choose a dropdown's option. The list can close under the pointer when the panel above it
    re-renders (the view drawing its first row), so a list that is gone is opened again."""
    for k in range(tries):
        select = page.get_by_label(label, exact=True)
        select.scroll_into_view_if_needed()
        select.click()
        try:
            page.get_by_role("option", name=option, exact=True).click(timeout=10_000)
            return
        except Exception:
            if k == tries - 1:
                raise


def test_a_wrong_label_found_in_failures_and_corrected_in_annotate(app_factory, open_page, nema17_bop, tmp_path):  # noqa: F811
    from pvra_viz.annotation.check_labels import check_sample, labels_csv
    from pvra_viz.annotation.snap import Snapper
    from pvra_viz.datasets import open_dataset

    data = tmp_path / "data"
    shutil.copytree(nema17_bop, data)
    scene = data / "train" / "000003"
    gt = json.loads((scene / "scene_gt.json").read_text())
    truth = json.loads(json.dumps(gt))
    next(e for e in gt["0"] if e["obj_id"] == 3)["cam_t_m2c"][0] += SHIFT_MM  # image 0's housing (the base)
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    labels_bytes = (scene / "scene_gt.json").read_bytes()
    evaluation = tmp_path / "eval"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(data), "--pred", "gt", "--out",
                        str(evaluation), "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    # check-labels' labels.csv for two samples of step 3 (the command on the whole set is tested on its own).
    dataset = open_dataset(data)
    snapper, casters, checks = Snapper(), {}, []
    for index in range(2):
        checks += check_sample(dataset.sample(3, index), snapper, casters)
    (evaluation / "labels").mkdir()
    (evaluation / "labels" / "labels.csv").write_text(labels_csv(sorted(checks, key=lambda c: -c.suspicion)))

    app = app_factory(data=data, annotate_data=data)
    page, session = open_page(app)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Failures")
    failures = session.panels["Failures"]
    failures.path.value = str(evaluation)
    page.get_by_role("button", name="Open evaluation").click()
    wait_until(lambda: failures.labels.by_sample, timeout_s=30, what="the label check found beside samples.csv")
    page.get_by_text("label? ", exact=False).first.wait_for()  # the wrong label's row says so
    flagged_rows = page.get_by_role("button", name="label?")
    assert flagged_rows.count() == 1 and "000003/000000" in flagged_rows.first.inner_text()

    page.get_by_text("Label check", exact=True).click()  # the folder opens
    _pick(page, "Labels", "flagged")
    wait_until(lambda: [r.sample_id for r in failures.shown] == ["000003/000000"], what="only the flagged sample")
    flagged_rows.first.click()
    page.get_by_text("Label check (Snap from the label", exact=False).first.wait_for()
    assert page.get_by_role("cell", name="housing").count() >= 1
    page.get_by_role("button", name="Correct the label in Annotate").click()

    annotate = session.panels["Annotate"]
    wait_until(lambda: session.view.value == "Annotate" and annotate.frame is not None
               and annotate.frame.id == "000003/000000", timeout_s=60, what="the sample's image in Annotate")
    assert annotate.part.value == "housing"
    page.get_by_role("cell", name="loaded").first.wait_for()  # the dataset's labels, as they are
    page.get_by_role("button", name="Snap").click()
    store = app.poses.get(annotate.frame.scene)
    wait_until(lambda: store.pose(0, "housing").source == "snapped", timeout_s=60, what="the housing snapped")
    true = next(e for e in truth["0"] if e["obj_id"] == 3)
    T_true = np.eye(4)
    T_true[:3, :3] = np.reshape(true["cam_R_m2c"], (3, 3))
    T_true[:3, 3] = np.asarray(true["cam_t_m2c"]) / 1000.0
    part = annotate.recording.kit.parts["housing"]
    assert mssd_m(part, store.pose(0, "housing").T, T_true) < 0.25 * SHIFT_MM / 1000.0  # most of the shift undone
    page.get_by_role("button", name="Save scene_gt.json").click()
    written = scene / "scene_gt.annotated.json"
    wait_until(written.is_file, timeout_s=30, what="the correction beside scene_gt.json")
    assert hashlib.sha256((scene / "scene_gt.json").read_bytes()).digest() == hashlib.sha256(labels_bytes).digest()
    corrected = next(e for e in json.loads(written.read_text())["0"] if e["obj_id"] == 3)
    assert abs(corrected["cam_t_m2c"][0] - true["cam_t_m2c"][0]) < 0.25 * SHIFT_MM
