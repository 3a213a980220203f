"""PoseStore (issue 29.2's undo / redo, drafts that survive a reload, two writers that never lose
each other's work, and 29.3's output that never replaces a scene_gt.json it did not write)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pvra_viz import geometry
from pvra_viz.annotation.pose_store import DRAFT_NAME, PoseEditError, PoseStore, StaleDraftError


def _T(x: float) -> np.ndarray:
    return geometry.make_T(geometry.rotation_about_axis(np.array([0.0, 0.0, 1.0]), x)[:3, :3], np.array([x, 0.0, 0.4]))


@pytest.fixture
def scene(nema17_bop, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(nema17_bop, root)
    return root / "train" / "000003"


def test_edits_undo_redo_and_the_draft_survives_a_restart(scene, nema17_kit):
    store = PoseStore()
    heard = []
    store.subscribe(lambda s, im, part: heard.append((im, part)))
    loaded = store.get(scene, nema17_kit)
    assert loaded.pose(0, "housing").source == "loaded"  # the scene's own poses to start from
    store.set_pose(scene, 0, "housing", _T(0.1), "snapped", residual_mm=1.2, agreement=0.97)
    store.set_pose(scene, 0, "carrier", _T(0.2))
    assert heard == [(0, "housing"), (0, "carrier")]
    assert store.undo(scene).part == "carrier" and store.get(scene).pose(0, "carrier").source == "loaded"
    assert store.redo(scene).part == "carrier" and np.allclose(store.get(scene).pose(0, "carrier").T, _T(0.2))
    store.undo(scene)
    # A new process (a restart) reads the draft: the poses and the history are there.
    again = PoseStore().get(scene, nema17_kit)
    entry = again.pose(0, "housing")
    assert np.allclose(entry.T, _T(0.1)) and entry.source == "snapped" and entry.agreement == 0.97
    assert [e.part for e in again.undo] == ["housing"] and [e.part for e in again.redo] == ["carrier"]
    with pytest.raises(PoseEditError, match="not a rigid pose"):
        store.set_pose(scene, 0, "housing", np.full((4, 4), np.nan))


def test_two_apps_on_one_scene_never_overwrite_each_other(scene, nema17_kit):
    a, b = PoseStore(), PoseStore()
    a.get(scene, nema17_kit)
    b.get(scene, nema17_kit)
    a.set_pose(scene, 1, "cover", _T(0.3))
    with pytest.raises(StaleDraftError, match="another app"):
        b.set_pose(scene, 1, "carrier", _T(0.4))
    assert np.allclose(b.get(scene).pose(1, "cover").T, _T(0.3))  # b adopted a's work ...
    b.set_pose(scene, 1, "carrier", _T(0.4))  # ... and its edit goes through on top of it
    reread = PoseStore().get(scene)
    assert np.allclose(reread.pose(1, "cover").T, _T(0.3)) and np.allclose(reread.pose(1, "carrier").T, _T(0.4))


def test_save_writes_beside_a_scene_gt_it_did_not_write(scene, nema17_kit):
    store = PoseStore()
    store.get(scene, nema17_kit)
    store.set_pose(scene, 0, "housing", _T(0.1), "snapped", residual_mm=0.8)
    original = (scene / "scene_gt.json").read_bytes()
    written = store.save(scene, nema17_kit)
    assert written.name == "scene_gt.annotated.json" and (scene / "scene_gt.json").read_bytes() == original
    gt = json.loads(written.read_text())
    housing = next(p for p in gt["0"] if p["obj_id"] == 3)
    assert np.allclose(geometry.T_from_bop(housing["cam_R_m2c"], housing["cam_t_m2c"]), _T(0.1), atol=1e-9)
    provenance = json.loads((scene / "scene_annotation.json").read_text())
    assert provenance["0"]["housing"]["source"] == "snapped" and provenance["0"]["housing"]["residual_mm"] == 0.8
    assert store.save(scene, nema17_kit) == written  # its own file it replaces


def test_an_unreadable_draft_is_kept_aside_and_named(scene, nema17_kit):
    (scene / DRAFT_NAME).write_text("{not json")
    store = PoseStore()
    annotation = store.get(scene, nema17_kit)
    assert annotation.pose(0, "housing").source == "loaded"
    assert any("could not be read" in n and "unreadable" in n for n in store.notes[scene.resolve()])
    assert any(p.name.startswith(DRAFT_NAME + ".unreadable-") for p in scene.iterdir())


def test_a_stale_app_cannot_save_over_the_poses_another_app_saved(scene, nema17_kit):
    import json

    from pvra_viz.datasets.bop import bop_obj_ids

    a, b = PoseStore(), PoseStore()
    a.get(scene, nema17_kit)
    b.get(scene, nema17_kit)
    b.set_pose(scene, 0, "housing", _T(0.2))
    written = b.save(scene, nema17_kit)
    saved = written.read_bytes()
    with pytest.raises(StaleDraftError, match="nothing was saved"):
        a.save(scene, nema17_kit)  # a never saw b's edit: its empty state would have replaced it
    assert written.read_bytes() == saved
    assert np.allclose(a.get(scene).pose(0, "housing").T, _T(0.2))  # a shows b's work now ...
    assert a.save(scene, nema17_kit) == written  # ... and saving it saves b's poses, as they were
    assert written.read_bytes() == saved
    housing = {e["obj_id"]: e for e in json.loads(saved)["0"]}[bop_obj_ids(nema17_kit)["housing"]]
    assert np.allclose(housing["cam_t_m2c"], _T(0.2)[:3, 3] * 1000.0)


def test_an_undo_with_nothing_to_undo_leaves_the_other_app_free_to_edit(scene, nema17_kit):
    a, b = PoseStore(), PoseStore()
    a.get(scene, nema17_kit)
    b.get(scene, nema17_kit)
    assert a.undo(scene) is None and a.redo(scene) is None
    b.set_pose(scene, 1, "cover", _T(0.3))  # no StaleDraftError: a changed nothing
    assert np.allclose(PoseStore().get(scene).pose(1, "cover").T, _T(0.3))


def test_only_if_absent_never_replaces_a_pose_placed_meanwhile(scene, nema17_kit):
    store = PoseStore()
    store.get(scene, nema17_kit)
    store.set_pose(scene, 7, "cover", _T(0.3))  # placed by hand while a propagation ran
    assert store.set_pose(scene, 7, "cover", _T(0.5), "propagated", only_if_absent=True) is None
    assert np.allclose(store.get(scene).pose(7, "cover").T, _T(0.3))
    assert [e.part for e in store.get(scene).undo][-1:] == ["cover"] and len(store.get(scene).undo) == 1
    assert store.set_pose(scene, 7, "carrier", _T(0.5), "propagated", only_if_absent=True) is not None


def test_several_poses_as_one_edit_one_draft_and_a_history_counted_in_steps(scene, nema17_kit, monkeypatch):
    import pvra_viz.annotation.pose_store as pose_store

    store = PoseStore()
    store.get(scene, nema17_kit)
    store.set_pose(scene, 0, "cover", _T(0.1))  # the user's edit before
    writes = []
    real_write = store._write_draft
    monkeypatch.setattr(store, "_write_draft", lambda a: writes.append(1) or real_write(a))
    poses = [(im, part, _T(0.01 * im), f"from image 0 ({part})") for im in (21, 22, 23) for part in ("housing", "carrier")]
    assert store.set_poses(scene, poses, "propagated") == 6
    assert len(writes) == 1  # one draft, not one a pose
    again = PoseStore().get(scene)  # the group survives a restart
    assert [e.group for e in again.undo][-6:] == [again.undo[-1].group] * 6 and again.undo[-1].group
    store.undo(scene)
    assert all(store.get(scene).pose(im, "housing") is None for im in (21, 22, 23))
    assert np.allclose(store.get(scene).pose(0, "cover").T, _T(0.1))  # the edit before stays
    store.redo(scene)
    assert np.allclose(store.get(scene).pose(23, "carrier").T, _T(0.23))
    with pytest.raises(PoseEditError, match="not a rigid pose"):  # checked before anything is applied
        store.set_poses(scene, [(5, "cover", _T(0.2), ""), (6, "cover", np.full((4, 4), np.nan), "")], "propagated")
    assert store.get(scene).pose(5, "cover") is None
    # The history keeps MAX_HISTORY steps, a group counted once.
    monkeypatch.setattr(pose_store, "MAX_HISTORY", 3)
    for k in range(3):
        store.set_pose(scene, 9, "cover", _T(0.2 + 0.01 * k))
    assert len(store.get(scene).undo) == 3
    store.set_poses(scene, [(10, "cover", _T(0.3), ""), (11, "cover", _T(0.3), "")], "propagated")
    assert len(store.get(scene).undo) == 4  # 2 single edits and the group of 2
