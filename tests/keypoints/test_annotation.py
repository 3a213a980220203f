"""Editing a part's keypoints: commands, undo/redo, FPS protection of manual edits, checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pvra_viz.keypoints.annotation import (KeypointAnnotation, KeypointEditError, ManualOverwriteError,
                                           initial_annotation)
from pvra_viz.keypoints.checks import check_keypoints
from pvra_viz.keypoints.fps import FPSSettings


@pytest.fixture
def ann(demo):
    return initial_annotation("demo", demo.parts["housing"])


def test_a_fresh_part_has_8_fps_keypoints_on_the_surface(ann):
    assert ann.state.k == 8
    assert all(kp.origin == "fps" and not kp.fixed for kp in ann.state.keypoints)
    assert ann.surface.distance(ann.state.points).max() < 1e-12
    assert not ann.can_undo() and ann.dirty  # never saved


def test_click_drag_type_are_manual_and_fixed_and_undo_redo_walks_the_history(ann):
    start = ann.state
    uid = start.keypoints[2].uid
    hit = ann.surface.cast_ray([0.1, -0.005, 0.012], [-1, 0, 0])
    assert ann.move_to_surface(uid, hit)
    after_click = ann.state
    kp = ann.state.keypoints[2]
    assert kp.origin == "manual" and kp.fixed
    np.testing.assert_array_equal(kp.xyz, hit.point)
    assert (kp.face, kp.barycentric) == (hit.face, tuple(hit.barycentric))

    ann.snap(uid, [0.03, 0.0, 0.015])  # a gizmo released outside the part snaps back onto it
    after_drag = ann.state
    assert ann.surface.distance(ann.state.points[2:3])[0] < 1e-12
    assert abs(ann.state.keypoints[2].position[0] - 0.021) < 1e-9  # onto the outer wall x = 21 mm

    ann.set_position(uid, [0.001, 0.002, 0.003])  # typed: exact, even off the surface
    assert ann.state.keypoints[2].position == (0.001, 0.002, 0.003)

    assert ann.undo() == "set #2" and ann.state == after_drag
    assert ann.undo() == "drag #2" and ann.state == after_click
    assert ann.undo() == "move #2" and ann.state == start
    assert ann.undo() is None and ann.state == start
    assert ann.redo() == "move #2" and ann.state == after_click
    # A new edit drops the redo branch.
    ann.delete(uid)
    assert not ann.can_redo() and ann.state.k == 7


def test_edits_address_keypoints_by_uid_even_after_reorder_and_delete(ann):
    uids = [kp.uid for kp in ann.state.keypoints]
    ann.reorder(uids[5], 0)
    assert [kp.uid for kp in ann.state.keypoints][:2] == [uids[5], uids[0]]
    ann.delete(uids[0])
    ann.set_fixed(uids[3], True)
    assert ann.state.keypoints[ann.state.index_of(uids[3])].fixed
    with pytest.raises(KeypointEditError, match="no longer exists"):
        ann.set_fixed(uids[0], True)
    new = ann.add()
    assert ann.state.keypoints[-1].uid == new and ann.state.k == 8
    manual = ann.add([0.0, 0.0, 0.5])  # placed by hand: nearest surface point, manual
    kp = ann.state.keypoints[-1]
    assert kp.uid == manual and kp.origin == "manual" and ann.surface.distance(kp.xyz[None])[0] < 1e-12
    with pytest.raises(KeypointEditError, match="3 finite numbers"):
        ann.set_position(manual, [0, float("nan"), 0])


def test_fps_never_silently_overwrites_a_manual_edit(ann):
    uid = ann.state.keypoints[1].uid
    ann.set_position(uid, [0.021, 0.0, 0.01])
    before = ann.state
    with pytest.raises(ManualOverwriteError, match="#1") as e:
        ann.rerun_fps("all")
    assert e.value.indices == (1,) and ann.state == before
    # Unfixed-only keeps the manual one exactly and resamples the rest around it.
    ann.rerun_fps("unfixed", settings=FPSSettings(seed=5))
    assert ann.state.keypoints[1] == before.keypoints[1]
    assert ann.state.k == 8 and all(kp.origin == "fps" for i, kp in enumerate(ann.state.keypoints) if i != 1)
    assert ann.state.settings.seed == 5
    # Unfixing a manual keypoint does not make it fair game either.
    ann.set_fixed(uid, False)
    with pytest.raises(ManualOverwriteError):
        ann.rerun_fps("unfixed")
    ann.rerun_fps("all", k=12, force=True)
    assert ann.state.k == 12 and all(kp.origin == "fps" for kp in ann.state.keypoints)


def test_unfixed_fps_grows_and_shrinks_around_fixed_keypoints(ann):
    fixed_uid = ann.state.keypoints[6].uid
    ann.set_fixed(fixed_uid, True)
    kept = ann.state.keypoints[6]
    ann.rerun_fps("unfixed", k=4)
    assert ann.state.k == 4 and kept in ann.state.keypoints
    ann.rerun_fps("unfixed", k=10)
    assert ann.state.k == 10 and kept in ann.state.keypoints
    with pytest.raises(KeypointEditError, match="K = 0 is out of bounds"):
        ann.rerun_fps("unfixed", k=0)


def test_draft_round_trip_keeps_state_history_and_saved_mark(ann, demo):
    ann.set_position(ann.state.keypoints[0].uid, [0.0, 0.0, 0.031])
    ann.mark_saved()
    ann.delete(ann.state.keypoints[3].uid)
    ann.undo()
    text = json.dumps(ann.to_draft())
    back = KeypointAnnotation.from_draft(json.loads(text), "demo", demo.parts["housing"])
    assert back.state == ann.state and back.saved == ann.saved and not back.dirty
    assert [lbl for lbl, _ in back.undo_stack] == [lbl for lbl, _ in ann.undo_stack]
    assert back.redo() == "delete #3" and back.state.k == 7 and back.dirty
    assert back.add() not in [kp.uid for s in (ann.state, *(s for _, s in ann.undo_stack)) for kp in s.keypoints]


def test_checks_name_the_problem(demo, nema17):
    d = 0.05
    pts = np.array([[0, 0, 0], [0.001, 0, 0], [0.02, 0, 0], [0.03, 0, 0]], float)
    kinds = {c.kind: c for c in check_keypoints(pts, d)}
    assert kinds["too_close"].indices == (0, 1) and "1.00 mm apart" in kinds["too_close"].message
    assert "collinear" in kinds
    flat = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0.0001]], float)
    kinds = {c.kind: c for c in check_keypoints(flat, d)}
    assert "coplanar" in kinds and "collinear" not in kinds
    kinds = {c.kind for c in check_keypoints(flat, d, surface_distances=np.array([0, 0, 2e-5, 0]))}
    assert "off_surface" in kinds
    assert {c.kind for c in check_keypoints(flat[:2], d)} == {"too_few"}

    # Symmetry: keypoints off the axis of a symmetric part are flagged as a note, one on it not.
    ann = initial_annotation("nema17", nema17.parts["cover"])
    sym = [c for c in ann.checks() if c.kind == "symmetry"]
    assert len(sym) == 1 and sym[0].severity == "note" and "ambiguous" in sym[0].message
    on_axis = ann.state.keypoints[0].uid
    ann.set_position(on_axis, [0.0, 0.0, 0.0])
    sym = [c for c in ann.checks() if c.kind == "symmetry"][0]
    assert 0 not in sym.indices and set(sym.indices) == set(range(1, 8))
    off = [c for c in ann.checks() if c.kind == "off_surface"][0]  # the cover has a hole on its axis
    assert off.indices == (0,)


def test_no_symmetry_note_for_a_part_without_declared_symmetries(demo):
    part = demo.parts["carrier"]
    part_nosym = type(part)("carrier", part.mesh)
    ann = initial_annotation("demo", part_nosym)
    assert not [c for c in ann.checks() if c.kind == "symmetry"]
