"""An export writes one consistent set: the files a previous export wrote and this one does not
are removed (K = 12 after K = 8 leaves no 8-row farthest.txt); the user's own files never change."""

from __future__ import annotations

import json

import numpy as np

from pvra_viz.cli import main
from pvra_viz.keypoints import files
from pvra_viz.keypoints.store import KeypointStore

PART = "carrier"


def _snapshot(folder, names):
    return {n: (folder / n).read_bytes() for n in names}


def test_export_k12_after_k8_removes_the_old_set_and_keeps_the_users_files(demo, tmp_path):
    store = KeypointStore(tmp_path)
    store.export(demo, PART)
    folder = tmp_path / "demo" / PART
    assert (folder / "farthest.txt").is_file() and (folder / "farthest_8.txt").is_file()
    # The user's own files in the folder: notes, a keypoint file of their own, a copy of farthest.txt.
    (folder / "notes.md").write_text("checked by hand on Monday\n")
    (folder / "farthest_16.txt").write_text("0 0 0\n" * 16)
    (folder / "farthest_backup.txt").write_bytes((folder / "farthest.txt").read_bytes())
    user = _snapshot(folder, ["notes.md", "farthest_16.txt", "farthest_backup.txt"])

    store.edit(demo, PART, lambda a: a.rerun_fps("all", k=12, force=True))
    store.export(demo, PART)
    names = sorted(p.name for p in folder.iterdir() if not p.name.startswith("keypoints.draft"))
    assert names == sorted(["farthest_12.txt", "corners.txt", "center.txt", "radius.txt", "keypoints.json",
                            "notes.md", "farthest_16.txt", "farthest_backup.txt"])
    assert _snapshot(folder, user) == user  # nothing of the user's changed
    meta = json.loads((folder / "keypoints.json").read_text())
    assert meta["k"] == 12 and sorted(meta["files"]) == ["center.txt", "corners.txt", "farthest_12.txt", "radius.txt"]
    assert np.loadtxt(folder / "farthest_12.txt").shape == (12, 3)
    # The user's farthest_16.txt is not this export's: left, and the tab says so.
    assert any("farthest_16.txt" in n and "left as it is" in n for n in store.notes("demo", PART))
    # Read back (a restart): the 12 keypoints, no warning about a mixed set.
    (folder / files.DRAFT_NAME).unlink()
    imported = files.read_export(folder, demo.parts[PART])
    assert imported.state.k == 12 and imported.warnings == []

    # Back to K = 8: farthest_12.txt goes, farthest.txt and farthest_8.txt come back.
    store.edit(demo, PART, lambda a: a.rerun_fps("all", k=8, force=True))
    store.export(demo, PART)
    assert not (folder / "farthest_12.txt").exists()
    assert np.loadtxt(folder / "farthest.txt").shape == (8, 3)
    assert _snapshot(folder, user) == user


def test_a_file_the_user_changed_after_the_export_is_never_removed(demo, tmp_path, capsys):
    out = tmp_path / "annotations"
    assert main(["keypoints", "--kit", "demo", "--part", PART, "--out", str(out)]) == 0
    folder = out / "demo" / PART
    edited = "0.001 0.002 0.003\n" * 8
    (folder / "farthest.txt").write_text(edited)  # the user edited the exported file by hand
    capsys.readouterr()
    assert main(["keypoints", "--kit", "demo", "--part", PART, "--k", "12", "--force", "--out", str(out)]) == 0
    assert (folder / "farthest.txt").read_text() == edited
    assert not (folder / "farthest_8.txt").exists()  # unchanged since the export wrote it: removed
    assert json.loads((folder / "keypoints.json").read_text())["k"] == 12
    out_text = capsys.readouterr().out
    assert "farthest.txt: left as it is (changed since the previous export wrote it)" in out_text
