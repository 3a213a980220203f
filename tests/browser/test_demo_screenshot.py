"""`python app.py` with no options: the demo kit, the built-in demo dataset and the demo
checkpoint, as a newcomer sees them. Also makes the README's screenshot:
PVRA_VIZ_SCREENSHOT=docs/screenshot.png."""

from __future__ import annotations

import os
import shutil

import cv2

from pvra_viz import roles
from tests.browser.helpers import hue_mask, wait_until


def test_default_app_shows_the_demo_dataset(app_factory, open_page, tmp_path):
    from pvra_viz.commands.app import load_methods

    app = app_factory()  # no --data: the built-in demo dataset, generated into the (test) cache
    load_methods(app, [], app.dataset("demo"), default_demo=True)  # as `python app.py` does
    page, session = open_page(app, width=1280, height=800)
    page.set_default_timeout(90_000)  # a first software-rendered frame on a busy 2-core machine takes long
    page.get_by_label("View").click()
    page.get_by_role("option", name="Dataset", exact=True).click()
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=120, what="the demo dataset's first sample")
    assert panel.dataset.layout == "6dapose" and panel.dataset.kit.name == "demo"
    assert len(panel.dataset) >= 4 * 4 and panel.dataset.steps == [1, 2, 3, 4]
    # The screenshot is the view as it opens: first sample, every layer as shipped, the camera at the sample's.
    assert all(box.value for box in panel.toggles.values())
    page.get_by_text("GT reprojection (target)").wait_for()
    # The demo checkpoint's solid boxes beside the dashed ground truth.
    wait_until(lambda: "pvra" in panel.predictions.results, timeout_s=120, what="the demo checkpoint's prediction")
    assert panel.predictions.results["pvra"].prediction.has_pose
    close = page.locator("button.mantine-Notification-closeButton")
    for i in range(close.count()):
        close.nth(0).click()
    session.client.get_render(200, 200)  # wait for a drawn frame
    shot = tmp_path / "screenshot.png"
    page.wait_for_timeout(800)
    page.screenshot(path=str(shot))
    img = cv2.imread(str(shot))[..., ::-1]
    scene = img[:, : int(img.shape[1] * 0.62)]  # left of the control panel
    assert hue_mask(scene, roles.TARGET_RGB, 8, 0.5, 0.6).sum() > 50
    assert hue_mask(scene, roles.BASE_RGB, 8, 0.5, 0.6).sum() > 50
    assert hue_mask(scene, roles.TARGET_BOX_RGB, 12).sum() > 20
    if os.environ.get("PVRA_VIZ_SCREENSHOT"):
        shutil.copy(shot, os.environ["PVRA_VIZ_SCREENSHOT"])
