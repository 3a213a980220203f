"""`pvra-viz train --out DIR` into a folder that holds a previous run: refused unless --resume
or --overwrite; --overwrite replaces only the trainer's own files, and gives them back when the
new run fails before writing anything."""

from __future__ import annotations

import json

from pvra_viz.cli import main
from tests.models.conftest import ANNOTATIONS, tiny_set_args


def _snapshot(folder):
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*")) if p.is_file()}


def _old_run(folder):
    folder.mkdir()
    (folder / "last.pth.tar").write_bytes(b"last weeks' weights")
    (folder / "best.pth.tar").write_bytes(b"the best of them")
    (folder / "log.jsonl").write_text('{"epoch": 1}\n')
    (folder / "notes.md").write_text("what I tried")
    return folder


def test_training_into_a_previous_run_is_refused_and_changes_nothing(demo_small, tmp_path, capsys):
    out = _old_run(tmp_path / "run")
    before = _snapshot(out)
    rc = main(["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1",
               "--out", str(out), "--quiet", *tiny_set_args()])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert f"{out}: holds a previous run (log.jsonl, last.pth.tar, best.pth.tar)" in err
    assert "--resume" in err and "--overwrite" in err
    assert _snapshot(out) == before
    (out / "last.pth.tar").unlink()  # --resume with nothing to resume from would start afresh into the old log
    before = _snapshot(out)
    rc = main(["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1",
               "--out", str(out), "--resume", "--quiet", *tiny_set_args()])
    assert rc == 2 and "no last.pth.tar to resume from" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_overwrite_replaces_the_old_run_and_keeps_other_files(demo_small, tmp_path, capsys):
    out = _old_run(tmp_path / "run")
    notes = _snapshot(out)["notes.md"]
    # a run that fails before training (no such dataset) gives the old run back untouched
    before = _snapshot(out)
    rc = main(["train", "--data", str(tmp_path / "nothing"), "--annotations", str(ANNOTATIONS), "--epochs", "1",
               "--out", str(out), "--overwrite", "--quiet"])
    assert rc == 2 and "Traceback" not in capsys.readouterr().err
    assert _snapshot(out) == before and sorted(p.name for p in out.iterdir()) == sorted(before)
    rc = main(["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
               "--limit", "4", "--out", str(out), "--overwrite", "--quiet", *tiny_set_args()])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["best.pth.tar", "last.pth.tar", "log.jsonl", "notes.md"]
    assert [json.loads(line)["epoch"] for line in (out / "log.jsonl").read_text().splitlines()] == [1]  # not appended
    assert (out / "best.pth.tar").read_bytes() != b"the best of them"  # no validation: best = the new last
    assert _snapshot(out)["notes.md"] == notes


def test_resume_with_other_model_settings_is_refused_and_changes_nothing(demo_small, tmp_path, capsys):
    from pvra_viz.cli import main

    out = tmp_path / "run"
    common = ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
              "--limit", "4", "--out", str(out), "--quiet"]
    assert main([*common, *tiny_set_args()]) == 0
    before = (out / "last.pth.tar").read_bytes()
    capsys.readouterr()
    rc = main([*common, "--epochs", "2", "--resume", *tiny_set_args(), "--set", "plane_distance_m=0.01"])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume" in err and "plane_distance_m" in err and len(err.strip().splitlines()) == 1, err
    assert (out / "last.pth.tar").read_bytes() == before
