"""``pvra-viz check-labels`` (issue 29.4): a wrong ground-truth pose comes first in labels.csv,
flagged; the right ones do not; the dataset is only read."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "pvra_viz.cli", "check-labels", *map(str, args), "--quiet"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_shifted_label_is_ranked_first_and_flagged(nema17_bop, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(nema17_bop, data)
    scene = data / "train" / "000003"
    gt = json.loads((scene / "scene_gt.json").read_text())
    # image 0's housing (the base at step 3) labelled 12 mm off along the camera's x
    entry = next(e for e in gt["0"] if e["obj_id"] == 3)
    entry["cam_t_m2c"][0] += 12.0
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    before = _hashes(data)
    out = tmp_path / "check"
    r = _run(data, "--out", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["samples"] == 12 and summary["failed"] == 0
    rows = list(csv.DictReader((out / "labels.csv").open()))
    assert len(rows) == summary["poses"] and rows[0]["sample_id"] == "000003/000000" and rows[0]["part"] == "housing"
    assert rows[0]["flagged"] == "True" and rows[0]["role"] == "base"
    assert float(rows[0]["move_mm"]) > 6 or float(rows[0]["agreement_before"]) < 0.7
    assert "flagged: 000003/000000 housing (base)" in r.stdout
    checked = [row for row in rows[1:] if row["agreement_before"]]
    wrong = [row for row in checked if row["flagged"] == "True"]
    assert len(wrong) <= 0.1 * len(checked), wrong[:5]  # the true labels stay quiet
    assert float(rows[0]["suspicion"]) >= max(float(row["suspicion"]) for row in rows[1:])
    assert _hashes(data) == before  # the dataset is only read

    # Two processes: the same labels.csv, byte for byte; a count of none is one line.
    r = _run(data, "--out", tmp_path / "check2", "--jobs", 2)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "check2" / "labels.csv").read_bytes() == (out / "labels.csv").read_bytes()
    r = _run(data, "--out", tmp_path / "check0", "--jobs", 0)
    assert r.returncode == 2 and r.stderr.strip() == "pvra-viz check-labels: --jobs 0: expected 1 or more"

    # The same --out again: its own folder; a folder of someone else's files: refused.
    assert _run(data, "--out", out, "--limit", 1).returncode == 0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    r = _run(data, "--out", foreign)
    assert r.returncode == 2 and "notes.txt" in r.stderr and (foreign / "notes.txt").read_text() == "mine"


def test_labels_csv_reads_back_and_a_bad_cell_is_named(tmp_path):
    import pytest

    from pvra_viz.annotation.check_labels import LabelCheck, LabelsError, labels_csv, read_labels_csv

    rows = [LabelCheck("000003/000000", 3, "housing", "base", 2.4, True, 12.1, 0.16, 0.41, 0.93, 6.0, 1.1, 0.8, 900,
                       "=snapped: moved 12.1 mm"),  # a note that looks like a formula: quoted in the file
            LabelCheck("000003/000001", 3, "carrier", "target", 0.0, False, None, None, None, None, None, None, 0.0, 0,
                       "outside the image: not checked")]
    path = tmp_path / "labels.csv"
    path.write_text(labels_csv(rows))
    assert read_labels_csv(path) == rows
    path.write_text(labels_csv(rows).replace(",True,", ",yes,", 1))
    with pytest.raises(LabelsError, match=r"labels.csv: line 2: column 'flagged': 'yes' is not True or False"):
        read_labels_csv(path)
    path.write_text("sample_id,part\n000003/000000,housing\n")
    with pytest.raises(LabelsError, match=r"line 1: no column 'suspicion', 'flagged'"):
        read_labels_csv(path)


def _die(keys):
    import os

    os._exit(1)  # a job killed (out of memory, say)


def test_a_job_that_dies_is_one_line_not_a_hang(nema17_bop, monkeypatch):
    """A worker process killed mid-check ends the run with the reason, never a hang."""
    import pytest

    from pvra_viz.annotation import check_labels as module
    from pvra_viz.datasets import open_dataset

    monkeypatch.setattr(module, "_check_in_worker", _die)  # what each job runs
    with pytest.raises(module.CheckLabelsError, match="--jobs 2 stopped"):
        module.check_labels(open_dataset(nema17_bop), limit=4, jobs=2)
