"""Two app instances (two KeypointStores, two processes) on one annotations folder: no edit of
either is silently overwritten; a write based on a stale draft is refused with what the other wrote."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pvra_viz.keypoints.store import KeypointStore, StaleDraftError
from pvra_viz.kits.demo import demo_kit

ROOT = Path(__file__).resolve().parents[2]


def test_an_edit_based_on_a_stale_draft_is_refused_and_shows_what_the_other_wrote(demo, tmp_path):
    a, b = KeypointStore(tmp_path), KeypointStore(tmp_path)
    uids = [kp.uid for kp in a.get(demo, "cover").state.keypoints]
    b.get(demo, "cover")  # both opened the part (B from A's draft-less start: the same FPS keypoints)
    a.edit(demo, "cover", lambda ann: ann.set_position(uids[0], [0.0, 0.021, 0.004]))
    heard = []
    b.subscribe(heard.append)
    with pytest.raises(StaleDraftError) as e:
        b.edit(demo, "cover", lambda ann: ann.set_position(uids[1], [0.0, -0.021, 0.004]))
    draft = tmp_path / "demo" / "cover" / "keypoints.draft.json"
    assert str(draft) in str(e.value) and "another pvra-viz instance" in str(e.value)
    assert "not applied" in str(e.value)
    # B now holds what A wrote (and its tabs hear about it); B's refused edit is nowhere.
    assert b.get(demo, "cover").state == a.get(demo, "cover").state
    assert heard and heard[-1].part_name == "cover"
    assert any("another pvra-viz instance" in n for n in b.notes("demo", "cover"))
    assert json.loads(draft.read_text())["state"]["keypoints"][1]["position"] != [0.0, -0.021, 0.004]
    # Made again, B's edit lands on top of A's; then A is the stale one.
    b.edit(demo, "cover", lambda ann: ann.set_position(uids[1], [0.0, -0.021, 0.004]))
    assert not any("another pvra-viz instance" in n for n in b.notes("demo", "cover"))
    with pytest.raises(StaleDraftError):
        a.undo(demo, "cover")
    # After a restart both edits are there, in order.
    c = KeypointStore(tmp_path).get(demo_kit(), "cover")
    assert c.state.keypoints[0].position == (0.0, 0.021, 0.004)
    assert c.state.keypoints[1].position == (0.0, -0.021, 0.004)
    assert [label for label, _ in c.undo_stack] == ["set #0", "set #1"]


def test_sync_adopts_the_other_instances_draft_without_an_edit(demo, tmp_path):
    a, b = KeypointStore(tmp_path), KeypointStore(tmp_path)
    uid = a.get(demo, "housing").state.keypoints[0].uid
    b.get(demo, "housing")
    assert not b.sync(demo, "housing")  # nothing written yet
    a.edit(demo, "housing", lambda ann: ann.set_fixed(uid, True))
    assert b.sync(demo, "housing")
    assert b.get(demo, "housing").state.keypoints[0].fixed
    assert not b.sync(demo, "housing")


_WORKER = r"""
import sys
sys.path.insert(0, {root!r})
from pvra_viz.keypoints.store import KeypointStore, StaleDraftError
from pvra_viz.kits.demo import demo_kit
kit = demo_kit()
store = KeypointStore({folder!r})
t = {t}
for j in range({n}):
    while True:  # what a user does after "not applied": look at the new state, make the edit again
        try:
            uid = store.get(kit, "housing").state.keypoints[t].uid
            store.edit(kit, "housing", lambda a: a.set_position(uid, [0.021, 0.0, 0.001 * (j + 1) + 0.0001 * t]))
            break
        except StaleDraftError:
            pass
print("done")
"""


def test_two_processes_editing_one_part_lose_nothing(demo, tmp_path):
    KeypointStore(tmp_path).export(demo, "housing")  # both start from the same exported keypoints
    n = 25
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER.format(root=str(ROOT), folder=str(tmp_path), t=t, n=n)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for t in (0, 1)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0 and b"done" in out, err.decode()
    ann = KeypointStore(tmp_path).get(demo_kit(), "housing")  # a restart reads the draft
    # Every edit of both processes is in the history (plus the export's), and each process's
    # keypoint ended where that process last put it.
    assert sum(label.startswith("set #0") for label, _ in ann.undo_stack) == n
    assert sum(label.startswith("set #1") for label, _ in ann.undo_stack) == n
    assert ann.state.keypoints[0].position == (0.021, 0.0, 0.001 * n)
    assert ann.state.keypoints[1].position == (0.021, 0.0, 0.001 * n + 0.0001)
