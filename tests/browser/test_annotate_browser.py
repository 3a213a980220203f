"""The Annotate view in a real browser (issue 29.2): a capture imported by ``pvra-viz import-frames``
opens on its first frame; the base is dropped by a click on its points, snapped, the parts
assembled at the step placed on it; undo takes one edit back; Save writes scene_gt.json, which
gt-info and the BOP reader then take."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pvra_viz import roles
from pvra_viz.metrics.mssd import mssd_m
from tests.annotation.capture import import_capture, moving_camera, true_pose  # noqa: F401  (a fixture)
from tests.browser.helpers import hue_mask, project, render, set_slider, wait_until
from tests.browser.test_view_defaults import _keep_page
from tests.datasets.conftest import nema17_bop, nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[2]
W, H = 1100, 760
T_MS = 60_000


@pytest.fixture
def capture(nema17_bop, tmp_path):  # noqa: F811
    """Step 3 of the Nema17 fixture recorded and imported: frames, a camera file, no poses."""
    return import_capture(nema17_bop, tmp_path)


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def _pixel_of(session, point) -> tuple[int, int]:
    cam = session.client.camera
    uv = project(np.asarray(point, float)[None], cam.wxyz, cam.position, cam.fov, H, W)[0]
    return int(round(uv[0])), int(round(uv[1]))


def test_annotate_a_captured_frame_from_a_click(app_factory, open_page, capture):
    app = app_factory(annotate_data=capture["out"])
    page, session = open_page(app, W, H)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Annotate")
    panel = session.panels["Annotate"]
    wait_until(lambda: panel.frame is not None, timeout_s=60, what="the capture's first frame")
    kit = panel.recording.kit
    assert panel.frame.step == 3 and panel.part.value == "carrier"  # the step's target first
    page.get_by_text("No part placed in this frame yet", exact=False).first.wait_for()
    wait_until(lambda: session.camera_placer.confirmed()
               and np.allclose(session.client.camera.position, 0.0, atol=1e-3), timeout_s=60,
               what="the browser's camera at the frame's")
    # Untouched: the frame's points seen from its camera (the panel floats on the right).
    untouched = render(session, H, W, (session.client.camera.wxyz, session.client.camera.position),
                       session.client.camera.fov)
    assert (untouched[:, : W // 2].astype(int).sum(-1) < 600).mean() > 0.2, "the frame's points are not drawn"

    # The base: a click on its points drops it there, Snap fits it.
    _pick(page, "Part", "housing")
    wait_until(lambda: panel.part.value == "housing", what="the part chosen")
    T_true = true_pose(capture, kit, panel.frame.image, "housing")
    part = kit.parts["housing"]
    centre = T_true[:3, :3] @ part.mesh.bounding_box.centroid + T_true[:3, 3]
    page.get_by_role("button", name="Place on click").click()
    wait_until(lambda: panel._placing, what="placing armed")
    session.client.get_render(48, 64, transport_format="jpeg", timeout=60)  # the browser has the click callback
    u, v = _pixel_of(session, centre)
    assert 0 < u < W * 0.7 and 0 < v < H
    page.mouse.click(u, v)
    store, scene = app.poses, panel.frame.scene
    wait_until(lambda: store.get(scene).pose(panel.frame.image, "housing") is not None, timeout_s=30,
               what="the dropped housing")
    dropped = store.get(scene).pose(panel.frame.image, "housing")
    assert dropped.source == "manual" and np.linalg.norm(dropped.T[:3, 3] - T_true[:3, 3]) < 0.05
    page.get_by_role("button", name="Snap").click()
    wait_until(lambda: store.get(scene).pose(panel.frame.image, "housing").source == "snapped", timeout_s=60,
               what="the snapped housing")
    snapped = store.get(scene).pose(panel.frame.image, "housing")
    assert mssd_m(part, snapped.T, T_true) <= 0.02 * part.diameter_m
    page.get_by_text("depth agrees", exact=False).first.wait_for()
    assert panel.quality["housing"].agreement > 0.8

    # Assembly-aware: the parts assembled before step 3 stand on it, snapped as one.
    page.get_by_role("button", name="Place assembled on the base").click()
    wait_until(lambda: all(getattr(store.get(scene).pose(panel.frame.image, n), "source", None) == "placed"
                           for n in ("Nema17", "sun_gear", "housing")), timeout_s=60, what="the assembled parts placed")
    for name in ("Nema17", "sun_gear"):
        placed = store.get(scene).pose(panel.frame.image, name)
        assert placed.source == "placed"
        error = mssd_m(kit.parts[name], placed.T, true_pose(capture, kit, panel.frame.image, name))
        assert error <= 0.05 * kit.parts[name].diameter_m, (name, error)
    # Where the base stands, the points its pose agrees with turn its blue.
    img = render(session, H, W, (session.client.camera.wxyz, session.client.camera.position), session.client.camera.fov)
    box = (slice(max(v - 15, 0), v + 15), slice(max(u - 15, 0), u + 15))
    blue = hue_mask(img, roles.BASE_RGB, hue_tol_deg=20, min_sat=0.15)[box].mean()
    assert blue > hue_mask(untouched, roles.BASE_RGB, hue_tol_deg=20, min_sat=0.15)[box].mean() + 0.3, blue

    _keep_page(page, "annotate_page")  # docs/annotate.png: the parts placed, the meter beside them

    # Undo takes back the last edit (the housing's correction in the group), redo puts it back.
    last = store.get(scene).undo[-1]
    page.get_by_role("button", name="Undo").click()
    wait_until(lambda: store.get(scene).redo and store.get(scene).redo[-1] is last, what="the undo")
    page.get_by_role("button", name="Redo").click()
    wait_until(lambda: not store.get(scene).redo, what="the redo")
    assert (scene / ".pvra-viz-annotate.draft.json").is_file()

    # Save: scene_gt.json (import-frames' empty one is replaced); gt-info and the reader take it.
    page.get_by_role("button", name="Save scene_gt.json").click()
    wait_until(lambda: json.loads((scene / "scene_gt.json").read_text()), timeout_s=30, what="scene_gt.json saved")
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "gt-info", str(capture["out"]), "--quiet"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    from pvra_viz.datasets import open_dataset

    sample = open_dataset(capture["out"]).sample(3, panel.frame.image)
    assert set(sample.T_cam_part) == {"Nema17", "sun_gear", "housing"}
    assert (sample.labels == kit.order.index("housing") + 1).sum() > 50


def test_propagate_from_the_page_and_go_to_the_flagged_image(app_factory, open_page, moving_camera, tmp_path):  # noqa: F811
    """The first image annotated, *Propagate to the scene* in the page carries its poses to the
    scene's other images; the one whose recorded camera pose is 4 cm off is flagged, and *Next
    flagged image* shows it with the reason in its meter."""
    from tests.annotation.capture import unannotated_copy

    step = 3
    root, truth = unannotated_copy(moving_camera, tmp_path, step)
    scene_dir = root / "train" / f"{step:06d}"
    cams = json.loads((scene_dir / "scene_camera.json").read_text())
    images = sorted(int(k) for k in cams)
    bad = images[2]
    cams[str(bad)]["cam_t_w2c"][0] -= 40.0
    (scene_dir / "scene_camera.json").write_text(json.dumps(cams))
    app = app_factory(annotate_data=root)
    page, session = open_page(app, W, H)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Annotate")
    panel = session.panels["Annotate"]
    wait_until(lambda: panel.frame is not None, timeout_s=60, what="the capture's first frame")
    panel.step.value = step  # the scene of step 3 (a slider the first test does not need)
    wait_until(lambda: panel.frame.step == step, timeout_s=60, what="step 3's first image")
    for part, T in truth[images[0]].items():  # the first image as an annotator left it
        app.poses.set_pose(panel.frame.scene, images[0], part, T, "snapped")
    page.get_by_role("cell", name="snapped").first.wait_for()
    page.get_by_role("button", name="Propagate to the scene").click()
    page.get_by_text("flagged for a look", exact=False).first.wait_for()  # the notification
    store = app.poses.get(panel.frame.scene)
    assert all(store.pose(im, p) is not None for im in images[1:] for p in truth[images[0]])
    assert panel.flagged == [(step, bad)]
    page.get_by_role("button", name="Next flagged image").click()
    wait_until(lambda: panel.frame.image == bad, timeout_s=30, what="the flagged image shown")
    page.get_by_text("flagged for a look: the depth agrees", exact=False).first.wait_for()
    assert page.get_by_role("cell", name="propagated").count() == len(truth[images[0]])


def test_type_a_pose_and_nudge_it_from_the_page(app_factory, open_page, capture):
    """The *Pose (camera frame)* folder: the typed fields show the chosen part's pose; *Set pose*
    puts it exactly there; *Move* +x shifts it by *Nudge (mm)* along the camera's x; *Turn* +z
    turns it by *Nudge (deg)* about the camera's z through its centre; each is one undoable edit.
    Then *From the previous frame* carries the pose to the next image and snaps it there."""
    from scipy.spatial.transform import Rotation

    app = app_factory(annotate_data=capture["out"])
    page, session = open_page(app, W, H)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Annotate")
    panel = session.panels["Annotate"]
    wait_until(lambda: panel.frame is not None, timeout_s=60, what="the capture's first frame")
    kit, store, scene, image = panel.recording.kit, app.poses, panel.frame.scene, panel.frame.image
    T_true = true_pose(capture, kit, image, "carrier")  # the step's target, the part chosen as it opens
    app.poses.set_pose(scene, image, "carrier", T_true, "snapped")
    page.get_by_role("cell", name="snapped").first.wait_for()
    page.get_by_text("Pose (camera frame)", exact=True).click()  # the folder opens
    wait_until(lambda: abs(float(panel.pose_controls.pose_mm.value[2]) - T_true[2, 3] * 1000) < 1e-2, what="the typed fields synced")
    page.get_by_text("Set pose", exact=True).wait_for()

    # Typed: 10 mm nearer the camera than the truth, the rotation as shown.
    typed_z = round(T_true[2, 3] * 1000 - 10.0, 1)  # the field keeps its step's one decimal
    box = page.get_by_text("Position (mm)", exact=True).locator("xpath=ancestor::*[.//input][1]")
    inputs = box.locator("input")
    assert inputs.count() == 3
    inputs.nth(2).fill(str(typed_z))
    inputs.nth(2).press("Enter")
    wait_until(lambda: abs(panel.pose_controls.pose_mm.value[2] - typed_z) < 1e-6,
               what=lambda: f"the typed z on the server ({panel.pose_controls.pose_mm.value}, the field {inputs.nth(2).input_value()})")
    page.get_by_role("button", name="Set pose").click()
    wait_until(lambda: store.get(scene).pose(image, "carrier").source == "manual", what="the typed pose set")
    T = store.get(scene).pose(image, "carrier").T
    assert abs(T[2, 3] * 1000 - typed_z) < 1e-3 and np.allclose(T[:2, 3], T_true[:2, 3], atol=1e-6)
    assert np.allclose(T[:3, :3], T_true[:3, :3], atol=1e-4)

    # The gizmo: a drag on it (near its x arrow, where arrows, squares and rings lie close at this
    # size) moves the part; the drag's end is one edit, the pose the gizmo shows.
    edits = len(store.get(scene).undo)
    before_drag = store.get(scene).pose(image, "carrier").T
    origin, x_axis = before_drag[:3, 3], before_drag[:3, 0]
    for reach in (0.45, 0.5, 0.4):
        u0, v0 = _pixel_of(session, origin + x_axis * 0.08 * reach)
        u1, v1 = _pixel_of(session, origin + x_axis * 0.08 * (reach + 0.25))
        page.mouse.move(u0, v0)
        page.mouse.down()
        for k in range(1, 11):
            page.mouse.move(u0 + (u1 - u0) * k / 10, v0 + (v1 - v0) * k / 10)
        page.mouse.up()
        try:
            wait_until(lambda: len(store.get(scene).undo) > edits, timeout_s=5, what="the drag's edit")
            break
        except TimeoutError:
            continue
    else:
        raise AssertionError("no drag on the gizmo changed the pose")
    assert len(store.get(scene).undo) == edits + 1  # the whole drag, one edit
    dragged = store.get(scene).pose(image, "carrier")
    gizmo = panel.gizmo
    assert dragged.source == "manual" and not np.allclose(dragged.T, before_drag)
    assert np.allclose(dragged.T[:3, 3], gizmo.position, atol=1e-6)
    w, x, y, z = gizmo.wxyz
    assert np.allclose(dragged.T[:3, :3], Rotation.from_quat([x, y, z, w]).as_matrix(), atol=1e-6)
    wait_until(lambda: np.allclose(panel.pose_controls.pose_mm.value, np.round(dragged.T[:3, 3] * 1000, 3)),
               what="the typed fields follow the drag")
    page.get_by_role("button", name="Undo").click()
    wait_until(lambda: np.allclose(store.get(scene).pose(image, "carrier").T, before_drag), what="the drag undone")
    T = before_drag

    # Move +x by the nudge (2 mm), then Turn +z by 5 degrees: the centre stays where it was.
    edits = len(store.get(scene).undo)
    move = page.get_by_text("Move", exact=True).locator("xpath=ancestor::*[.//button][1]")
    move.get_by_role("button", name="+x").click()
    wait_until(lambda: len(store.get(scene).undo) == edits + 1, what="the nudge's edit")
    moved = store.get(scene).pose(image, "carrier").T
    assert np.allclose(moved[:3, 3] - T[:3, 3], [0.002, 0.0, 0.0], atol=1e-9)
    turn = page.get_by_text("Turn", exact=True).locator("xpath=ancestor::*[.//button][1]")
    turn.get_by_role("button", name="+z").click()
    wait_until(lambda: len(store.get(scene).undo) == edits + 2, what="the turn's edit")
    turned = store.get(scene).pose(image, "carrier").T
    centre = kit.parts["carrier"].mesh.bounding_box.centroid
    assert np.allclose(turned[:3, :3] @ centre + turned[:3, 3], moved[:3, :3] @ centre + moved[:3, 3], atol=1e-9)
    angle = np.degrees(Rotation.from_matrix(turned[:3, :3] @ moved[:3, :3].T).as_rotvec())
    assert np.allclose(angle, [0.0, 0.0, 5.0], atol=1e-6)
    # The fields follow the part; Undo takes the turn back.
    wait_until(lambda: abs(panel.pose_controls.pose_mm.value[0] - turned[0, 3] * 1000) < 1e-2, what="the fields follow")
    page.get_by_role("button", name="Undo").click()
    wait_until(lambda: np.allclose(store.get(scene).pose(image, "carrier").T, moved), what="the turn undone")

    # The next image: *From the previous frame* starts the carrier at its pose in this one, snapped there.
    app.poses.set_pose(scene, image, "carrier", T_true, "snapped")
    images = panel.recording.images[panel.frame.step]
    set_slider(page, "Image", "ArrowRight")
    wait_until(lambda: panel.frame.image == images[1], timeout_s=60, what="the scene's second image")
    page.get_by_role("button", name="From the previous frame").click()
    wait_until(lambda: store.get(scene).pose(images[1], "carrier") is not None, timeout_s=60, what="the carried pose")
    tracked = store.get(scene).pose(images[1], "carrier")
    assert tracked.source == "propagated"
    # (this capture's images are separate layouts, not a moving camera: what is checked is that
    # the pose is the previous image's, snapped in this one)
    expected = panel.snapper().snap(panel.frame, "carrier", T_true)
    assert np.allclose(tracked.T, expected.T_cam_part, atol=1e-9)


def _clicks_on(frame, part, T_cam_part, tries: int = 3):
    """Camera-frame points a user would click on the part: the visible pixel nearest its centre
    on its near side first, then others of its visible pixels (seeded)."""
    from pvra_viz.annotation.quality import depth_agreement
    from pvra_viz.datasets.gt_info import ModelCaster
    from pvra_viz.datasets.sample import backproject

    seen = depth_agreement(ModelCaster.of_mesh(part.mesh), T_cam_part, frame.K, frame.depth_m).agreeing
    v, u = np.nonzero(seen)
    centre = T_cam_part[:3, :3] @ part.mesh.bounding_box.centroid + T_cam_part[:3, 3]
    uc = frame.K @ centre
    near = frame.depth_m[v, u] <= centre[2]
    first = np.flatnonzero(near)[np.argmin((u[near] - uc[0] / uc[2]) ** 2 + (v[near] - uc[1] / uc[2]) ** 2)]
    order = [first, *np.random.default_rng(0).choice(len(u), tries - 1, replace=False)]
    return [backproject(frame.K, u[k:k + 1], v[k:k + 1], frame.depth_m[v[k], u[k]][None])[0] for k in order]


def test_a_four_step_recording_annotated_from_the_page_counting_the_actions(app_factory, open_page, moving_camera,  # noqa: F811
                                                                            tmp_path):
    """Issue 29's user-action count: a recording of the 4 Nema17 steps (4 images each, camera
    poses recorded, no labels) annotated in the page as a user would: per scene, in its first
    image, the base dropped by a click and snapped, *Place assembled on the base*, the target
    dropped and snapped, then *Propagate to the scene*. Every click and choice is counted; the
    count without assembly-aware placement and propagation is what the same poses need by hand
    (each part of each image dropped and snapped). Goal: at most one drop and one Snap per frame
    for the target, none for the rest."""
    import shutil

    from pvra_viz import geometry
    from pvra_viz.annotation.frames import Recording
    from pvra_viz.datasets.bop import bop_obj_ids

    root = tmp_path / "capture"
    shutil.copytree(moving_camera, root)
    rec = Recording(root)
    kit = rec.kit
    ids = {v: k for k, v in bop_obj_ids(kit).items()}
    truth = {}
    for step in rec.steps:
        scene_dir = root / "train" / f"{step:06d}"
        gt = json.loads((scene_dir / "scene_gt.json").read_text())
        (scene_dir / "scene_gt.json").unlink()  # an unlabelled recording
        (scene_dir / "scene_gt_info.json").unlink(missing_ok=True)
        truth[step] = {int(im): {ids[e["obj_id"]]: geometry.T_from_bop(e["cam_R_m2c"], e["cam_t_m2c"]) for e in es}
                       for im, es in gt.items()}
    app = app_factory(annotate_data=root)
    page, session = open_page(app, W, H)
    page.set_default_timeout(T_MS)
    actions: dict[str, int] = {}

    def act(kind: str, n: int = 1) -> None:
        actions[kind] = actions.get(kind, 0) + n

    _pick(page, "View", "Annotate")
    act("navigate")
    panel = session.panels["Annotate"]
    wait_until(lambda: panel.frame is not None, timeout_s=60, what="the capture's first frame")
    store = app.poses
    snaps, snap = [], panel.snap  # the Snap button's work observed: kept or refused, it is done

    def observed_snap(part: str) -> bool:
        kept = snap(part)
        snaps.append(kept)
        return kept

    panel.snap = observed_snap
    for step in rec.steps:
        if panel.frame.step != step:
            set_slider(page, "Scene (step)", "ArrowRight")
            act("navigate")
            wait_until(lambda: panel.frame is not None and panel.frame.step == step, timeout_s=60, what=f"step {step}")
        image, st = panel.frame.image, kit.step(step)
        wait_until(lambda: session.camera_placer.confirmed(), timeout_s=60, what="the camera at the frame's")
        for part in (st.base, st.target):
            if part == st.target and [p for p in st.assembled if p != st.base]:
                page.get_by_role("button", name="Place assembled on the base").click()
                act("place assembled")
                wait_until(lambda: all(store.get(panel.frame.scene).pose(image, p) is not None for p in st.assembled),
                           timeout_s=60, what=f"step {step}'s assembled parts placed")
            if panel.part.value != part:
                _pick(page, "Part", part)
                act("choose part")
                wait_until(lambda part=part: panel.part.value == part, what="the part chosen")
            T = truth[step][image][part]
            for click in _clicks_on(panel.frame, kit.parts[part], T):  # where the user sees the part
                page.get_by_role("button", name="Place on click").click()
                wait_until(lambda: panel._placing, what="placing armed")
                session.client.get_render(48, 64, transport_format="jpeg", timeout=60)  # the click callback is there
                edits = len(store.get(panel.frame.scene).undo)
                act(f"drop {'target' if part == st.target else 'base'}")
                for _ in range(3):  # a click the page dropped before it reached the app is clicked again
                    page.mouse.click(*_pixel_of(session, click))
                    try:
                        wait_until(lambda: len(store.get(panel.frame.scene).undo) > edits, timeout_s=10,
                                   what=f"step {step}: {part} dropped")
                        break
                    except TimeoutError:
                        assert panel._placing, "the click reached the app and dropped nothing"
                else:
                    raise TimeoutError(f"step {step}: three clicks on {part} dropped nothing")
                done = len(snaps)
                page.get_by_role("button", name="Snap").click()
                act(f"snap {'target' if part == st.target else 'base'}")
                wait_until(lambda done=done: len(snaps) > done, timeout_s=60, what=f"step {step}: {part}'s snap")
                # The user looks: a part that sits visibly off its points (0.02 d) is dropped again elsewhere.
                if mssd_m(kit.parts[part], store.get(panel.frame.scene).pose(image, part).T, T) \
                        <= 0.02 * kit.parts[part].diameter_m:
                    break
        page.get_by_role("button", name="Propagate to the scene").click()
        act("propagate")
        wait_until(lambda: all(store.get(panel.frame.scene).pose(im, p) is not None
                               for im in rec.images[step] for p in (st.target, *st.assembled)),
                   timeout_s=120, what=f"step {step} propagated")

    frames = sum(len(rec.images[s]) for s in rec.steps)
    by_hand = sum(2 * len({kit.step(s).target, *kit.step(s).assembled}) * len(rec.images[s]) for s in rec.steps)
    errors = {}
    for step in rec.steps:
        st = kit.step(step)
        annotation = store.get(rec.scenes[step])
        for im in rec.images[step]:
            for p in (st.target, *st.assembled):
                errors[(step, im, p)] = mssd_m(kit.parts[p], annotation.pose(im, p).T, truth[step][im][p]) \
                    / kit.parts[p].diameter_m
    report = {"frames": frames, "actions": actions, "actions_total": sum(actions.values()),
              "actions_per_frame": round(sum(actions.values()) / frames, 2),
              "target_drops_per_frame": round(actions["drop target"] / frames, 2),
              "target_snaps_per_frame": round(actions["snap target"] / frames, 2),
              "base_drops_per_frame": round(actions["drop base"] / frames, 2),
              "by_hand_drops_and_snaps_per_frame": round(by_hand / frames, 2),
              "within_0.02d": round(float(np.mean([e <= 0.02 for e in errors.values()])), 3),
              "worst": max(((round(e, 3), k) for k, e in errors.items()))}
    print("ACTIONS", json.dumps(report, default=str))
    assert actions["drop target"] == actions["snap target"] <= 2 * len(rec.steps)  # in each scene's first image
    assert report["target_drops_per_frame"] <= 1 and report["target_snaps_per_frame"] <= 1  # the goal
    assert not any(k.startswith(("drop assembled", "snap assembled")) for k in actions)  # none for the rest
    assert report["actions_per_frame"] < report["by_hand_drops_and_snaps_per_frame"] / 2
    for (step, im, p), e in errors.items():  # the poses a user gets, against the hidden truth
        assert e <= (0.03 if p in (kit.step(step).target, kit.step(step).base) else 0.1), (step, im, p, e)
