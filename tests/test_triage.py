"""Failure triage: reading samples.csv, filters, worst-first ranking, method disagreements,
tags and notes on disk."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pvra_viz import triage
from pvra_viz.triage import Filter, TriageError, disagreements, filter_rows, read_samples_csv

HEADER = ["method", "sample_id", "step", "target", "base", "mssd_target_mm", "mssd_assembly_mm", "e_target",
          "e_assembly", "e_step", "pass", "iou_target", "iou_base", "time_s", "failure"]


def _write(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for r in rows:
            w.writerow(r)
    return path


def _row(method, sid, step, target, e, failure=""):
    if e is None:
        return [method, sid, step, target, "motor", "", "", "", "", "", "0", "", "", "0.01", failure]
    return [method, sid, step, target, "motor", e * 50, e * 50, e, e, e, int(e < 0.15), 0.9, 0.8, 0.01, ""]


@pytest.fixture
def table(tmp_path):
    return _write(tmp_path / "samples.csv", [
        _row("A", "stage_1/0", 1, "sun_gear", 0.02), _row("A", "stage_1/1", 1, "sun_gear", 0.30),
        _row("A", "stage_2/0", 2, "housing", None, "voting failed"), _row("A", "stage_2/1", 2, "housing", 0.16),
        _row("B", "stage_1/0", 1, "sun_gear", 0.40), _row("B", "stage_1/1", 1, "sun_gear", 0.01),
        _row("B", "stage_2/0", 2, "housing", 0.05), _row("B", "stage_2/1", 2, "housing", 0.20)])


def test_rank_is_worst_first_with_missing_poses_before_any_error(table):
    rows = read_samples_csv(table)
    shown = filter_rows(rows, Filter(method="A"))
    assert [r.sample_id for r in shown] == ["stage_2/0", "stage_1/1", "stage_2/1", "stage_1/0"]
    assert shown[0].outcome == "no pose" and shown[0].failure == "voting failed"
    assert shown[1].e_step == pytest.approx(0.30) and not shown[1].passed
    assert shown[-1].passed


def test_each_filter(table):
    rows = read_samples_csv(table)
    ids = lambda f, tags=None: [r.sample_id for r in filter_rows(rows, f, tags)]  # noqa: E731
    assert ids(Filter(method="A", steps=frozenset({1}))) == ["stage_1/1", "stage_1/0"]
    assert ids(Filter(method="A", outcome="fail")) == ["stage_1/1", "stage_2/1"]
    assert ids(Filter(method="A", outcome="pass")) == ["stage_1/0"]
    assert ids(Filter(method="A", outcome="no pose")) == ["stage_2/0"]
    assert ids(Filter(method="A", failure="voting failed")) == ["stage_2/0"]
    assert ids(Filter(method="B", target="housing")) == ["stage_2/1", "stage_2/0"]
    assert ids(Filter(method="A", e_min=0.1, e_max=0.2)) == ["stage_2/1"]
    assert ids(Filter(method="A", e_min=0.2)) == ["stage_2/0", "stage_1/1"]  # open above: no pose counts as worst
    assert ids(Filter(method="B", tag="occluded"), {"stage_2/0": ["occluded"]}) == ["stage_2/0"]
    assert len(filter_rows(rows, Filter())) == 8
    with pytest.raises(ValueError, match="outcome"):
        Filter(outcome="maybe")


def test_disagreements_list_where_one_method_passes_and_the_other_fails(table):
    a_only, b_only = disagreements(read_samples_csv(table), "A", "B")
    assert [(d.sample_id, d.passes.method, d.fails.method) for d in a_only] == [("stage_1/0", "A", "B")]
    assert [d.sample_id for d in b_only] == ["stage_2/0", "stage_1/1"]  # A's missing pose is its worst


def test_ids_csv_export_keeps_the_shown_order(table):
    rows = filter_rows(read_samples_csv(table), Filter(method="A"))
    lines = list(csv.reader(triage.ids_csv(rows, {"stage_1/1": ["occluded", "bad label"]}).splitlines()))
    assert lines[0][0] == "sample_id"
    assert [line[0] for line in lines[1:]] == ["stage_2/0", "stage_1/1", "stage_2/1", "stage_1/0"]
    assert lines[2][-1] == "occluded;bad label"


def test_bad_tables_name_file_and_line(tmp_path):
    bad = tmp_path / "samples.csv"
    bad.write_text("method,sample_id,step\nA,x,1\n")
    with pytest.raises(TriageError, match=r"samples.csv: line 1: no column 'e_step'"):
        read_samples_csv(bad)
    _write(bad, [_row("A", "stage_1/0", 1, "g", 0.1), ["A", "stage_1/1", "two", "g", "m"] + [""] * 10])
    with pytest.raises(TriageError, match=r"line 3: column 'step' must be an integer, got 'two'"):
        read_samples_csv(bad)
    _write(bad, [["A", "stage_1/1", 1, "g", "m", "", "", "", "", "0.1x", "", "", "", "", ""]])
    with pytest.raises(TriageError, match=r"line 2: column 'e_step' must be a number"):
        read_samples_csv(bad)
    with pytest.raises(TriageError, match="cannot read"):
        read_samples_csv(tmp_path / "missing.csv")


def test_tags_and_notes_survive_a_new_process_and_keep_other_writers_edits(tmp_path):
    notes = triage.TriageNotes(tmp_path)
    notes.add_tag("stage_1/1", "Occluded ")
    notes.set("stage_1/1", note="motor hides the gear")
    # Another writer (another process) tags another sample meanwhile.
    other = triage.TriageNotes(tmp_path)
    other.add_tag("stage_2/0", "bad label")
    notes.add_tag("stage_1/1", "symmetry flip")
    fresh = triage.TriageNotes(tmp_path)
    assert fresh.get("stage_1/1").tags == ["occluded", "symmetry flip"]
    assert fresh.get("stage_1/1").note == "motor hides the gear"
    assert fresh.get("stage_2/0").tags == ["bad label"]
    data = json.loads((tmp_path / "triage.json").read_text())
    assert data["version"] == 1 and set(data["samples"]) == {"stage_1/1", "stage_2/0"}
    notes.remove_tag("stage_2/0", "bad label")
    assert "stage_2/0" not in triage.TriageNotes(tmp_path).tags()
    with pytest.raises(ValueError, match="no ';'"):
        notes.add_tag("stage_1/1", "a;b")
    # A hand edit that broke the file: the notes as last read stay readable (every view showing
    # tags goes on), the error is said, and an edit is refused rather than writing over it.
    (tmp_path / "triage.json").write_text("[1, 2]")
    assert notes.get("stage_1/1").tags == ["occluded", "symmetry flip"] and "triage.json: expected" in notes.error
    assert "expected" in triage.TriageNotes(tmp_path).error and triage.TriageNotes(tmp_path).tags() == {}
    with pytest.raises(TriageError, match="nothing was saved: mend the file"):
        notes.add_tag("stage_1/1", "late")
    assert (tmp_path / "triage.json").read_text() == "[1, 2]"
    (tmp_path / "triage.json").write_text(json.dumps({"version": 1, "samples": {"x": {"tags": ["ok"], "note": ""}}}))
    assert notes.tags() == {"x": ["ok"]} and notes.error is None  # mended: read again


_EDITOR = r"""
import sys, time
from pathlib import Path
from pvra_viz import triage
folder, who, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
notes = triage.TriageNotes(folder)
(folder / f"ready_{who}").write_text("")
while not (folder / "go").exists():  # both start editing together
    time.sleep(0.001)
for i in range(n):
    notes.add_tag(f"{who}/{i}", "occluded")
    notes.add_tag("shared/0", f"tag {who} {i}")
"""


def test_two_processes_tagging_one_evaluation_lose_no_edit(tmp_path):
    """Two app processes on one evaluation folder, each tagging its own samples (and one shared
    sample) as fast as it can: every edit of both is in triage.json afterwards."""
    n = 60
    checkout = Path(__file__).resolve().parents[1]  # the package under test, not another install
    procs = [subprocess.Popen([sys.executable, "-c", _EDITOR, str(tmp_path), who, str(n)], cwd=checkout)
             for who in ("a", "b")]
    try:
        while not all((tmp_path / f"ready_{w}").exists() for w in ("a", "b")):
            assert all(p.poll() is None for p in procs), "an editor process died before starting"
            time.sleep(0.01)
        (tmp_path / "go").write_text("")
        for p in procs:
            assert p.wait(timeout=240) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    stored = triage.TriageNotes(tmp_path).tags()
    for who in ("a", "b"):
        missing = [i for i in range(n) if stored.get(f"{who}/{i}") != ["occluded"]]
        assert not missing, f"process {who}'s tags of samples {missing} were lost"
    assert sorted(stored["shared/0"]) == sorted(f"tag {w} {i}" for w in ("a", "b") for i in range(n))
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".pvra-tmp")]


def test_exported_cells_that_a_spreadsheet_would_run_are_quoted():
    from pvra_viz.triage import spreadsheet_safe

    for formula in ("=HYPERLINK(\"http://x\",\"y\")", "+1+1", "-2+3", "@SUM(A1)", "\tx", "\rx"):
        assert spreadsheet_safe(formula) == "'" + formula
    assert spreadsheet_safe("stage_2/0") == "stage_2/0" and spreadsheet_safe(None) == ""
