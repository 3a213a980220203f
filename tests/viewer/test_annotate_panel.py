"""The Annotate view without a browser (issue 29.2): two tabs on one capture share its poses and
their history; a dataset outside the app's write roots is refused; a scene frame without poses
opens as a frame to annotate."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from pvra_viz.metrics.mssd import mssd_m
from tests.annotation.capture import import_capture, moving_camera, true_pose  # noqa: F401  (a fixture)
from tests.datasets.conftest import nema17_bop, nema17_kit, nema17_spec_path  # noqa: F401  (fixtures)
from tests.viewer.headless_tab import headless_tab


@pytest.fixture
def app(tmp_path):
    from pvra_viz.kits.demo import demo_kit
    from pvra_viz.viewer.app import ViewerApp

    made = []

    def make(**options):
        made.append(ViewerApp(demo_kit(), port=0, annotations_root=tmp_path / "annotations",
                              evaluations_root=tmp_path / "evaluations", **options))
        return made[-1]

    yield make
    for a in made:
        a.stop()


def _wait(predicate, what: str, timeout_s: float = 30.0) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.02)


def test_two_tabs_annotate_one_capture(app, nema17_bop, tmp_path):  # noqa: F811
    capture = import_capture(nema17_bop, tmp_path)
    viewer = app(annotate_data=capture["out"])
    with headless_tab(viewer) as a, headless_tab(viewer) as b:
        pa, pb = a.panels["Annotate"], b.panels["Annotate"]
        for session, panel in ((a, pa), (b, pb)):
            session.view.value = "Annotate"
            _wait(lambda panel=panel: panel.frame is not None, "the first frame")
        kit = pa.recording.kit
        image = pa.frame.image
        T_true = true_pose(capture, kit, image, "housing")
        centre = T_true[:3, :3] @ kit.parts["housing"].mesh.bounding_box.centroid + T_true[:3, 3]
        assert pa.drop("housing", centre + np.array([0.008, -0.005, 0.0]))
        assert pa.snap("housing")
        snapped = viewer.poses.get(pa.frame.scene).pose(image, "housing")
        assert snapped.source == "snapped"
        assert mssd_m(kit.parts["housing"], snapped.T, T_true) <= 0.02 * kit.parts["housing"].diameter_m
        # Tab b shows a's work: its meter has the housing with the depth's agreement.
        _wait(lambda: "housing" in pb.quality, "tab b's meter")
        assert "| housing | snapped |" in pb.meter.content
        # One history for both: b's undo takes back a's snap.
        pb._history(back=True)
        assert viewer.poses.get(pa.frame.scene).pose(image, "housing").source == "manual"
        _wait(lambda: "| housing | manual |" in pa.meter.content, "tab a redrawn")


def test_a_capture_outside_the_write_roots_is_refused(app, nema17_bop, tmp_path):  # noqa: F811
    capture = import_capture(nema17_bop, tmp_path)
    viewer = app()  # no --annotate: the capture is not a folder this app may write
    with headless_tab(viewer) as tab:
        panel = tab.panels["Annotate"]
        assert not panel.open(str(capture["out"]))
        assert "outside the folders this app writes into" in panel.info.content
        assert panel.recording is None


@contextlib.contextmanager
def _annotate_view(viewer, step: int):
    """A headless tab on the Annotate view, showing the first image of ``step``."""
    with headless_tab(viewer) as tab:
        tab.view.value = "Annotate"
        panel = tab.panels["Annotate"]
        _wait(lambda: panel.frame is not None, "the first frame")
        panel.show(step, 0)
        yield panel


def test_propagate_fills_the_scenes_other_images_and_flags_the_one_to_look_at(app, moving_camera, tmp_path):  # noqa: F811
    """This image's poses reach every other image of the scene without poses, through the camera
    poses, snapped; an image with a pose already is left as it is; an image whose recorded camera
    pose is wrong is flagged, named in its meter, and Next flagged image goes there."""
    import json

    from tests.annotation.capture import unannotated_copy

    step = 3
    root, truth = unannotated_copy(moving_camera, tmp_path, step)
    scene = root / "train" / f"{step:06d}"
    cams = json.loads((scene / "scene_camera.json").read_text())
    images = sorted(int(k) for k in cams)
    bad, kept = images[2], images[3]
    cams[str(bad)]["cam_t_w2c"][1] += 40.0  # mm: this image's camera pose 4 cm off
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    viewer = app(annotate_data=root)
    with _annotate_view(viewer, step) as panel:
        assert panel.frame.image == images[0]
        for part, T in truth[images[0]].items():
            viewer.poses.set_pose(panel.frame.scene, images[0], part, T, "manual")
        mine = truth[kept]["housing"].copy()
        mine[:3, 3] += 0.001  # the user's own pose of one part in the last image: never overwritten
        viewer.poses.set_pose(panel.frame.scene, kept, "housing", mine, "manual")
        assert panel.flagged_button.disabled
        assert panel.propagate() == 2  # images 1 and 2; the last has a pose
        store = viewer.poses.get(panel.frame.scene)
        np.testing.assert_array_equal(store.pose(kept, "housing").T, mine)
        assert store.pose(kept, "carrier") is None
        good = store.pose(images[1], "housing")
        assert good.source == "propagated" and "camera poses" in good.note
        kit = panel.recording.kit
        for part in truth[images[0]]:
            assert mssd_m(kit.parts[part], store.pose(images[1], part).T, truth[images[1]][part]) \
                <= 0.02 * kit.parts[part].diameter_m
        assert panel.flagged == [(step, bad)] and not panel.flagged_button.disabled
        assert any(store.pose(bad, p).note.startswith("flagged: ") for p in truth[images[0]])
        assert panel.next_flagged()
        assert panel.frame.image == bad
        assert "flagged for a look" in panel.meter.content
        # The propagation is one edit: Undo takes it all back, and the user's own poses stay.
        panel._history(back=True)
        for image in (images[1], bad):
            assert not store.frames.get(image)
        np.testing.assert_array_equal(store.pose(kept, "housing").T, mine)
        assert store.pose(images[0], "housing") is not None
        panel._history(back=False)  # and Redo brings it all back
        assert store.pose(images[1], "housing").source == "propagated"
        assert sum(store.pose(bad, p) is not None for p in truth[images[0]]) == len(truth[images[0]])


def test_snap_in_the_view_leaves_the_placed_parts_points_to_them(app, nema17_bop, tmp_path):  # noqa: F811
    capture = import_capture(nema17_bop, tmp_path)
    viewer = app(annotate_data=capture["out"])
    with headless_tab(viewer) as a:
        panel = a.panels["Annotate"]
        a.view.value = "Annotate"
        _wait(lambda: panel.frame is not None, "the first frame")
        kit, image = panel.recording.kit, panel.frame.image
        from pvra_viz.datasets.bop import bop_obj_ids

        in_image = {e["obj_id"] for e in capture["truth"][str(image)]}
        names = [n for n, oid in bop_obj_ids(kit).items() if oid in in_image][:2]
        first, second = names
        for name in names:
            T_true = true_pose(capture, kit, image, name)
            centre = T_true[:3, :3] @ kit.parts[name].mesh.bounding_box.centroid + T_true[:3, 3]
            assert panel.drop(name, centre + np.array([0.004, -0.003, 0.0]))
        seen = []
        snapper = panel.snapper()
        real_snap = snapper.snap
        snapper.snap = lambda *args, **kw: seen.append(kw.get("placed")) or real_snap(*args, **kw)
        try:
            panel.snap(second)
        finally:
            snapper.snap = real_snap
        assert list(seen[0]) == [first]  # the other part placed, at its pose in the view
        np.testing.assert_array_equal(seen[0][first], panel.poses()[first])


def test_from_the_previous_frame_snaps_each_part_with_the_others_placed(app, moving_camera, tmp_path):  # noqa: F811
    """*From the previous frame* gives Snap the other parts where they are: snapped here already,
    or at their poses in the previous image."""
    from tests.annotation.capture import unannotated_copy

    step = 3
    root, truth = unannotated_copy(moving_camera, tmp_path, step, drop_camera_poses=True)
    viewer = app(annotate_data=root)
    with _annotate_view(viewer, step) as panel:
        first = panel.frame.image
        for part, T in truth[first].items():
            viewer.poses.set_pose(panel.frame.scene, first, part, T, "manual")
        panel.show(step, 1)
        seen = []
        snapper = panel.snapper()
        real_snap = snapper.snap

        def spy(frame, part, T, **kw):
            result = real_snap(frame, part, T, **kw)
            seen.append((part, kw.get("placed"), result.T_cam_part))
            return result

        snapper.snap = spy
        try:
            assert panel.from_previous()
        finally:
            snapper.snap = real_snap
        assert [part for part, _, _ in seen] == list(truth[first])
        for k, (part, placed, _) in enumerate(seen):
            assert set(placed) == set(truth[first]) - {part}
            done_here = {p: T for p, _, T in seen[:k]}
            for other, T_other in placed.items():
                np.testing.assert_array_equal(T_other, done_here.get(other, truth[first][other]))


def test_a_snap_lands_on_its_image_when_the_view_moves_on_meanwhile(app, moving_camera, tmp_path):  # noqa: F811
    """Snap runs on one of viser's threads for about a second; the Image slider moved meanwhile
    must not put the result on the image shown by then."""
    from tests.annotation.capture import unannotated_copy

    step = 3
    root, truth = unannotated_copy(moving_camera, tmp_path, step, drop_camera_poses=True)
    viewer = app(annotate_data=root)
    with _annotate_view(viewer, step) as panel:
        first = panel.frame.image
        part, T = next(iter(truth[first].items()))
        T_drop = T.copy()
        T_drop[:3, 3] += [0.004, -0.003, 0.002]
        viewer.poses.set_pose(panel.frame.scene, first, part, T_drop, "manual")
        snapper = panel.snapper()
        real_snap = snapper.snap

        def slow_snap(*args, **kw):
            result = real_snap(*args, **kw)
            panel.show(step, 1)  # the user moved on while it ran
            return result

        snapper.snap = slow_snap
        try:
            assert panel.snap(part)
        finally:
            snapper.snap = real_snap
        assert panel.frame.image != first
        annotation = viewer.poses.get(panel.frame.scene)
        assert annotation.pose(first, part).source == "snapped"
        assert annotation.pose(panel.frame.image, part) is None  # nothing put on the image shown


def test_a_part_takes_its_role_colour_in_each_scene(app, moving_camera, tmp_path):  # noqa: F811
    """The housing is step 2's target and step 3's base: its overlay changes colour with the scene."""
    from pvra_viz import roles
    from tests.annotation.capture import unannotated_copy

    root, _ = unannotated_copy(moving_camera, tmp_path, 4)  # steps 1-3 keep their poses
    viewer = app(annotate_data=root)
    with _annotate_view(viewer, 2) as panel:
        kit = panel.recording.kit
        assert (kit.step(2).target, kit.step(3).base) == ("housing", "housing")
        _wait(lambda: "housing" in panel.meshes, "the housing drawn")
        assert tuple(panel.meshes["housing"].color) == tuple(roles.TARGET_RGB)
        panel.show(3, 0)
        assert tuple(panel.meshes["housing"].color) == tuple(roles.BASE_RGB)


def test_the_rotation_taking_a_direction_onto_another_also_for_opposite_ones():
    """A drop turns the part's assembled up onto the table's normal; for opposite directions the
    half turn was about x (or y) whatever the direction, which does not take it onto its opposite."""
    from pvra_viz.viewer.annotate.panel import _rotation_between

    rng = np.random.default_rng(3)
    for a in [np.array([0.6, 0.0, 0.8]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), *rng.normal(size=(5, 3))]:
        a = a / np.linalg.norm(a)
        for b in (-a, a, rng.normal(size=3)):
            R = _rotation_between(a, b)
            np.testing.assert_allclose(R @ a, b / np.linalg.norm(b), atol=1e-12)
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) > 0
