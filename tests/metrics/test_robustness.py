"""Issue 28.2: ``pvra-viz robustness`` sweeps every method over corruptions and severities through
the evaluate engine: one evaluation folder per cell (read back as any evaluation, the corruption
named in it), robustness.json / .md / .html with the figures of the definitions (checked by hand
here), a stopped sweep keeps its cells and resumes without running them again, and bad input is
one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pvra_viz.cli import main
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.corruptions import CORRUPTIONS, summary_line
from pvra_viz.metrics import evaluate as evaluate_module
from pvra_viz.metrics.report import load_evaluation
from pvra_viz.metrics.robustness import load_robustness, parse_severities, sweep
from pvra_viz.predictors.methods import resolve_methods
from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[2]


def test_the_sweep_writes_a_cell_per_corruption_and_severity_with_the_defined_figures(tiny_6dapose, tmp_path, capsys):
    out = tmp_path / "rob"
    assert main(["robustness", str(tiny_6dapose), "--pred", "gt", "--pred", "icp-gt", "--corruptions",
                 "depth_noise,occlusion", "--severities", "1,5", "--reference", "icp-gt", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "mCE" in printed and "wrote" in printed
    names = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert names == ["clean", "depth_noise-1", "depth_noise-5", "occlusion-1", "occlusion-5"]
    cell = load_evaluation(out / "occlusion-5")  # an ordinary evaluation folder, for the Failures view
    assert cell.corruption == {"name": "occlusion", "severity": 5, "seed": 0} and cell.method_names == ["gt", "icp-gt"]
    assert "read through the corruption `occlusion` at severity 5" in (out / "occlusion-5" / "report.md").read_text()
    assert load_evaluation(out / "clean").corruption is None

    r = load_robustness(out)
    data = json.loads((out / "robustness.json").read_text())
    assert data["reference"] == "icp-gt" and data["severities"] == [1, 5]
    # The figures, by hand from the cells' own reports: with-failures Step Acc@0.15d.
    acc = {name: {m: load_evaluation(out / name).overall()[m]["step_acc"]["0.15"]["with_failures"] for m in ("gt", "icp-gt")}
           for name in names}
    for name in names:
        for m in ("gt", "icp-gt"):
            assert data["cells"][name][m]["step_acc"] == pytest.approx(acc[name][m])
    assert acc["clean"]["gt"] == 1.0 and all(acc[n]["gt"] == 1.0 for n in names)  # the oracle ignores its input
    mca = sum(acc[n]["icp-gt"] for n in names if n != "clean") / 4
    assert data["summary"]["icp-gt"]["mean_corruption_accuracy"] == pytest.approx(mca)
    assert r.drop("icp-gt", "occlusion", 5) == pytest.approx(acc["occlusion-5"]["icp-gt"] - acc["clean"]["icp-gt"])
    for c in ("depth_noise", "occlusion"):
        ref_err = sum(1 - acc[f"{c}-{s}"]["icp-gt"] for s in (1, 5))
        if ref_err > 0:  # gt never errs: its CE against icp-gt is 0
            assert data["summary"]["gt"]["ce"][c] == pytest.approx(0.0)
            assert data["summary"]["icp-gt"]["ce"][c] == pytest.approx(1.0)
    md = (out / "robustness.md").read_text()
    assert "| icp-gt |" in md and "## What each severity means" in md and "60% of the target's visible pixels" in md
    page = (out / "robustness.html").read_text()
    assert "robustness summary" in page and "data:image/png;base64," in page and "<script" not in page
    assert (out / "robustness_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_a_stopped_sweep_keeps_its_cells_and_resumes_without_running_them_again(tiny_6dapose, tmp_path, monkeypatch):
    ds = open_dataset(tiny_6dapose)
    methods = resolve_methods(["icp-gt"], ds)
    out = tmp_path / "rob"
    seen = []
    stop_after = {"n": 2}
    result = sweep(ds, methods, out, ["holes_random"], [2, 4, 5], stop=lambda: len(seen) >= stop_after["n"],
                   on_cell=lambda r: seen.append(len(r.cells)))
    assert result.stopped and sorted(result.cells) == ["clean", "holes_random-2"]
    assert load_robustness(out).stopped and "stopped early" in (out / "robustness.md").read_text()
    before = {p.name: (p / "samples.csv").stat().st_mtime_ns for p in out.iterdir() if p.is_dir()}
    runs = []
    real = evaluate_module.evaluate
    monkeypatch.setattr(evaluate_module, "evaluate", lambda *a, **k: runs.append(1) or real(*a, **k))
    again = sweep(ds, methods, out, ["holes_random"], [2, 4, 5])
    assert not again.stopped and sorted(again.cells) == ["clean", "holes_random-2", "holes_random-4", "holes_random-5"]
    assert len(runs) == 2  # only the two cells not finished before
    assert all((out / name / "samples.csv").stat().st_mtime_ns == t for name, t in before.items())
    assert again.cells["holes_random-2"]["icp-gt"].acc == result.cells["holes_random-2"]["icp-gt"].acc


def test_a_sweep_of_another_dataset_or_checkpoint_never_reuses_the_cells_in_its_folder(tiny_6dapose, tmp_path):
    """Resuming read a cell back whenever its method names and sample count matched: a second
    sweep into the same --out, of another dataset (or another checkpoint under the same name),
    would have been given the first one's figures."""
    import shutil

    from pvra_viz.metrics.robustness import _finished

    ds = open_dataset(tiny_6dapose)
    methods = resolve_methods(["icp-gt"], ds)
    out = tmp_path / "rob"
    sweep(ds, methods, out, ["holes_random"], [2])
    other = tmp_path / "other"
    shutil.copytree(tiny_6dapose, other)
    with pytest.raises(ValueError, match=r"holds a sweep of .* not of .*other"):
        sweep(open_dataset(other), resolve_methods(["icp-gt"], open_dataset(other)), out, ["holes_random"], [2])
    keys = len(ds)
    assert _finished(out / "clean", ds, methods, keys, None) is not None  # the same sweep: resumed
    assert _finished(out / "clean", open_dataset(other), methods, keys, None) is None
    renamed = resolve_methods(["icp-gt"], ds)
    renamed[0].spec = "icp-gt=elsewhere"  # the same name, another --pred
    assert _finished(out / "clean", ds, renamed, keys, None) is None


def test_bad_input_is_one_line_naming_it(tiny_6dapose, tmp_path, capsys):
    cases = [(["--corruptions", "fog"], "unknown corruption 'fog'"),
             (["--severities", "0-7"], "severities are 1 .. 5"),
             (["--severities", "x"], "write a range (1-5) or a list (1,3,5)"),
             (["--reference", "nobody"], "--reference 'nobody' is not one of the methods")]
    for extra, message in cases:
        assert main(["robustness", str(tiny_6dapose), "--pred", "gt", "--out", str(tmp_path / "o"), "--quiet", *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert main(["robustness", str(tiny_6dapose), "--out", str(tmp_path / "o")]) == 2
    assert "at least one --pred" in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("the user's")
    assert main(["robustness", str(tiny_6dapose), "--pred", "gt", "--corruptions", "depth_scale", "--severities", "1",
                 "--out", str(tmp_path / "mine"), "--quiet"]) == 2
    assert "notes.txt" in capsys.readouterr().err and (tmp_path / "mine" / "notes.txt").read_text() == "the user's"


def test_list_prints_every_corruption_and_the_docs_table_is_the_same(capsys):
    assert main(["robustness", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(CORRUPTIONS)
    docs = (ROOT / "docs" / "robustness.md").read_text()
    for c in CORRUPTIONS.values():  # docs/robustness.md keeps the table the code has
        assert f"| `{c.name}` | {c.family} | {summary_line(c)} |" in docs, c.name


def test_severities_parse():
    assert parse_severities("1-5") == [1, 2, 3, 4, 5] and parse_severities("1,3,5") == [1, 3, 5]
    assert parse_severities("5,1") == [1, 5]
    with pytest.raises(ValueError):
        parse_severities("0")


def test_a_corruption_the_dataset_cannot_take_is_one_line_and_one_sample_is_that_samples_failure(tiny_6dapose, tmp_path,
                                                                                                 capsys):
    import shutil

    import cv2
    import numpy as np

    from pvra_viz.datasets.corrupted import CorruptedDataset
    from pvra_viz.metrics.evaluate import evaluate

    grey = tmp_path / "grey"
    shutil.copytree(tiny_6dapose, grey)
    for png in grey.glob("stage_*/rgb/*.png"):  # a depth camera without colour: constant images
        cv2.imwrite(str(png), np.zeros_like(cv2.imread(str(png))))
    assert main(["robustness", str(grey), "--pred", "gt", "--corruptions", "darker", "--severities", "1",
                 "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "darker needs a colour image" in err and "leave darker out" in err and len(err.splitlines()) == 1
    # One such sample among colour ones: that sample is unreadable for the cell, the rest scored.
    one = tmp_path / "one"
    shutil.copytree(tiny_6dapose, one)
    png = sorted(one.glob("stage_2/rgb/*.png"))[0]
    cv2.imwrite(str(png), np.zeros_like(cv2.imread(str(png))))
    result = evaluate(CorruptedDataset(open_dataset(one), "darker", 2), ["gt"])
    assert len(result.unreadable) == 1 and "needs a colour image" in next(iter(result.unreadable.values()))
    assert result.n_done == result.n_samples
