"""pvra-viz evaluate and the evaluate() API: gt scores perfectly, a perturbed BOP CSV gives the
perturbations back, failures are results, the output folder is protected."""

from __future__ import annotations

import csv
import json
import shutil
import threading

import numpy as np
import pytest

from pvra_viz.cli import main
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.bop import bop_obj_ids
from pvra_viz.markup import md_text
from pvra_viz.metrics import evaluate as evaluate_module
from pvra_viz.metrics.evaluate import evaluate
from pvra_viz.metrics.report import OUTPUT_FILES, load_evaluation, write_report
from pvra_viz.predictors.bop_csv import BOP_HEADER
from pvra_viz import geometry

from tests.tiny_data import shifted, tiny_6dapose, tiny_bop  # noqa: F401  (fixtures)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("layout", ["6dapose", "bop"])
def test_gt_scores_every_error_zero_and_every_accuracy_one(layout, tiny_6dapose, tiny_bop, tmp_path, capsys):
    data = tiny_6dapose if layout == "6dapose" else tiny_bop
    out = tmp_path / "eval"
    assert main(["evaluate", str(data), "--pred", "gt", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    # 8 of 8 passing is not a certainty: Wilson's interval, by hand (p = 1, n = 8, z = 1.96):
    # (1 + z^2/16 - z sqrt(z^2/256)) / (1 + z^2/8) = 0.676.
    assert "| Samples | 8 / 8 |" in printed and "| Step Acc@0.15d (headline) | 1.000 [0.676, 1.000] (1.000) |" in printed
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUT_FILES + (".pvra-viz-evaluation.json",))
    rows = _rows(out / "samples.csv")
    assert len(rows) == 8 and {r["method"] for r in rows} == {"gt"}
    for r in rows:
        assert float(r["mssd_target_mm"]) < 1e-6 and float(r["mssd_assembly_mm"]) < 1e-6
        assert float(r["e_step"]) == 0.0 and r["pass"] == "1" and float(r["ssa"]) == 1.0 and r["failure"] == ""
    report = json.loads((out / "report.json").read_text())
    gt = report["overall"]["gt"]
    assert gt["samples"] == gt["evaluated"] == 8 and gt["ssa"] == 1.0
    for key in ("target_auc", "assembly_auc", "sla_auc"):
        for definition in ("bop", "integral"):
            assert gt[key][definition] == {"value": 1.0, "with_failures": 1.0, "ci95": [1.0, 1.0],
                                           "with_failures_ci95": [1.0, 1.0]}
    wilson_8_of_8 = [pytest.approx(0.6756, abs=1e-4), 1.0]  # an accuracy's interval: Wilson's, never [1, 1]
    assert all(v == {"value": 1.0, "with_failures": 1.0, "ci95": wilson_8_of_8, "with_failures_ci95": wilson_8_of_8}
               for v in gt["step_acc"].values())
    assert report["intervals"] == {"accuracy": "wilson", "other": "percentile bootstrap", "n_resamples": 10_000,
                                   "confidence": 0.95}
    assert gt["ssa_ci95"] == [1.0, 1.0]
    assert report["auc_shown_first"] == "bop" and set(report["per_step"]) == {"1", "2", "3", "4"}
    md = (out / "report.md").read_text()
    assert "## Step 4" in md and "a role absent from both ground truth and prediction is left out" in md
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _perturbed_csv(dataset, path, skip: str):
    """Every sample but ``skip``: the target shifted by (n + 1) mm along x, the base by
    2 (n + 1) mm along z (camera frame), n = the sample's position."""
    ids = bop_obj_ids(dataset.kit)
    lines, expected = [",".join(BOP_HEADER)], {}
    for n, (step, index) in enumerate(dataset.keys()):
        s = dataset.sample(step, index)
        if s.id == skip:
            continue
        T_t = shifted(s.T_cam_part[s.target], dx_m=(n + 1) / 1000)
        T_b = shifted(s.T_cam_part[s.base], dz_m=2 * (n + 1) / 1000)
        for part, T in ((s.target, T_t), (s.base, T_b)):
            R, t = geometry.T_to_bop(T)
            lines.append(f"{step},{dataset.name(step, index)},{ids[part]},0.9,{' '.join(map(repr, R))},"
                         f"{' '.join(map(repr, t))},0.05")
        expected[s.id] = (n + 1.0, 2 * (n + 1.0), s.kit.parts[s.target].diameter_mm)
    path.write_text("\n".join(lines) + "\n")
    return expected


def test_perturbed_bop_csv_gives_the_perturbations(tiny_6dapose, tmp_path, capsys):
    ds = open_dataset(tiny_6dapose)
    skip = "stage_2/1"
    expected = _perturbed_csv(ds, tmp_path / "fp.csv", skip)
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--pred", f"fp={tmp_path / 'fp.csv'}",
                 "--out", str(out), "--quiet"]) == 0
    assert "| Samples | 8 / 8 | 7 / 8 |" in capsys.readouterr().out
    rows = {r["sample_id"]: r for r in _rows(out / "samples.csv") if r["method"] == "fp"}
    for sid, (target_mm, base_mm, d_mm) in expected.items():
        r = rows[sid]
        assert float(r["mssd_target_mm"]) == pytest.approx(target_mm, abs=1e-6)
        # the assembled pose comes from the base row: its error is the base's shift, not the target's
        assert float(r["mssd_assembly_mm"]) == pytest.approx(base_mm, abs=1e-6)
        assert float(r["e_step"]) == pytest.approx((target_mm + base_mm) / 2 / d_mm, rel=1e-6)
        assert r["pass"] == ("1" if (target_mm + base_mm) / 2 / d_mm < 0.15 else "0")
        # a pure shift: split into depth and lateral (their lengths add up), no tilt
        for pose, mm in (("target", target_mm), ("assembly", base_mm)):
            assert np.hypot(float(r[f"{pose}_depth_mm"]), float(r[f"{pose}_lateral_mm"])) == pytest.approx(mm, abs=1e-6)
            assert float(r[f"{pose}_tilt_deg"]) == pytest.approx(0.0, abs=1e-6)
        # removing the translation leaves no error at all: the what-if e_step is 0 for both poses
        assert float(r["e_step_without_both_translation"]) == pytest.approx(0.0, abs=1e-9)
        assert float(r["e_step_without_target_translation"]) == pytest.approx(base_mm / 2 / d_mm, rel=1e-6)
        assert float(r["e_step_without_both_tilt"]) == pytest.approx(float(r["e_step"]), rel=1e-9)
        assert r["roles_target_as_target"] == ""  # a BOP CSV has no roles: the confusion counts are empty
        assert r["ssa"] == "" and r["roles_failure"] == "no roles" and float(r["time_s"]) == 0.05
    missing = rows[skip]
    assert missing["e_step"] == "" and missing["pass"] == "0"
    assert missing["failure"] == "no prediction (fp.csv has no row for this image)"
    fp = json.loads((out / "report.json").read_text())["overall"]["fp"]
    assert fp["samples"] == 8 and fp["evaluated"] == 7 and fp["ssa"] is None
    e_steps = sorted((t + b) / 2 / d for t, b, d in expected.values())
    acc = fp["step_acc"]["0.05"]
    assert acc["value"] == pytest.approx(np.mean(np.array(e_steps) < 0.05))
    assert acc["with_failures"] == pytest.approx(np.sum(np.array(e_steps) < 0.05) / 8)
    assert fp["failures"] == {missing["failure"]: 1}
    # A bootstrap interval of zero width says why, never shown as certain.
    assert "| SSA | 1.000 [1.00, 1.00] (every one of the 8 samples alike) | - |" in (out / "report.md").read_text()


def test_api_progress_stop_jobs_and_reload(tiny_6dapose, tmp_path, monkeypatch):
    seen = []
    full = evaluate(tiny_6dapose, ["gt"], progress=lambda done, total: seen.append((done, total)))
    assert seen == [(i, 8) for i in range(1, 9)] and not full.stopped and full.n_done == 8

    stop = threading.Event()
    part = evaluate(tiny_6dapose, ["gt"], progress=lambda done, total: done == 3 and stop.set(), stop=stop)
    assert part.stopped and part.n_done == 3
    write_report(part, tmp_path / "partial")
    assert "3 of 8 samples scored (stopped early)" in (tmp_path / "partial" / "report.md").read_text()

    monkeypatch.setattr(evaluate_module, "CHUNK", 2)  # 4 tasks over 2 worker processes
    parallel = evaluate(tiny_6dapose, ["gt"], jobs=2, steps=[1, 2, 3, 4])
    assert [s.sample_id for s in parallel.scores] == [s.sample_id for s in full.scores]
    assert [s.e_step for s in parallel.scores] == [s.e_step for s in full.scores]
    assert [s.ssa for s in parallel.scores] == [s.ssa for s in full.scores]

    write_report(full, tmp_path / "full")
    back = load_evaluation(tmp_path / "full")
    assert back.method_names == ["gt"] and back.n_samples == 8
    assert json.dumps(back.overall(), sort_keys=True) == json.dumps(full.overall(), sort_keys=True)


def test_steps_and_limit(tiny_bop, tmp_path):
    r = evaluate(tiny_bop, ["gt"], steps=[2, 4])
    assert {s.step for s in r.scores} == {2, 4} and r.n_samples == 4
    r = evaluate(tiny_bop, ["gt"], limit=3)
    assert r.n_samples == 3
    with pytest.raises(ValueError, match="no step 7"):
        evaluate(tiny_bop, ["gt"], steps=[7])


def test_output_folder_is_protected(tiny_6dapose, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not a previous output of pvra-viz evaluate" in err and "notes.txt" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and (out / "notes.txt").read_text() == "my notes"
    # a previous evaluate output is replaced
    again = tmp_path / "again"
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(again), "--quiet", "--limit", "2"]) == 0
    (again / ".samples.csv.x1y2.tmp").write_text("")  # what an interrupted atomic write leaves (older versions)
    (again / ".report.json.k3j4.pvra-tmp").write_text("")  # and this version
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(again), "--quiet"]) == 0
    assert len(_rows(again / "samples.csv")) == 8


def test_bad_pred_file_names_file_and_line(tiny_6dapose, tmp_path, capsys):
    bad = tmp_path / "fp.csv"
    bad.write_text(",".join(BOP_HEADER) + "\n1,0,2,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1\n1,0,2,1.0,1 0 0,0 0 500,-1\n")
    assert main(["evaluate", str(tiny_6dapose), "--pred", f"fp={bad}", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: line 3: column 'R' must be 9 space-separated finite numbers" in err
    assert not (tmp_path / "o").exists()
    assert main(["evaluate", str(tiny_6dapose), "--pred", "nothing", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "unknown method 'nothing'" in capsys.readouterr().err


def test_an_unreadable_sample_counts_for_no_method(tiny_6dapose, tmp_path):
    data = tmp_path / "broken"
    shutil.copytree(tiny_6dapose, data)
    (data / "stage_3" / "depth" / "0.png").write_bytes(b"not a png")
    r = evaluate(data, ["gt"])
    assert list(r.unreadable) == ["stage_3/0"] and "depth" in r.unreadable["stage_3/0"]
    summary = r.overall()["gt"]
    assert summary["samples"] == 7 and summary["evaluated"] == 7
    assert summary["step_acc"]["0.15"]["value"] == summary["step_acc"]["0.15"]["with_failures"] == 1.0
    write_report(r, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "1 sample(s) could not be read and count for no method" in md and "`stage_3/0`" in md
    row = next(x for x in _rows(tmp_path / "out" / "samples.csv") if x["sample_id"] == "stage_3/0")
    assert row["readable"] == "0" and row["failure"].startswith("the sample could not be read")


class _NanPredictor:
    name = "nan"

    def predict(self, sample):
        from pvra_viz.predictors import Prediction

        T = np.full((4, 4), np.nan)
        return Prediction(sample_id=sample.id, method="nan", T_cam_target=T, T_cam_assembled=np.eye(4))


def test_a_non_finite_pose_is_a_failure(tiny_6dapose):
    r = evaluate(tiny_6dapose, [_NanPredictor()], limit=2)
    assert [s.failure for s in r.scores] == ["the target pose is not a finite 4x4 matrix"] * 2
    assert r.overall()["nan"]["evaluated"] == 0 and r.overall()["nan"]["step_acc"]["0.15"]["with_failures"] == 0.0


class _NanTimePredictor:
    name = "nantime"

    def predict(self, sample):
        from pvra_viz.predictors.oracle import GroundTruthPredictor

        p = GroundTruthPredictor().predict(sample)
        p.method, p.time_s = self.name, float("nan")  # a plugin's clock gone wrong
        return p


def test_a_method_time_that_is_no_number_is_no_time_and_the_report_is_written(tiny_6dapose, tmp_path):
    r = evaluate(tiny_6dapose, [_NanTimePredictor()], limit=2)
    assert [s.time_s for s in r.scores] == [None, None] and r.overall()["nantime"]["evaluated"] == 2
    paths = write_report(r, tmp_path / "out")  # allow_nan=False: a NaN made it raise after samples.csv
    assert json.loads(paths["report.json"].read_text())["overall"]["nantime"]["evaluated"] == 2


def test_demo_dataset_by_name(tmp_path, capsys, monkeypatch):
    """``DATA = demo``: the demo dataset (generated into the test cache on first use)."""
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "demo", "--pred", "gt", "--out", str(tmp_path / "o"), "--quiet", "--limit", "2"]) == 0
    assert "| Samples | 2 / 2 |" in capsys.readouterr().out
    assert "demo-dataset" in json.loads((tmp_path / "o" / "report.json").read_text())["dataset"]


def test_a_sample_without_the_base_pose_is_unreadable_not_a_failure(tiny_6dapose, monkeypatch):
    ds = open_dataset(tiny_6dapose)
    real = ds.sample

    def without_base(step, index):
        s = real(step, index)
        if (step, index) == (2, 0):
            del s.T_cam_part[s.base]
        return s

    monkeypatch.setattr(ds, "sample", without_base)
    r = evaluate(ds, ["gt"], steps=[2])
    assert list(r.unreadable) == ["stage_2/0"] and "the ground truth has no pose of" in r.unreadable["stage_2/0"]
    assert r.overall()["gt"]["samples"] == 1 and r.overall()["gt"]["step_acc"]["0.15"]["with_failures"] == 1.0


def _snapshot(folder):
    """Every file under a folder: its bytes and mtime (what must not change)."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_folder_holding_only_the_users_report_md_is_not_replaced(tiny_6dapose, tmp_path, capsys):
    """Decided by evaluate's manifest, not by file names: a user's own report.md is left alone."""
    out = tmp_path / "paper"
    out.mkdir()
    (out / "report.md").write_text("# my own report, weeks of writing\n")
    (out / "curves.png").write_bytes(b"my figure")
    before = _snapshot(out)
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and ".pvra-viz-evaluation.json" in err and "Nothing was changed" in err
    assert _snapshot(out) == before and sorted(p.name for p in out.iterdir()) == ["curves.png", "report.md"]


def test_a_previous_evaluation_the_user_added_to_or_edited_is_not_replaced(tiny_6dapose, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet", "--limit", "2"]) == 0
    listed = json.loads((out / ".pvra-viz-evaluation.json").read_text())["files"]
    assert set(listed) == {p.name for p in out.iterdir() if not p.name.startswith(".")}  # what was written
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet", "--limit", "3"]) == 0
    assert len(_rows(out / "samples.csv")) == 3  # our own output is replaced
    capsys.readouterr()
    (out / "figures").mkdir()
    (out / "figures" / "mine.svg").write_text("<svg/>")
    before = _snapshot(out)
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet"]) == 2
    assert "did not write: figures/mine.svg" in capsys.readouterr().err
    assert _snapshot(out) == before
    shutil.rmtree(out / "figures")
    with open(out / "report.md", "a") as f:
        f.write("\nMy discussion of these numbers.\n")  # an edit of a file evaluate wrote
    before = _snapshot(out)
    assert main(["evaluate", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--quiet"]) == 2
    assert "changed since pvra-viz evaluate wrote them: report.md" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_a_nan_or_inf_in_a_bop_csv_is_that_samples_failure_and_the_rest_is_scored(tiny_6dapose, tmp_path, capsys):
    ds = open_dataset(tiny_6dapose)
    path = tmp_path / "fp.csv"
    _perturbed_csv(ds, path, skip="")
    lines = path.read_text().splitlines()
    cells = lines[1].split(",")  # stage_1/0's target row
    cells[4] = "nan" + cells[4][cells[4].index(" "):]
    lines[1] = ",".join(cells)
    cells = lines[6].split(",")  # stage_2/0's base row
    cells[5] = "0 inf 500"
    lines[6] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_6dapose), "--pred", f"fp={path}", "--out", str(out), "--quiet"]) == 0
    assert "| Samples | 6 / 8 |" in capsys.readouterr().out
    rows = {r["sample_id"]: r for r in _rows(out / "samples.csv")}
    assert rows["stage_1/0"]["e_step"] == "" and rows["stage_2/0"]["e_step"] == ""
    assert rows["stage_1/0"]["failure"].startswith("fp.csv: line 2: non-finite number in column 'R' ('nan ")
    assert rows["stage_2/0"]["failure"] == "fp.csv: line 7: non-finite number in column 't' ('0 inf 500')"
    assert sum(r["e_step"] != "" for r in rows.values()) == 6
    md = (out / "report.md").read_text()
    assert "2 prediction row(s) held a NaN or inf and were not scored" in md
    assert f"- `stage_2/0` (fp): {rows['stage_2/0']['failure']}" in md


def test_a_nan_or_inf_in_a_records_file_is_that_samples_failure_and_the_rest_is_scored(tiny_6dapose, tmp_path, capsys):
    records = tmp_path / "gt.jsonl"
    assert main(["predict", "--pred", "gt", "--data", str(tiny_6dapose), "--out", str(records), "--quiet"]) == 0
    lines = records.read_text().splitlines()
    first, second = json.loads(lines[0]), json.loads(lines[3])
    first["T_cam_target"]["t"][2] = float("nan")
    second["T_cam_assembled"]["R"][0] = float("inf")
    lines[0], lines[3] = json.dumps(first), json.dumps(second)  # NaN / Infinity, as Python's json writes them
    records.write_text("\n".join(lines) + "\n")
    out = tmp_path / "eval"
    capsys.readouterr()
    assert main(["evaluate", str(tiny_6dapose), "--pred", f"r={records}", "--out", str(out), "--quiet"]) == 0
    assert "| Samples | 6 / 8 |" in capsys.readouterr().out
    rows = {r["sample_id"]: r for r in _rows(out / "samples.csv")}
    bad1, bad2 = rows[first["sample_id"]], rows[second["sample_id"]]
    assert bad1["e_step"] == "" and f"{records}: line 1: field 'T_cam_target'.t: non-finite number" in bad1["failure"]
    assert bad2["e_step"] == "" and f"{records}: line 4: field 'T_cam_assembled'.R: non-finite number" in bad2["failure"]
    assert sum(r["e_step"] != "" for r in rows.values()) == 6
    md = (out / "report.md").read_text()
    # As markdown text: the brackets of the quoted row escaped, so that it renders as the file's text.
    assert "2 prediction row(s) held a NaN or inf and were not scored" in md and md_text(bad2["failure"], 1000) in md


def test_a_damaged_evaluation_folder_is_a_value_error_naming_the_file(tiny_6dapose, tmp_path):
    """A report.json that lacks a field, and a samples.csv with a cell over the csv module's limit
    (a long quoted traceback), are one message naming the file, never a bare KeyError or csv.Error."""
    from pvra_viz.triage import TriageError, read_samples_csv as triage_rows

    paths = write_report(evaluate(tiny_6dapose, ["gt"], limit=2), tmp_path / "ev")
    report = json.loads(paths["report.json"].read_text())
    del report["layout"]
    paths["report.json"].write_text(json.dumps(report))
    with pytest.raises(ValueError, match=r"report.json: field 'layout' is missing or malformed"):
        load_evaluation(tmp_path / "ev")
    csv_path = paths["samples.csv"]
    lines = csv_path.read_text().splitlines()
    lines[1] = lines[1] + ',"' + "x" * 200_000 + '"'
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TriageError, match=r"samples.csv: line 2: not a readable table"):  # the row that cannot be read
        triage_rows(csv_path)
    from pvra_viz.metrics.report import read_samples_csv

    with pytest.raises(ValueError, match=r"samples.csv: line 2: not a readable table"):
        read_samples_csv(csv_path)
