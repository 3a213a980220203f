"""The Failures view walked in a real browser (issue 17 items 1 and 6): the start-up background
evaluation (progress, Stop), the view's own 3D area with Next / Previous failure, filter_to (the
Evaluation view's plots open exactly their samples so), the pose-error columns of the clicked
row and a range filter on one of them; and the Dataset view's Frame target."""

from __future__ import annotations

import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pvra_viz import roles, triage
from tests.browser.helpers import BrowserCamera, hue_mask, input_for, render, wait_until
from tests.viewer.perturbed_predictor import PerturbedPredictor

ROOT = Path(__file__).resolve().parents[2]
RH, RW = 480, 640


@pytest.fixture
def annotations(tmp_path) -> Path:
    root = tmp_path / "annotations"
    shutil.copytree(ROOT / "annotations" / "demo", root / "demo")
    return root


@pytest.fixture
def open_page(open_page):
    def open_(app, *args, **kwargs):
        page, session = open_page(app, *args, **kwargs)
        page.set_default_timeout(60_000)  # software WebGL on 2 busy cores
        return page, session
    return open_


class SlowPredictor(PerturbedPredictor):
    """The perturbed predictor, held back: each prediction waits for a pass from
    :meth:`let_through` (so a test sees the run, and a Stop lands while it is running)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._passes = threading.Semaphore(0)

    def let_through(self, n: int) -> None:
        for _ in range(n):
            self._passes.release()

    def predict(self, sample):
        self._passes.acquire(timeout=60)
        return super().predict(sample)


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def _app(app_factory, small_dataset, annotations, tmp_path, predictor=None):
    app = app_factory(data=small_dataset, annotations_root=annotations)
    app.evaluations_root = tmp_path / "evaluations"
    app.methods.add(predictor or PerturbedPredictor(annotations_root=annotations), "test")
    return app


def _evaluated(app, small_dataset):
    """The start-up evaluation as `python app.py` runs it, to its end."""
    from pvra_viz.viewer.evaluation.auto_evaluate import start_auto_evaluation

    job = start_auto_evaluation(app, app.dataset(str(small_dataset)))
    job.thread.join(timeout=300)
    assert job.state == "done", (job.state, job.error)
    return job


def _row_buttons(page) -> list[str]:
    return [t.strip() for t in page.get_by_role("button", name=re.compile(r"^\d+\. ")).all_inner_texts()]


def _at_framing(browser_camera, framer) -> bool:
    """The browser has reported its camera at the framing (the handle moves before the browser),
    and the app knows it (its placer no longer sends the framing again)."""
    f = framer.framing
    return f is not None and browser_camera.at(f.position) and browser_camera.placer.confirmed(f)


def _scene_shows(session, reported, scene, row) -> np.ndarray:
    """Wait until the Failures view's 3D area has drawn ``row`` and the browser has moved its
    camera there, and return the tab's picture."""
    wait_until(lambda: scene.row is row and scene.sample is not None and scene.sample.id == row.sample_id,
               timeout_s=60, what=f"{row.sample_id} in the Failures view's 3D area")
    f = scene.framing
    wait_until(lambda: reported.at(f.position) and reported.placer.confirmed(f),
               timeout_s=60, what=f"the browser's camera at the sample's framing {f.position} (it said {reported.position})")
    cam = session.client.camera
    return render(session, RH, RW, (np.asarray(cam.wxyz), np.asarray(cam.position)), float(cam.fov))


def test_start_up_evaluation_says_its_progress_and_stops(app_factory, open_page, small_dataset, annotations, tmp_path):
    from pvra_viz.viewer.evaluation.auto_evaluate import start_auto_evaluation

    slow = SlowPredictor(annotations_root=annotations)
    app = _app(app_factory, small_dataset, annotations, tmp_path, slow)
    page, session = open_page(app)
    _pick(page, "View", "Failures")
    job = start_auto_evaluation(app, app.dataset(str(small_dataset)))
    page.get_by_text(re.compile(r"Evaluating perturbed on .* in the background")).wait_for()
    slow.let_through(2)  # two samples, then the run waits on the third until the Stop is in
    wait_until(lambda: job.done >= 2, timeout_s=120, what="two samples scored")
    page.get_by_role("button", name="Stop the background evaluation").click()
    failures = session.panels["Failures"]
    wait_until(lambda: failures.auto_stop.disabled, timeout_s=60, what="the Stop button pressed")  # after job.stop()
    slow.let_through(job.total)  # the waiting sample goes on; the run ends after it
    job.thread.join(timeout=120)
    assert job.state == "stopped" and 2 <= job.done < job.total, (job.state, job.done, job.total)
    # What it scored is written and open: the Failures view lists those rows.
    panel = session.panels["Failures"]
    wait_until(lambda: panel.folder_path is not None, timeout_s=30, what="the stopped run's rows")
    assert panel.folder_path == job.out_dir.resolve() and job.out_dir.is_relative_to(app.evaluations_root)
    rows = triage.read_samples_csv(job.out_dir / "samples.csv")
    assert len(rows) == job.done
    page.get_by_text(re.compile(r"stopped early")).wait_for()
    wait_until(lambda: len(_row_buttons(page)) == len(rows), what="one button per scored row")


def test_next_and_previous_failure_walk_the_list_in_the_view(app_factory, open_page, small_dataset, annotations,
                                                            tmp_path):
    app = _app(app_factory, small_dataset, annotations, tmp_path)
    _evaluated(app, small_dataset)
    page, session = open_page(app)
    reported = BrowserCamera(session)  # where the browser says its camera is
    _pick(page, "View", "Failures")
    panel = session.panels["Failures"]
    wait_until(lambda: panel.shown, timeout_s=60, what="the rows")
    failing = [r for r in panel.shown if not r.passed]
    assert len(failing) >= 2
    # The view opens on its worst row, drawn in its own 3D area: the target's points in view.
    img = _scene_shows(session, reported, panel.scene, failing[0])
    assert hue_mask(img, roles.TARGET_RGB, 8, 0.5, 0.6).sum() > 200
    assert hue_mask(img, roles.BASE_RGB, 8, 0.5, 0.6).sum() > 200
    assert panel.scene.label.visible and panel.scene.label.text.startswith("perturbed: e_step")
    page.get_by_role("button", name="Next failure").click()
    wait_until(lambda: panel.selected is failing[1], what="the second failure selected")
    _scene_shows(session, reported, panel.scene, failing[1])
    assert session.view.value == "Failures"  # walked without leaving the view
    page.get_by_text(f"**`{failing[1].sample_id}`**".strip("*`")).first.wait_for()
    page.get_by_role("button", name="Previous failure").click()
    wait_until(lambda: panel.selected is failing[0], what="back to the first failure")
    _scene_shows(session, reported, panel.scene, failing[0])
    assert panel.prev_failure.disabled  # nothing before the worst
    # The solid predicted boxes arrive beside the dashed ground truth.
    wait_until(lambda: (0, "target") in panel.scene.predictions.boxes, timeout_s=60, what="the method's boxes")


def test_filter_to_shows_exactly_the_given_rows(app_factory, open_page, small_dataset, annotations, tmp_path):
    app = _app(app_factory, small_dataset, annotations, tmp_path)
    _evaluated(app, small_dataset)
    page, session = open_page(app)
    panel = session.panels["Failures"]
    wait_until(lambda: panel.rows, timeout_s=60, what="the rows")
    assert session.view.value != "Failures"
    chosen = [("perturbed", panel.rows[-1].sample_id), ("perturbed", panel.rows[0].sample_id)]
    panel.filter_to(chosen, "histogram bin 0.30-0.35")
    wait_until(lambda: session.view.value == "Failures", what="the switch to the Failures view")
    page.get_by_text("histogram bin 0.30-0.35").first.wait_for()
    wait_until(lambda: len(_row_buttons(page)) == 2, what="exactly two rows")
    ids = {re.match(r"\d+\. (\S+)", t).group(1) for t in _row_buttons(page)}
    assert ids == {sid for _, sid in chosen}
    page.get_by_role("button", name="Show all rows again").click()
    n = sum(1 for r in panel.rows if r.method == "perturbed")
    wait_until(lambda: len(panel.shown) == n, what="every row again")


def test_pose_error_columns_of_the_row_and_a_range_filter_on_one(app_factory, open_page, small_dataset, annotations,
                                                                 tmp_path):
    app = _app(app_factory, small_dataset, annotations, tmp_path)
    job = _evaluated(app, small_dataset)
    rows = triage.read_samples_csv(job.out_dir / "samples.csv")
    page, session = open_page(app)
    _pick(page, "View", "Failures")
    panel = session.panels["Failures"]
    wait_until(lambda: panel.selected is not None, timeout_s=60, what="the worst row selected")
    row = panel.selected
    assert row.target_depth_mm is not None and row.target_tilt_deg is not None
    page.get_by_text("depth T / A").wait_for()
    page.get_by_text(f"{row.target_depth_mm:.2f} / ").first.wait_for()
    # A range filter on a column: the rows at or above the median tilt of the target pose.
    column = "target_tilt_deg"
    values = sorted(r.target_tilt_deg for r in rows if r.method == "perturbed" and r.target_tilt_deg is not None)
    threshold = values[len(values) // 2]
    _pick(page, "Column", column)
    box = input_for(page, "Column range")
    box.fill(f"{threshold}-")
    box.press("Enter")
    expected = {r.sample_id for r in rows if r.method == "perturbed" and r.target_tilt_deg is not None
                and r.target_tilt_deg >= threshold}
    wait_until(lambda: {r.sample_id for r in panel.shown} == expected, what=f"the rows with {column} >= {threshold}")
    wait_until(lambda: len(_row_buttons(page)) == min(len(expected), 12), what="their buttons")
    box.fill("9-3")
    box.press("Enter")
    page.get_by_text(f"{column} range '9-3': the minimum is above the maximum").wait_for()


def test_dataset_view_frame_target_and_the_caption_label(app_factory, open_page, small_dataset, annotations, tmp_path):
    from tests.browser.helpers import look_at

    app = _app(app_factory, small_dataset, annotations, tmp_path)
    page, session = open_page(app)
    reported = BrowserCamera(session)  # where the browser says its camera is
    _pick(page, "View", "Dataset")
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=60, what="the first sample")
    cam = session.client.camera
    wait_until(lambda: _at_framing(reported, panel.framer),
               timeout_s=60, what="the framed camera")
    first = panel.framer.framing
    # The method's caption as a scene label beside its boxes.
    wait_until(lambda: 0 in panel.predictions.layers.captions and panel.predictions.layers.captions[0].visible,
               timeout_s=60, what="the caption label")
    assert re.match(r"perturbed: e_step \d\.\d{3} (pass|fail)$", panel.predictions.layers.captions[0].text)
    # Next without touching the camera: framed on the new sample's parts.
    page.get_by_role("button", name="Next", exact=True).click()
    wait_until(lambda: panel.shown.index == 1 and panel.framer.framing is not first, what="the next sample framed")
    wait_until(lambda: _at_framing(reported, panel.framer),
               timeout_s=60, what="the camera there")
    second = panel.framer.framing
    assert np.linalg.norm(second.position - first.position) > 1e-3  # another sample, another framing
    # The user moves the camera: Next keeps it; Frame target brings the framing back.
    wxyz, position = look_at((0.05, -0.3, 0.1), second.look_at, up=(0.0, -1.0, 0.0))
    cam.position, cam.wxyz = position, wxyz
    wait_until(lambda: not panel.framer.follow, timeout_s=60, what="the user's move noticed")
    page.get_by_role("button", name="Next", exact=True).click()
    wait_until(lambda: panel.shown.index == 2, what="the third sample")
    time.sleep(0.5)
    assert np.linalg.norm(np.asarray(cam.position) - position) < 1e-3  # where the user put it
    page.get_by_role("button", name="Frame target").click()
    wait_until(lambda: panel.framer.follow and _at_framing(reported, panel.framer),
               timeout_s=60, what="the camera framed on the third sample")
    assert np.linalg.norm(panel.framer.framing.position - second.position) > 1e-3
    assert panel.framer.follow

