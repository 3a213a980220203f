"""The Evaluation view's analysis panel in a real ClientSession without a browser (a headless
websocket tab): each Open button shows exactly its samples in the Failures view; a bad samples.csv
or a bad folder B is a message naming the file, the panel keeps what it showed."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tests.viewer.headless_tab import headless_tab

HEADER = ["sample_id", "method", "step", "target", "base", "e_step", "pass", "failure"]


def _write(folder: Path, rows: list[list]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "samples.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for sid, method, step, e in rows:
            w.writerow([sid, method, step, "gear", "motor", "" if e is None else e,
                        int(e is not None and e < 0.15), "" if e is not None else "voting failed"])
    return folder


@pytest.fixture
def tab(tmp_path):
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp

    app = ViewerApp(load_kit("demo"), host="127.0.0.1", port=0, annotations_root=tmp_path / "annotations",
                    evaluations_root=tmp_path)
    try:
        with headless_tab(app) as session:
            notified: list[tuple[str, str]] = []
            session.notify = lambda title, body, error=False: notified.append((title, body))
            yield session, notified
    finally:
        app.stop()


def _open(dropdown, button, option_start: str) -> None:
    dropdown.value = next(o for o in dropdown.options if o.startswith(option_start))
    button.value = True  # a click


def test_bins_and_folder_lists_open_exactly_their_samples(tab, tmp_path):
    session, notified = tab
    a = _write(tmp_path / "a", [["s1", "m", 1, 0.01], ["s2", "m", 1, 0.16], ["s3", "m", 2, 0.17], ["s4", "m", 2, None],
                                ["s5", "m", 2, 0.30]])
    b = _write(tmp_path / "b", [["s1", "m", 1, 0.40], ["s2", "m", 1, 0.05], ["s3", "m", 2, 0.02], ["s4", "m", 2, 0.5],
                                ["s5", "m", 2, 0.31]])
    analysis = session.panels["Evaluation"].analysis
    failures = session.panels["Failures"]
    assert analysis.show(a) and analysis.folder.visible and not notified
    _open(analysis.hist_bin, analysis.hist_open, "m: 0.150-0.175 (2)")
    assert session.view.value == "Failures"
    assert sorted(r.sample_id for r in failures.shown) == ["s2", "s3"] and failures.folder_path == a.resolve()
    _open(analysis.hist_bin, analysis.hist_open, "m: no pose (1)")
    assert [r.sample_id for r in failures.shown] == ["s4"]
    _open(analysis.part_cell, analysis.part_open, "m: step 2, gear (3)")
    assert sorted(r.sample_id for r in failures.shown) == ["s3", "s4", "s5"]

    # B against A: B fixes s2, s3 (A's failing rows, in A's folder) and breaks s1 (B's row, B's folder).
    assert analysis.load_other(str(b))
    assert len(analysis.comparison.sample_ids) == 4 and "fixed by B: 2" in analysis.compare_md.content
    _open(analysis.compare_list, analysis.compare_open, "fixed by B")
    assert failures.folder_path == a.resolve() and sorted(r.sample_id for r in failures.shown) == ["s2", "s3"]
    _open(analysis.compare_list, analysis.compare_open, "broken by B")
    assert failures.folder_path == b.resolve() and [r.sample_id for r in failures.shown] == ["s1"]
    assert [r.e_step for r in failures.shown] == [0.40]  # B's row: why B fails there


def test_bad_tables_are_named_and_the_panel_keeps_what_it_showed(tab, tmp_path):
    session, notified = tab
    analysis = session.panels["Evaluation"].analysis
    good = _write(tmp_path / "good", [["s1", "m", 1, 0.01], ["s2", "m", 1, 0.2]])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "samples.csv").write_text("sample_id,method,step,e_step\ns1,m,1,abc\n")
    assert not analysis.show(bad)
    assert notified[-1][0] == "Cannot analyse the evaluation" and "samples.csv: line 2" in notified[-1][1]
    assert "'e_step'" in notified[-1][1] and not analysis.folder.visible

    assert analysis.show(good)
    options = list(analysis.hist_bin.options)
    assert not analysis.show(bad)
    assert analysis.folder_path == good.resolve() and list(analysis.hist_bin.options) == options

    assert not analysis.load_other(str(tmp_path / "nowhere"))
    assert notified[-1][0] == "Cannot compare" and "nowhere: no samples.csv here" in notified[-1][1]
    assert not analysis.load_other(str(bad))
    assert "line 2" in notified[-1][1] and analysis.other_path is None and analysis.scatter_plot is None
