"""KeypointStore: one truth across tabs, serialised edits, drafts that survive a restart."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from pvra_viz.io import UnsafePathError
from pvra_viz.keypoints import files
from pvra_viz.keypoints.store import KeypointStore
from pvra_viz.kits.demo import demo_kit
from pvra_viz.kits.spec import Kit


def test_concurrent_edits_from_many_tabs_are_all_kept(demo, tmp_path):
    store = KeypointStore(tmp_path)
    heard = []
    store.subscribe(heard.append)
    ann = store.get(demo, "housing")
    uids = [kp.uid for kp in ann.state.keypoints]
    targets = {}

    def tab(t: int) -> None:
        for j in range(10):
            z = 0.001 + 0.0025 * j + 0.0001 * t
            targets[(t, j)] = z
            store.edit(demo, "housing", lambda a, t=t, z=z: a.set_position(uids[t], [0.021, 0.0, z]), client_id=t)

    threads = [threading.Thread(target=tab, args=(t,)) for t in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    ann = store.get(demo, "housing")
    assert len(ann.undo_stack) == 80  # none lost
    revisions = sorted(c.revision for c in heard)
    assert revisions == list(range(revisions[0], revisions[0] + 80))  # every edit heard, once
    # Each tab's keypoint ended at that tab's last position.
    for t in range(8):
        assert ann.state.keypoints[t].position == (0.021, 0.0, targets[(t, 9)])
    # Undoing everything walks back to the start, one edit at a time.
    for _ in range(80):
        store.undo(demo, "housing")
    assert all(kp.origin == "fps" for kp in store.get(demo, "housing").state.keypoints)


def test_unsaved_edits_and_history_survive_a_server_restart(demo, tmp_path):
    store = KeypointStore(tmp_path)
    first = store.get(demo, "cover").state
    uid = first.keypoints[0].uid
    store.edit(demo, "cover", lambda a: a.set_position(uid, [0.0, 0.021, 0.004]))
    store.edit(demo, "cover", lambda a: a.delete(a.state.keypoints[-1].uid))
    draft = tmp_path / "demo" / "cover" / "keypoints.draft.json"
    assert json.loads(draft.read_text())["state"]["keypoints"][0]["position"] == [0.0, 0.021, 0.004]

    restarted = KeypointStore(tmp_path)  # a new server process on the same folder
    ann = restarted.get(demo_kit(), "cover")
    assert ann.state.k == 7 and ann.state.keypoints[0].position == (0.0, 0.021, 0.004) and ann.dirty
    restarted.undo(demo, "cover")
    restarted.undo(demo, "cover")
    assert restarted.get(demo, "cover").state == first


def test_export_clears_the_unsaved_mark_and_a_fresh_store_reads_the_export(demo, tmp_path):
    store = KeypointStore(tmp_path)
    assert store.get(demo, "carrier").dirty
    paths = store.export(demo, "carrier")
    assert not store.get(demo, "carrier").dirty
    assert (tmp_path / "demo" / "carrier" / "farthest.txt") in paths
    (tmp_path / "demo" / "carrier" / "keypoints.draft.json").unlink()
    again = KeypointStore(tmp_path).get(demo, "carrier")
    np.testing.assert_array_equal(again.state.points, store.get(demo, "carrier").state.points)
    assert not again.dirty
    # Importing is an undoable edit; the warnings come back.
    pts = again.state.points
    np.savetxt(tmp_path / "plain_farthest.txt", pts)
    plain = tmp_path / "plain"
    plain.mkdir()
    np.savetxt(plain / "farthest.txt", pts[::-1])
    assert store.import_folder(demo, "carrier", plain) == []
    np.testing.assert_array_equal(store.get(demo, "carrier").state.points, pts[::-1])
    store.undo(demo, "carrier")
    np.testing.assert_array_equal(store.get(demo, "carrier").state.points, pts)


def test_a_reloaded_kit_with_the_same_name_keeps_its_keypoints(demo, tmp_path):
    store = KeypointStore(tmp_path)
    uid = store.get(demo, "sun_gear").state.keypoints[0].uid
    store.edit(demo, "sun_gear", lambda a: a.set_fixed(uid, True))
    reloaded = demo_kit()
    ann = store.get(reloaded, "sun_gear")
    assert ann.part is reloaded.parts["sun_gear"] and ann.state.keypoints[0].fixed
    assert not ann.mesh_changed
    with pytest.raises(Exception, match="has no part 'nope'"):
        store.get(reloaded, "nope")


def test_unsafe_kit_names_never_write_outside_the_root(demo, tmp_path):
    root = tmp_path / "annotations"
    evil = Kit("../../outside", demo.parts, demo.order, demo.base)
    store = KeypointStore(root)
    ann = store.get(evil, "cover")
    assert any("cannot be saved" in n for n in store.notes(evil.name, "cover"))
    store.edit(evil, "cover", lambda a: a.delete(a.state.keypoints[0].uid))  # in memory only
    with pytest.raises(UnsafePathError):
        store.export(evil, "cover")
    with pytest.raises(UnsafePathError):
        store.zip_bytes(evil)
    assert ann.state.k == 7
    assert not any(tmp_path.rglob("*.txt")) and not any(tmp_path.rglob("*.json"))


def test_a_broken_draft_is_kept_aside_and_reported(demo, tmp_path):
    folder = tmp_path / "demo" / "cover"
    folder.mkdir(parents=True)
    (folder / files.DRAFT_NAME).write_text("{ not json")
    store = KeypointStore(tmp_path)
    assert store.get(demo, "cover").state.k == 8
    notes = store.notes("demo", "cover")
    assert any("could not be read" in n for n in notes)
    assert list(folder.glob("keypoints.draft.unreadable-*.json"))
