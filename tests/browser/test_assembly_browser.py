"""The Assembly view in a real browser: role colours where the target and base are, and the
step slider moving the target colour from part to part."""

from __future__ import annotations

import numpy as np

from pvra_viz import geometry, roles
from tests.browser.helpers import hue_mask, input_for, look_at, project, render, set_slider, wait_until

H, W, FOV = 480, 640, 0.7


def _camera():
    return look_at(position=(0.22, -0.22, 0.17), target=(0.0, 0.0, 0.05))


def _projected_box(kit, part_name, camera) -> tuple[np.ndarray, np.ndarray]:
    part = kit.parts[part_name]
    corners = geometry.transform_points(part.T_root_part, part.bbox_corners)
    uv = project(corners, *camera, FOV, H, W)
    return uv.min(0), uv.max(0)


def _fraction_inside(mask: np.ndarray, box: tuple[np.ndarray, np.ndarray], margin_px: float = 4) -> float:
    v, u = np.nonzero(mask)
    lo, hi = box
    inside = (u >= lo[0] - margin_px) & (u <= hi[0] + margin_px) & (v >= lo[1] - margin_px) & (v <= hi[1] + margin_px)
    return float(inside.mean()) if len(u) else 0.0


def test_role_colours_follow_the_step_slider(app_factory, open_page):
    app = app_factory()
    kit = app.kit
    page, session = open_page(app)
    camera = _camera()

    img = render(session, H, W, camera, FOV)
    target = hue_mask(img, roles.TARGET_RGB)
    base = hue_mask(img, roles.BASE_RGB)
    # Step 1: the sun gear (target) on the motor (base). The motor fills much of the view.
    assert base.mean() > 0.03, f"base colour covers only {base.mean():.2%} of the view"
    assert target.mean() > 0.003, f"target colour covers only {target.mean():.2%} of the view"
    assert _fraction_inside(target, _projected_box(kit, "sun_gear", camera)) > 0.97
    assert _fraction_inside(base, _projected_box(kit, "Nema17", camera)) > 0.97
    v_step1 = np.nonzero(target)[0].mean()

    # A person drags the step slider to the last step: the cover becomes the target.
    set_slider(page, "Step", "End")
    panel = session.panels["Assembly"]
    wait_until(lambda: panel.step.value == 4, what="the step slider to reach 4")
    img = render(session, H, W, camera, FOV)
    target = hue_mask(img, roles.TARGET_RGB)
    assert target.mean() > 0.005
    assert _fraction_inside(target, _projected_box(kit, "cover", camera)) > 0.97
    assert np.nonzero(target)[0].mean() < v_step1 - 20, "the target colour did not move up to the cover"
    # ...and the sun gear is no longer orange: hardly any target pixels below the cover's box.
    cover_lo, cover_hi = _projected_box(kit, "cover", camera)
    below = target[int(cover_hi[1]) + 5:, :]
    assert below.sum() < 20
    # Lifting the target in the page raises the orange off its seat.
    v_seated = np.nonzero(target)[0].mean()
    set_slider(page, "Lift target (mm)", "End")
    wait_until(lambda: panel.lift_mm.value == 60, what="the lift slider")
    lifted = hue_mask(render(session, H, W, camera, FOV), roles.TARGET_RGB)
    assert np.nonzero(lifted)[0].mean() < v_seated - 15
    # The legend says so too.
    assert page.get_by_text("target: cover").is_visible()


def test_bad_kit_from_gui_is_a_notification_and_the_app_keeps_running(app_factory, open_page, tmp_path):
    app = app_factory()
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "units": "cm", "parts": [], "order": []}')
    page, session = open_page(app)
    input_for(page, "Kit").fill(str(bad))
    page.get_by_role("button", name="Open kit").click()
    page.get_by_text("Cannot open kit").wait_for(timeout=10000)
    assert page.get_by_text("field 'units'").first.is_visible()
    assert app.kit.name == "demo"
    # Still alive: a second tab connects and renders.
    page2, session2 = open_page(app)
    img = render(session2, 240, 320, look_at((0.22, -0.22, 0.17), (0, 0, 0.05)), FOV)
    assert hue_mask(img, roles.BASE_RGB).mean() > 0.01


def test_real_nema17_meshes_stand_assembled(app_factory, open_page, nema17_spec):
    """python app.py --kit <spec of the real Nema17 meshes>: the parts at their assembled poses."""
    app = app_factory(kit=nema17_spec)
    kit = app.kit
    page, session = open_page(app)
    session.panels["Assembly"].step.value = 4  # the cover onto the housing
    camera = look_at(position=(0.25, -0.25, 0.2), target=(0.0, 0.0, 0.05))
    img = render(session, H, W, camera, FOV)
    target = hue_mask(img, roles.TARGET_RGB)
    base = hue_mask(img, roles.BASE_RGB)
    assert target.mean() > 0.003 and base.mean() > 0.01
    assert _fraction_inside(target, _projected_box(kit, "cover", camera)) > 0.97
    assert _fraction_inside(base, _projected_box(kit, "housing", camera)) > 0.97
    # The housing sits below the cover: its blue lies lower in the image than the orange.
    assert np.nonzero(base)[0].mean() > np.nonzero(target)[0].mean()
    # Every part is named: a label in the scene, and a row of the parts table in the panel.
    labels = session.panels["Assembly"].labels
    assert all(labels[name].visible and labels[name].text == name for name in kit.order)
    for name in kit.order:
        assert page.get_by_role("cell", name=name, exact=True).is_visible(), name
    assert page.get_by_role("row", name="cover target").is_visible()
