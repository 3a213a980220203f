"""Each view as a new user first meets it: `python app.py` with no options, every layer and
control as shipped, the browser's camera where the app puts it. Nothing is switched off first.

The pictures are the browser's own frames (``client.get_render`` with the tab's camera); set
PVRA_VIZ_DEFAULTS_DIR to keep them as PNGs to look at."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pvra_viz import geometry, roles, triage
from tests.browser.helpers import BrowserCamera, hue_mask, project, render, wait_until

H, W = 760, 1100  # the test page's size: what the browser shows
ROOT = Path(__file__).resolve().parents[2]


def _keep(img: np.ndarray, name: str) -> None:
    folder = os.environ.get("PVRA_VIZ_DEFAULTS_DIR")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(Path(folder) / f"{name}.png"), img[..., ::-1])


def _keep_page(page, name: str) -> None:
    """The whole page as the browser shows it (panel and 3D area), kept like :func:`_keep`'s frames;
    notifications closed first (the README's pictures)."""
    folder = os.environ.get("PVRA_VIZ_DEFAULTS_DIR")
    if folder:
        close = page.locator("button.mantine-Notification-closeButton")
        for _ in range(close.count()):
            close.nth(0).click()
        page.wait_for_timeout(500)
        Path(folder).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(folder) / f"{name}.png"))


def _tab_camera(session):
    """The tab's camera as the browser reports it: (wxyz, position), vertical fov."""
    cam = session.client.camera
    return (np.asarray(cam.wxyz, float), np.asarray(cam.position, float)), float(cam.fov)


def _surface_share(img, sample, role: int, rgb, camera, fov) -> float:
    """Of the pixels inside a part's silhouette (its every depth pixel projected into the view,
    closed, 4 px in from its outline), the share that shows the part's colour."""
    import cv2

    cloud = sample.point_cloud(normals=False)
    uv = np.round(project(cloud.xyz[cloud.role == role], *camera, fov, H, W)).astype(int)
    keep = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    silhouette = np.zeros((H, W), np.uint8)
    silhouette[uv[keep, 1], uv[keep, 0]] = 1
    closed = cv2.morphologyEx(silhouette, cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8))
    core = cv2.erode(closed, np.ones((9, 9), np.uint8)) > 0
    assert core.sum() > 500, f"the part is too small in this view to judge ({core.sum()} px)"
    return float((hue_mask(img, rgb, 10, 0.4, 0.35) & core).sum() / core.sum())


def _box_px(corners_world, camera, fov) -> tuple[np.ndarray, np.ndarray]:
    uv = project(corners_world, *camera, fov, H, W)
    return uv.min(0), uv.max(0)


def _box_mask(*boxes, margin: int = 0) -> np.ndarray:
    """(H, W) bool: the pixels inside any of the (lo, hi) pixel boxes, grown by ``margin``."""
    mask = np.zeros((H, W), bool)
    for lo, hi in boxes:
        u0, v0 = np.maximum(np.floor(lo) - margin, 0).astype(int)
        u1, v1 = np.ceil(hi + margin).astype(int)
        mask[v0:v1 + 1, u0:u1 + 1] = True
    return mask


def _inside(mask, box, margin=4) -> float:
    v, u = np.nonzero(mask)
    lo, hi = box
    ok = (u >= lo[0] - margin) & (u <= hi[0] + margin) & (v >= lo[1] - margin) & (v <= hi[1] + margin)
    return float(ok.mean()) if len(u) else 0.0


def _points(img, rgb):
    """Pixels of flat-shaded points in a role colour (exact and bright; the dimmed background,
    a brown table can share the target's hue, stays below)."""
    return hue_mask(img, rgb, hue_tol_deg=8, min_sat=0.5, min_val=0.6)


def _pieces(mask: np.ndarray) -> int:
    """Separate drawn pieces in a mask (8-connected): a solid box outline is one, a dashed one many."""
    return cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)[0] - 1


def _at_framing(browser_camera, framer) -> bool:
    """The browser has reported its camera at the framing (the handle moves before the browser),
    and the app knows it (its placer no longer sends the framing again)."""
    f = framer.framing
    return f is not None and browser_camera.at(f.position) and browser_camera.placer.confirmed(f)


def test_dataset_view_untouched_defaults(app_factory, open_page):
    """Switch View to Dataset and look: the role-coloured cloud inside its dashed boxes, not the
    camera frustum's photo (issue 12: the image at 0.06 m in front of the camera filled the view)."""
    app = app_factory(annotations_root=ROOT / "annotations")  # the checkout's keypoints, as `python app.py` reads them (read only)
    page, session = open_page(app)
    reported = BrowserCamera(session)  # where the browser says its camera is
    page.get_by_label("View").click()
    page.get_by_role("option", name="Dataset", exact=True).click()
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=120, what="the demo dataset's first sample")
    assert all(box.value for box in panel.toggles.values())  # every layer as shipped
    # The clean samples as shipped: no corruption chosen, its severity waits disabled.
    assert panel.corruption.value == "none (clean)" and panel.severity.disabled and panel.dataset is panel.clean_dataset
    # The app frames the step's target and base (issue 17: from the sample's camera they were
    # about 50 px wide); wait until the browser reports the framed camera.
    wait_until(lambda: _at_framing(reported, panel.framer), timeout_s=60, what="the camera framed on the parts")
    camera, fov = _tab_camera(session)
    img = render(session, H, W, camera, fov)
    _keep(img, "dataset_default")
    sample = panel.shown.sample
    # Seen from the framed camera the target's dashed box spans a good part of the picture (it
    # was about 50 of 1100 px from the sample's camera): measured on the box's own colour
    box_mask = hue_mask(img, roles.TARGET_BOX_RGB, hue_tol_deg=12, min_sat=0.35, min_val=0.55)
    v, u = np.nonzero(box_mask)
    assert len(u) > 40
    span = max((u.max() - u.min()) / W, (v.max() - v.min()) / H)
    # (about 50 px is 5 % of this view; framed with the base beside it, left of the panel: 15 %)
    assert span > 0.1, f"the target's box spans only {span:.0%} of the view"
    kit = sample.kit
    target_part = kit.parts[sample.target]
    T_cam_target = sample.T_cam_part[sample.target]
    T_cam_assembled = sample.T_cam_part[sample.base] @ kit.T_base_target(sample.target)
    target_box = _box_px(geometry.transform_points(T_cam_target, target_part.bbox_corners), camera, fov)
    base_box = _box_px(geometry.transform_points(sample.T_cam_part[sample.base], kit.parts[sample.base].bbox_corners),
                       camera, fov)

    target, base = _points(img, roles.TARGET_RGB), _points(img, roles.BASE_RGB)
    assert target.sum() > 30 and base.sum() > 100, (target.sum(), base.sum())
    assert _inside(target, target_box) > 0.9
    assert _inside(base, base_box) > 0.9
    # Not a flat photo: the photo has no pixel of the exact role colours; most of the view is
    # the dimmed scene (the photo was bright), and the scene's own background is visible.
    photo_like = (img.astype(int).sum(2) > 3 * 200).mean()
    assert photo_like < 0.5, f"{photo_like:.0%} of the view is bright: the frustum's photo?"

    # The target's keypoints (annotations/demo/) at both poses: numbered spheres in their frames.
    kps = app.target_keypoints(kit, sample.target)
    assert kps is not None and len(kps) == 8
    for tag, T in (("current", T_cam_target), ("assembled", T_cam_assembled)):
        frame = panel.layers.keypoint_frames[tag]
        T_frame = geometry.make_T(Rotation.from_quat(np.roll(frame.wxyz, -1)).as_matrix(), frame.position)
        for i, p in enumerate(kps):
            sphere, _label = panel.layers.keypoint_nodes[(tag, i)]
            assert sphere.visible and frame.visible
            np.testing.assert_allclose(geometry.transform_points(T_frame, np.asarray(sphere.position)[None])[0],
                                       geometry.transform_points(T, p[None])[0], atol=1e-6)

    # The dashed green target box and red assembly box, each where its corners project.
    # Lines are drawn unlit in their exact colour; the dimmed scene (a green-painted part) stays darker.
    for corners, rgb, tol, sat in ((geometry.transform_points(T_cam_target, target_part.bbox_corners),
                                    roles.TARGET_BOX_RGB, 12, 0.35),
                                   (geometry.transform_points(T_cam_assembled, target_part.bbox_corners),
                                    roles.ASSEMBLY_BOX_RGB, 6, 0.6)):
        mask = hue_mask(img, rgb, hue_tol_deg=tol, min_sat=sat, min_val=0.55)
        assert mask.sum() > 40, (rgb, mask.sum())
        assert _inside(mask, _box_px(corners, camera, fov), margin=8) > 0.8
        # Dashed: 12 edges of 6 dashes, merged where edges meet or cross on screen; solid would be 1-2 pieces.
        assert _pieces(mask) >= 8, (rgb, _pieces(mask))

    # Of the 640x480 frame, every pixel of the target and the base (and of the background within 2
    # px of them) is shown, and of the rest every 2nd row and column (300k points would take a
    # software-rendered tab a second a frame); the panel says so. The grid's points are drawn twice
    # as large, so the surfaces look as closed as with every pixel: "all" adds few role pixels.
    import cv2

    assert panel.point_count.value == "target and base, the rest on a grid"
    cloud, valid = panel.shown.cloud, sample.depth_m > 0
    v_px, u_px = np.divmod(cloud.pixel, sample.width)
    parts = np.isin(sample.roles(), (roles.ROLE_TARGET, roles.ROLE_BASE)) & valid
    near = cv2.dilate(np.isin(sample.roles(), (roles.ROLE_TARGET, roles.ROLE_BASE)).astype(np.uint8),
                      np.ones((5, 5), np.uint8)) > 0
    rest = (cloud.role == roles.ROLE_BACKGROUND) & ~near.reshape(-1)[cloud.pixel]
    assert (v_px[rest] % 2 == 0).all() and (u_px[rest] % 2 == 0).all()
    assert (cloud.role != roles.ROLE_BACKGROUND).sum() == parts.sum()
    assert rest.sum() == (valid & ~near)[::2, ::2].sum()
    assert ((cloud.role == roles.ROLE_BACKGROUND) & ~rest).sum() == (valid & near & ~parts).sum()
    page.get_by_text("of the rest (beyond 2 px of the parts) every 2nd pixel of each row and column").first.wait_for(timeout=15000)
    # Colour by RGB in the page: both clouds take the new colours. The parts lose their role
    # colours, and the table, dimmed as the background of role colouring, comes out brighter.
    table = ~_box_mask(target_box, base_box, margin=30) & (img.sum(2) > 0)
    layers = panel.layers
    role_colours = [np.array(h.colors) for h in (layers.cloud_handle, layers.grid_handle)]
    page.get_by_label("Colour points by").click()
    page.get_by_role("option", name="rgb", exact=True).click()
    # The dropdown's value changes before its callback sends the colours: wait for both clouds'.
    wait_until(lambda: panel.colour_by.value == "rgb" and all(
        not np.array_equal(h.colors, was) for h, was in zip((layers.cloud_handle, layers.grid_handle), role_colours)),
        what="both clouds recoloured")
    rgb_img = render(session, H, W, camera, fov)
    # (The demo's sun gear is painted orange-ish itself: fewer of its pixels keep the role's hue.)
    # The CAD overlays keep their role colours: where a part's see-through mesh reaches past its
    # points, a rim of a pixel or two stays blue (26 px here against the base's thousands).
    assert _points(rgb_img, roles.BASE_RGB).sum() < 0.02 * _points(img, roles.BASE_RGB).sum()
    assert _points(rgb_img, roles.TARGET_RGB).sum() < 0.5 * _points(img, roles.TARGET_RGB).sum()
    dim, bright = img[table].astype(float).mean(), rgb_img[table].astype(float).mean()
    assert bright > 1.3 * dim, (dim, bright)
    page.get_by_label("Colour points by").click()
    page.get_by_role("option", name="role", exact=True).click()
    wait_until(lambda: panel.colour_by.value == "role", what="the colouring switch back")
    page.get_by_label("Points shown").click()
    page.get_by_role("option", name="all", exact=True).click()
    wait_until(lambda: len(panel.shown.cloud) == (sample.depth_m > 0).sum(), what="every pixel's point")
    page.get_by_text(f"points shown: {len(panel.shown.cloud):,} ").first.wait_for(timeout=15000)
    every_pixel = render(session, H, W, camera, fov)
    _keep(every_pixel, "dataset_all_points")
    for rgb in (roles.TARGET_RGB, roles.BASE_RGB):  # every pixel of the parts either way
        grid_px, all_px = _points(img, rgb).sum(), _points(every_pixel, rgb).sum()
        assert 0.97 * all_px < grid_px < 1.1 * all_px, (rgb, grid_px, all_px)
    # Holes: pixels nothing is drawn on (transparent in the frame, so black here): 3.7 % of the
    # view with the grid drawn at the slider's size, 0.1-0.2 % with it drawn larger and with all.
    holes_grid, holes_all = (img.sum(2) == 0).mean(), (every_pixel.sum(2) == 0).mean()
    assert holes_grid < holes_all + 0.005, (holes_grid, holes_all)


def test_dataset_view_photo_shows_in_the_frustum_once_the_camera_moves_away(app_factory, open_page):
    """The frustum keeps its photo for views from elsewhere; View from camera hides it again."""
    from pvra_viz.viewer.sample_layers import FRUSTUM_DEPTH_M
    from tests.browser.helpers import look_at

    app = app_factory()
    page, session = open_page(app)
    reported = BrowserCamera(session)  # where the browser says its camera is
    page.get_by_label("View").click()
    page.get_by_role("option", name="Dataset", exact=True).click()
    panel = session.panels["Dataset"]
    wait_until(lambda: panel.shown.sample is not None, timeout_s=120, what="the first sample")
    wait_until(lambda: _at_framing(reported, panel.framer), timeout_s=60, what="the camera framed on the parts")
    # A person orbits out to look at the sample's camera from above and behind.
    wxyz, position = look_at((0.0, -0.25, -0.3), (0.0, 0.0, FRUSTUM_DEPTH_M), up=(0.0, -1.0, 0.0))
    cam = session.client.camera
    cam.position, cam.wxyz = position, wxyz
    wait_until(lambda: panel.layers.camera_image_shown, what="the photo to come back in the frustum")
    # Render from the camera we set (the tab's report can lag behind it), and look again until the
    # browser has decoded the photo's texture: the server's flag flips before the browser draws it.
    camera, fov = (np.asarray(wxyz, float), np.asarray(position, float)), float(cam.fov)
    sample = panel.shown.sample
    fov_y = float(2 * np.arctan2(sample.height / 2, sample.K[1, 1]))
    half_h = FRUSTUM_DEPTH_M * np.tan(fov_y / 2)
    half_w = half_h * sample.width / sample.height
    quad = np.array([[-half_w, -half_h, FRUSTUM_DEPTH_M], [half_w, -half_h, FRUSTUM_DEPTH_M],
                     [half_w, half_h, FRUSTUM_DEPTH_M], [-half_w, half_h, FRUSTUM_DEPTH_M]])
    uv = project(quad, *camera, fov, H, W).astype(np.float32)
    to_photo = cv2.getPerspectiveTransform(uv, np.float32([[0, 0], [160, 0], [160, 120], [0, 120]]))
    photo = cv2.resize(sample.rgb, (160, 120), interpolation=cv2.INTER_AREA).astype(float)
    inner = (slice(10, -10), slice(10, -10))  # away from the frustum's lines

    def photo_correlation() -> float:
        img = render(session, H, W, camera, fov)
        _keep(img, "dataset_frustum_from_behind")
        seen = cv2.warpPerspective(img, to_photo, (160, 120)).astype(float)[inner].mean(2).ravel()
        if seen.std() == 0:  # one flat colour: nothing drawn there yet
            return 0.0
        return float(np.corrcoef(seen, photo[inner].mean(2).ravel())[0, 1])

    corrs: list[float] = []
    deadline = time.time() + 60
    while time.time() < deadline and not (corrs and corrs[-1] > 0.6):
        corrs.append(photo_correlation())
    assert corrs[-1] > 0.6, f"the frustum does not show the sample's photo (correlations {np.round(corrs, 2)})"
    page.get_by_role("button", name="View from camera").click()
    wait_until(lambda: not panel.layers.camera_image_shown, what="the photo to hide at the sample's camera")


def test_assembly_view_untouched_defaults(app_factory, open_page):
    """The view the app opens on: the kit assembled at step 1, target orange on its blue base,
    seen from where the app puts the camera."""
    app = app_factory()
    page, session = open_page(app)
    panel = session.panels["Assembly"]
    assert session.view.value == "Assembly" and panel.step.value == 1
    kit = app.kit
    step = kit.step(1)
    # The app frames the kit as the tab connects; messages arrive in order, so once the browser
    # has returned a frame it has applied that camera.
    wait_until(lambda: np.linalg.norm(session.client.camera.position) > 0.05, what="the framed camera")
    session.client.get_render(48, 64, transport_format="jpeg", timeout=60)
    camera, fov = _tab_camera(session)
    img = render(session, H, W, camera, fov)
    _keep(img, "assembly_default")

    def box(name):
        part = kit.parts[name]
        return _box_px(geometry.transform_points(part.T_root_part, part.bbox_corners), camera, fov)

    target, base = hue_mask(img, roles.TARGET_RGB), hue_mask(img, roles.BASE_RGB)
    # Every face of the base is lit, the sides away from the lights too: the app replaces viser's
    # environment map with an ambient light (without either those sides are black). The base's
    # silhouette is the hull of its projected mesh (a convex prism); the target stands in front of it.
    base_part = kit.parts[step.base]
    hull = cv2.convexHull(project(geometry.transform_points(base_part.T_root_part, base_part.mesh.vertices),
                                  *camera, fov, H, W).astype(np.int32))
    silhouette = cv2.fillConvexPoly(np.zeros((H, W), np.uint8), hull, 1).astype(bool)
    lit = hue_mask(img, roles.BASE_RGB, min_val=0.3) | target
    assert silhouette.sum() > 2000 and (lit & silhouette).sum() / silhouette.sum() > 0.85, \
        f"only {(lit & silhouette).sum() / silhouette.sum():.0%} of the base is visibly lit"
    assert target.mean() > 0.002 and base.mean() > 0.01, (target.mean(), base.mean())
    assert _inside(target, box(step.target)) > 0.97
    assert _inside(base, box(step.base)) > 0.97
    # The whole kit is in view: every assembled part's box projects inside the picture.
    for name in kit.order:
        lo, hi = box(name)
        assert (lo > -1).all() and (hi < (W + 1, H + 1)).all(), f"{name} is cut off by the framing"


def test_keypoints_view_untouched_defaults(app_factory, open_page):
    """Switch View to Keypoints: the first part's mesh with its K = 8 FPS keypoints as spheres."""
    from pvra_viz.viewer.keypoints.scene import FPS_RGB, MESH_RGB

    app = app_factory()
    page, session = open_page(app)
    page.get_by_label("View").click()
    page.get_by_role("option", name="Keypoints", exact=True).click()
    panel = session.panels["Keypoints"]
    wait_until(lambda: panel.framed_part is not None and panel.scene3d.mesh_handle is not None, timeout_s=60,
               what="the Keypoints view to draw its first part")
    part = app.kit.parts[panel.part_name]
    assert panel.part_name == app.kit.order[0]
    wait_until(lambda: np.linalg.norm(session.client.camera.position) > 0.01, what="the camera framing the part")
    session.client.get_render(48, 64, transport_format="jpeg", timeout=60)  # the browser has applied it
    camera, fov = _tab_camera(session)
    img = render(session, H, W, camera, fov)
    _keep(img, "keypoints_default")
    lo, hi = _box_px(part.bbox_corners, camera, fov)
    assert (lo > 0).all() and (hi < (W, H)).all(), "the part is not wholly in view"
    # The shaded mesh: grey (MESH_RGB's hue-less colour) from its lit top to its sides in the
    # ambient light, set apart from the black behind it.
    assert np.ptp(MESH_RGB) < 10
    grey = (img.std(axis=2) < 12) & (img.mean(axis=2) > 70) & (img.mean(axis=2) < 250)
    assert _inside(grey, (lo, hi), margin=2) > 0.97 and grey.sum() > 0.02 * H * W
    spheres = hue_mask(img, FPS_RGB, hue_tol_deg=10, min_sat=0.5)
    n_keypoints = panel.store.get(app.kit, panel.part_name).state.k
    assert n_keypoints == 8
    pieces = _pieces(cv2.morphologyEx(spheres.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)))
    assert 4 <= pieces <= 8, f"{pieces} keypoint spheres seen"  # those on the far side are hidden by the mesh
    assert _inside(spheres, (lo, hi), margin=6) > 0.97


def test_failures_view_untouched_defaults_opens_on_real_rows(app_factory, open_page, tmp_path):
    """`python app.py`: the demo checkpoint is evaluated on the demo dataset in the background at
    start, so the Failures view opens on its rows, the worst one drawn in the view's own 3D area
    (its points framed, the method's caption beside its box), and the Evaluation view on its report."""
    from pvra_viz.commands.app import _prepare_dataset

    app = app_factory(annotations_root=ROOT / "annotations")
    app.evaluations_root = tmp_path / "evaluations"
    page, session = open_page(app)
    reported = BrowserCamera(session)  # where the browser says its camera is
    page.set_default_timeout(60_000)
    page.get_by_label("View").click()
    page.get_by_role("option", name="Failures", exact=True).click()
    _prepare_dataset(app, "demo", [], auto_evaluate=True)  # what `python app.py` runs on its start-up thread
    job = app.auto_evaluation
    assert job is not None and job.names == ["pvra"]
    job.thread.join(timeout=600)
    assert job.state == "done" and job.done == job.total == 24, (job.state, job.error, job.done, job.total)
    panel = session.panels["Failures"]
    wait_until(lambda: panel.folder_path == job.out_dir.resolve() and panel.selected is not None, timeout_s=60,
               what="the start-up evaluation's rows")
    assert len(panel.rows) == 24 and panel.method.value == "pvra"
    page.get_by_text("Background evaluation of pvra").wait_for()
    page.get_by_role("button", name=re.compile(r"^1\. ")).wait_for()
    row = panel.selected
    assert row is panel.shown[0] or not panel.shown[0].passed
    scene = panel.scene
    wait_until(lambda: scene.row is row and _at_framing(reported, scene), timeout_s=120, what="the worst row drawn")
    camera, fov = _tab_camera(session)
    img = render(session, H, W, camera, fov)
    _keep(img, "failures_default")
    assert _points(img, roles.TARGET_RGB).sum() > 300 and _points(img, roles.BASE_RGB).sum() > 300
    # A close-up stays a surface (issue 28.3): the target's own pixels show its colour, not gaps
    # between a few blocks and the background's enlarged points drawn over its edge.
    # (0.87 measured; 0.55 with the network's 12,288 random points drawn as squares, as before.)
    share = _surface_share(img, scene.sample, roles.ROLE_TARGET, roles.TARGET_RGB, camera, fov)
    assert share > 0.75, f"only {share:.0%} of the target's silhouette shows its colour"
    assert scene.label is not None and scene.label.visible and scene.label.text.startswith("pvra: ")
    page.get_by_role("button", name=re.compile(r"^1\. ")).scroll_into_view_if_needed()
    _keep_page(page, "failures_page")  # the README's picture of the Failures view: its rows and the worst one
    assert session.panels["Evaluation"].result is not None  # the Evaluation view shows the same run
    # ...with its analysis of those rows: the histogram holds pvra's 24 samples, drawn in the page.
    analysis = session.panels["Evaluation"].analysis
    wait_until(lambda: analysis.folder_path == job.out_dir.resolve(), what="the analysis of the start-up run")
    assert sum(analysis.hist.counts["pvra"]) == 24 and analysis.folder.visible
    assert analysis.hist_plot is None  # plotly's script is sent only to a tab that opens the view
    page.get_by_label("View").click()
    page.get_by_role("option", name="Evaluation", exact=True).click()
    page.get_by_text("e_step per sample").first.wait_for()
    assert page.get_by_role("button", name="Open bin in Failures").is_visible()
    # Its 3D area (blank before issue 28.3): the run's worst sample, drawn as the Failures view
    # draws one, framed on its parts.
    evaluation = session.panels["Evaluation"]
    worst = triage.rank(panel.rows)[0]
    wait_until(lambda: evaluation.scene.row is not None and evaluation.scene.row.sample_id == worst.sample_id
               and _at_framing(reported, evaluation.scene), timeout_s=120,
               what=lambda: f"the Evaluation view's worst sample {worst.sample_id} (drawn: "
                            f"{getattr(evaluation.scene.row, 'sample_id', None)}; {evaluation.scene_status.content})")
    page.get_by_text("3D area, the worst of this evaluation", exact=False).first.wait_for()
    camera, fov = _tab_camera(session)
    img = render(session, H, W, camera, fov)
    _keep(img, "evaluation_default")
    assert _points(img, roles.TARGET_RGB).sum() > 300 and _points(img, roles.BASE_RGB).sum() > 300
