"""The Keypoints view in a real browser: a click on the mesh moves the selected keypoint to the
surface point under the cursor, undo brings it back, Export writes the files, the gizmo snaps,
two tabs share one truth, and FPS asks before it overwrites a manual edit."""

from __future__ import annotations

import io
import json
import time
import zipfile

import numpy as np
from scipy.spatial.transform import Rotation

from tests.browser.helpers import look_at, project, wait_until

W, H = 1100, 760  # the page viewport = the canvas (the GUI panel floats over it)
T_MS = 30_000  # waits end as soon as the condition holds; the margin is for a loaded machine
PART = "housing"


def _wait(predicate, what: str):
    return wait_until(predicate, timeout_s=T_MS / 1000, what=what)


def _keypoints_view(session, part: str = PART):
    session.view.value = "Keypoints"
    panel = session.panels["Keypoints"]
    panel.select_part(part)
    # The view switch may run on viser's thread pool: wait until the panel has drawn the part
    # and pointed the camera at it, so that a camera set by the test is not overridden.
    _wait(lambda: panel.framed_part == part and panel.scene3d.mesh_handle is not None
          and session.camera_placer.confirmed(), what="the Keypoints view, its camera reported by the browser")
    return panel


def _set_camera(session, position=(0.09, -0.11, 0.09), look_at_=(0.0, 0.0, 0.015), fov=0.7):
    """Point the browser's camera; returns once the browser itself reports that camera."""
    cam = session.client.camera
    want, _ = look_at(position, look_at_, up=(0.0, 0.0, 1.0))
    reports = []

    def on_report(c) -> None:
        reports.append((np.array(c.position), np.array(c.wxyz)))

    cam.on_update(on_report)
    cam.up_direction = (0.0, 0.0, 1.0)
    cam.fov = fov
    cam.position = position  # viser shifts look_at with position: set it first
    cam.look_at = look_at_
    # The handle changes at once; the browser applies the camera and reports it a moment later.
    _wait(lambda: any(np.allclose(p, position, atol=1e-6) and abs(abs(float(np.dot(q, want))) - 1) < 1e-6
                      for p, q in reports), what="the browser to report the new camera")
    time.sleep(0.2)
    return cam


def _browser_caught_up(session) -> None:
    """Messages reach the browser in order: once it returns a render, it has applied everything
    sent before (the gizmo moved to the selection, spheres redrawn)."""
    session.client.get_render(48, 64, transport_format="jpeg", timeout=60)


def _ray_through_pixel(cam, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """The ray a pinhole camera with the browser's pose and vertical fov casts through (u, v)."""
    w, x, y, z = cam.wxyz
    R_world_cam = Rotation.from_quat([x, y, z, w]).as_matrix()  # OpenCV convention: z forward, y down
    f = (H / 2) / np.tan(cam.fov / 2)
    d = R_world_cam @ np.array([(u - W / 2) / f, (v - H / 2) / f, 1.0])
    return np.array(cam.position, float), d / np.linalg.norm(d)


def _pixel_of(cam, point) -> tuple[int, int]:
    uv = project(np.asarray(point, float)[None], cam.wxyz, cam.position, cam.fov, H, W)[0]
    return int(round(uv[0])), int(round(uv[1]))


def test_click_on_mesh_moves_keypoint_undo_restores_export_writes(app_factory, open_page, tmp_path):
    root = tmp_path / "annotations"
    app = app_factory(annotations_root=root)
    page, session = open_page(app, W, H)
    panel = _keypoints_view(session)
    cam = _set_camera(session)
    store, kit = app.keypoints, app.kit
    ann = store.get(kit, PART)
    kp0 = ann.state.keypoints[0]
    panel.select(kp0.uid)
    _browser_caught_up(session)

    # A point of the outer wall facing the camera, away from every sphere, label and the gizmo.
    target = np.array([0.021, -0.004, 0.012])
    u, v = _pixel_of(cam, target)
    others = [_pixel_of(cam, kp.position) for kp in ann.state.keypoints]
    assert min(np.hypot(u - a, v - b) for a, b in others) > 40
    page.mouse.click(u, v)
    _wait(lambda: store.get(kit, PART).state.keypoints[0] != kp0, what="the keypoint to move")

    # The keypoint is where our own ray cast of that same click meets the mesh.
    origin, direction = _ray_through_pixel(cam, u, v)
    expected = ann.surface.cast_ray(origin, direction)
    moved = store.get(kit, PART).state.keypoints[0]
    assert np.linalg.norm(np.array(moved.position) - expected.point) < 1e-6  # 1 micron
    assert moved.face == expected.face and moved.origin == "manual" and moved.fixed
    assert np.linalg.norm(np.array(moved.position) - target) < 0.5e-3  # one pixel is ~0.15 mm here
    assert ann.surface.distance(np.array([moved.position]))[0] < 1e-12
    page.get_by_text("unsaved changes").wait_for(timeout=T_MS)  # the panel marks unsaved changes

    # Export (the button) writes the files; farthest.txt holds the clicked point.
    page.get_by_role("button", name="Export", exact=True).click()
    folder = root / "demo" / PART
    _wait(lambda: (folder / "keypoints.json").is_file(), what="keypoints.json on disk")
    kp = np.loadtxt(folder / "farthest.txt")
    assert kp.shape == (8, 3)
    assert np.linalg.norm(kp[0] - expected.point) < 1e-6
    assert json.loads((folder / "keypoints.json").read_text())["keypoints"][0]["origin"] == "manual"
    # The unsaved mark goes away in the browser...
    page.get_by_text("unsaved changes").wait_for(state="hidden", timeout=T_MS)

    # Undo (the button) brings the keypoint back; exporting again writes the old position.
    page.get_by_role("button", name="Undo").click()
    _wait(lambda: store.get(kit, PART).state.keypoints[0].position == kp0.position, what="undo")
    page.get_by_text("unsaved changes").wait_for(timeout=T_MS)  # ...and comes back with the undo
    page.get_by_role("button", name="Export", exact=True).click()
    _wait(lambda: np.array_equal(np.loadtxt(folder / "farthest.txt")[0], kp0.position), what="the re-export")
    page.get_by_text("Keypoints exported").first.wait_for(timeout=T_MS)  # and the user is told


def test_sphere_click_selects_gizmo_snaps_fps_asks_before_overwriting_zip_downloads(app_factory, open_page):
    app = app_factory()
    page, session = open_page(app, W, H)
    panel = _keypoints_view(session)
    cam = _set_camera(session)
    store, kit = app.keypoints, app.kit
    ann = store.get(kit, PART)
    kp = ann.state.keypoints[3]
    assert panel.selected_uid != kp.uid
    # The spheres must be in the browser's scene before the click: under load (the full suite on
    # two workers) a click sent as soon as the camera was reported once found none and was lost.
    _browser_caught_up(session)
    page.mouse.click(*_pixel_of(cam, kp.position))
    _wait(lambda: panel.selected_uid == kp.uid and panel.keypoint.value.startswith("#3"),
          what="a click on sphere #3 to select it in the list")
    _browser_caught_up(session)  # the gizmo has moved to #3

    # Drag the gizmo's Z arrow upward by 40 px and let go: it snaps onto the surface.
    p = np.array(kp.position)
    u, v = project(np.array([p + [0, 0, 0.3 * kit.parts[PART].diameter_m * 0.5]]), cam.wxyz, cam.position, cam.fov, H, W)[0]
    page.mouse.move(u, v)
    time.sleep(0.2)
    page.mouse.down()
    for k in range(1, 5):
        page.mouse.move(u, v - 10 * k)
    page.mouse.up()
    _wait(lambda: store.get(kit, PART).state.keypoints[3] != kp, what="the drag to move keypoint #3")
    moved = store.get(kit, PART).state.keypoints[3]
    assert moved.position[2] > p[2] + 1e-3 and moved.origin == "manual" and moved.fixed
    assert ann.surface.distance(np.array([moved.position]))[0] < 1e-12

    # FPS for all keypoints would replace that manual edit: the app asks first.
    page.get_by_role("button", name="FPS: all keypoints").click()
    page.get_by_text("Overwrite manual keypoints?").wait_for(timeout=T_MS)
    assert store.get(kit, PART).state.keypoints[3] == moved  # nothing happened yet
    page.get_by_role("button", name="Overwrite").click()
    _wait(lambda: all(kp.origin == "fps" for kp in store.get(kit, PART).state.keypoints), what="forced FPS")

    with page.expect_download(timeout=T_MS) as dl:
        page.get_by_role("button", name="Download zip (part)").click()
    data = open(dl.value.path(), "rb").read()
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        assert "demo/housing/farthest.txt" in zf.namelist()
        pts = np.loadtxt(io.StringIO(zf.read("demo/housing/farthest.txt").decode()))
    np.testing.assert_array_equal(pts, store.get(kit, PART).state.points)
    assert panel.last_error is None


def test_two_tabs_share_edits_and_undo_survives_a_reload(app_factory, open_page):
    app = app_factory()
    page1, s1 = open_page(app, W, H)
    page2, s2 = open_page(app, W, H)
    p1, p2 = _keypoints_view(s1), _keypoints_view(s2)
    store, kit = app.keypoints, app.kit
    first = store.get(kit, PART).state
    # Tab 1 deletes keypoint #7 with its button; tab 2's list and spheres follow.
    p1.select(first.keypoints[7].uid)
    page1.get_by_role("button", name="Delete keypoint").click()
    _wait(lambda: len(p2.scene3d.spheres) == 7 and "#7" not in p2.table.content,
               what="tab 2 to drop the deleted sphere and its row")
    assert store.get(kit, PART).state.keypoints == first.keypoints[:7]
    # Tab 2 adds one; tab 1 sees it.
    page2.get_by_role("button", name="Add keypoint").click()
    _wait(lambda: len(p1.scene3d.spheres) == 8, what="tab 1 to show the added sphere")
    assert store.get(kit, PART).undo_stack[-1][0] == "add #7"

    # Reload tab 1: the history is still there; its Undo undoes tab 2's add, then the delete.
    page1.reload()
    s1b = _wait(lambda: next((s for s in app.sessions.values() if s not in (s1, s2)), None), what="the reloaded tab")
    _keypoints_view(s1b)
    page1.get_by_role("button", name="Undo").click()
    _wait(lambda: store.get(kit, PART).state.k == 7, what="undo of the add")
    page1.get_by_role("button", name="Undo").click()
    _wait(lambda: store.get(kit, PART).state == first, what="undo of the delete")
    _wait(lambda: len(p2.scene3d.spheres) == 8 and "#7" in p2.table.content, what="tab 2 to follow the undo")


def test_upload_the_downloaded_zip_asks_before_replacing_unsaved_edits(app_factory, open_page, tmp_path):
    """The app on a workstation, the browser on a laptop: the user brings keypoint folders as a zip
    (here the one Download zip produced), through the page's file input."""
    app = app_factory()
    page, session = open_page(app, W, H)
    panel = _keypoints_view(session)
    store, kit = app.keypoints, app.kit
    with page.expect_download(timeout=T_MS) as dl:
        page.get_by_role("button", name="Download zip (all parts)").click()
    data = open(dl.value.path(), "rb").read()
    downloaded = store.get(kit, PART).state.points

    # An edit the user has not exported: the upload must not replace it without asking.
    panel.select(store.get(kit, PART).state.keypoints[7].uid)
    page.get_by_role("button", name="Delete keypoint").click()
    _wait(lambda: store.get(kit, PART).state.k == 7, what="the delete")
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    upload_input = page.locator('input[type="file"]')
    upload_input.set_input_files(files=[{"name": "demo_keypoints.zip", "mimeType": "application/zip", "buffer": data}])
    page.get_by_text("Replace unsaved edits?").wait_for(timeout=T_MS)
    assert store.get(kit, PART).state.k == 7  # nothing happened yet
    page.get_by_role("button", name="Replace").click()
    page.get_by_text("Keypoints uploaded").wait_for(timeout=T_MS)
    np.testing.assert_array_equal(store.get(kit, PART).state.points, downloaded)  # exactly what was downloaded
    _wait(lambda: len(panel.scene3d.spheres) == 8, what="the 8 spheres back in the view")
    # Loaded into the editor, not exported: only the autosaved drafts were written, inside annotations/.
    changed = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")
                     if p.is_file() and before.get(p) != p.stat().st_mtime_ns)
    assert changed and all(c.startswith("annotations/demo/") and c.endswith(("/keypoints.draft.json", "/keypoints.draft.json.lock"))
                           for c in changed)
    page.get_by_role("button", name="Export (all parts)").click()
    page.get_by_text("Keypoints exported").wait_for(timeout=T_MS)
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for name in kit.parts:
            assert (tmp_path / "annotations" / "demo" / name / "farthest.txt").read_bytes() == \
                zf.read(f"demo/{name}/farthest.txt")

    # A zip whose entry climbs out of its folder: refused, named, nothing written anywhere.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("demo/../../../evil/farthest.txt", "0 0 0\n")
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    upload_input.set_input_files(files=[{"name": "evil.zip", "mimeType": "application/zip", "buffer": buf.getvalue()}])
    page.get_by_text("Cannot upload").wait_for(timeout=T_MS)
    assert "evil.zip" in panel.last_error and "refused" in panel.last_error
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before
    assert not list(tmp_path.parent.rglob("evil"))


def test_a_bad_draft_is_moved_aside_and_the_tab_says_so(app_factory, open_page, tmp_path):
    root = tmp_path / "annotations"
    folder = root / "demo" / PART
    folder.mkdir(parents=True)
    (folder / "keypoints.draft.json").write_text("[]")  # a draft holding [] (written by hand, or truncated)
    app = app_factory(annotations_root=root)
    page, session = open_page(app, W, H)
    panel = _keypoints_view(session)
    # The part opens (8 FPS keypoints drawn) and the status names the file and where it was kept.
    _wait(lambda: len(panel.scene3d.spheres) == 8, what="the part's spheres")
    aside = _wait(lambda: list(folder.glob("keypoints.draft.unreadable-*.json")), what="the draft moved aside")
    assert aside[0].read_text() == "[]"
    page.get_by_text("could not be read").first.wait_for(timeout=T_MS)
    status = page.get_by_text(aside[0].name).first
    status.wait_for(timeout=T_MS)
    assert "keypoints.draft.json" in status.inner_text() and "a draft must be an object" in status.inner_text()
    assert panel.last_error is None


def test_an_upload_over_the_limit_is_refused_while_it_arrives(app_factory, open_page):
    from pvra_viz.keypoints.upload import MAX_UPLOAD_BYTES

    app = app_factory()
    page, session = open_page(app, W, H)
    panel = _keypoints_view(session)
    before = app.keypoints.get(app.kit, PART).state
    big = b"PK" + b"\0" * (MAX_UPLOAD_BYTES + 3 * 512 * 1024)  # a few parts over the limit
    page.locator('input[type="file"]').set_input_files(
        files=[{"name": "huge.zip", "mimeType": "application/zip", "buffer": big}])
    page.get_by_text("Cannot upload").wait_for(timeout=T_MS)
    page.get_by_text("too large for keypoint files").first.wait_for(timeout=T_MS)
    assert "huge.zip" in panel.last_error and "nothing was loaded" in panel.last_error
    # Refused on its way in: viser never assembled the file nor called on_upload, and holds no parts.
    _browser_caught_up(session)
    assert panel.upload.value.content == b""
    assert session.client.gui._current_file_upload_states == {}
    assert app.keypoints.get(app.kit, PART).state == before


def test_an_edit_in_a_second_app_on_the_same_folder_is_refused_and_shows_the_first_apps(app_factory, open_page, tmp_path):
    root = tmp_path / "annotations"
    app_a, app_b = app_factory(annotations_root=root), app_factory(annotations_root=root)
    page_a, s_a = open_page(app_a, W, H)
    page_b, s_b = open_page(app_b, W, H)
    p_a, p_b = _keypoints_view(s_a), _keypoints_view(s_b)
    first = app_b.keypoints.get(app_b.kit, PART).state
    p_b.select(first.keypoints[2].uid)
    # App A deletes #7 (its draft on disk is now newer than what app B read).
    p_a.select(first.keypoints[7].uid)
    page_a.get_by_role("button", name="Delete keypoint").click()
    _wait(lambda: app_a.keypoints.get(app_a.kit, PART).state.k == 7, what="app A's delete")
    # App B, which has not seen it, deletes #2: refused, said, and B's tab now shows A's keypoints.
    page_b.get_by_role("button", name="Delete keypoint").click()
    page_b.get_by_text("Cannot delete the keypoint").wait_for(timeout=T_MS)
    page_b.get_by_text("another pvra-viz instance changed the keypoints").first.wait_for(timeout=T_MS)
    page_b.get_by_text("your last edit was not applied").first.wait_for(timeout=T_MS)
    _wait(lambda: len(p_b.scene3d.spheres) == 7, what="app B to show app A's 7 keypoints")
    assert app_b.keypoints.get(app_b.kit, PART).state == app_a.keypoints.get(app_a.kit, PART).state
    # Made again, B's delete lands on top of A's: both edits are in the draft a restart reads.
    page_b.get_by_role("button", name="Delete keypoint").click()
    _wait(lambda: app_b.keypoints.get(app_b.kit, PART).state.k == 6, what="app B's delete made again")
    from pvra_viz.keypoints.store import KeypointStore

    restarted = KeypointStore(root).get(app_a.kit, PART)
    assert [kp.uid for kp in restarted.state.keypoints] == [kp.uid for kp in first.keypoints[:7] if kp.uid != first.keypoints[2].uid]
