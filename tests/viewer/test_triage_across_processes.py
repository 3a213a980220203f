"""Tags and notes of one evaluation edited by the app and by another process at once: the other
process's edits of other samples are kept, and its edit of the sample the user is editing makes
the user's first Save refused, with what the other wrote (a second Save replaces it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pvra_viz import triage
from pvra_viz.kits.catalog import load_kit
from pvra_viz.viewer.app import ViewerApp
from tests.viewer.headless_tab import headless_tab

ROOT = Path(__file__).resolve().parents[2]

OTHER_PROCESS = r"""
import sys
from pvra_viz import triage
notes = triage.TriageNotes(sys.argv[1])
notes.set(sys.argv[2], note=sys.argv[3])
"""


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("triage")
    data = base / "data"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                    "--views-per-step", "2", "--width", "96", "--height", "72", "--seed", "3", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    out = base / "evaluations" / "run"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "evaluate", str(data), "--pred", "gt", "--out", str(out),
                        "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return {"data": data, "root": out.parent, "folder": out}


def other_process_writes(folder: Path, sample_id: str, note: str) -> None:
    subprocess.run([sys.executable, "-c", OTHER_PROCESS, str(folder), sample_id, note], cwd=ROOT, check=True,
                   capture_output=True, timeout=120)


def test_a_note_written_by_another_process_is_not_overwritten_without_a_second_save(evaluation):
    app = ViewerApp(load_kit("demo"), port=0, data=str(evaluation["data"]), evaluations_root=evaluation["root"])
    folder = evaluation["folder"]
    notified: list[tuple[str, str]] = []
    try:
        with headless_tab(app) as session:
            session.notify = lambda title, body, error=False: notified.append((title, body))
            panel = session.panels["Failures"]
            assert panel.open_folder(str(folder))
            panel.click_row(0)
            mine = panel.selected.sample_id
            others = [r.sample_id for r in panel.shown if r.sample_id != mine]
            # Meanwhile another program notes another sample, then the one this tab is editing.
            other_process_writes(folder, others[0], "theirs, another sample")
            other_process_writes(folder, mine, "theirs")
            assert not panel.save_notes("", "mine")
            title, body = notified[-1]
            assert title == "Note changed elsewhere" and "'theirs'" in body and "Save again" in body
            stored = json.loads((folder / triage.TRIAGE_FILE).read_text())["samples"]
            assert stored[mine]["note"] == "theirs" and stored[others[0]]["note"] == "theirs, another sample"
            assert panel.save_notes("", "mine")  # the user's second Save: theirs is replaced
            stored = json.loads((folder / triage.TRIAGE_FILE).read_text())["samples"]
            assert stored[mine]["note"] == "mine" and stored[others[0]]["note"] == "theirs, another sample"
    finally:
        app.stop()
