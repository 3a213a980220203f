"""The paper's table in one command: ``pvra-viz evaluate DATA --pred gt --pred icp-gt --pred X=...
--pred icp-X ...`` writes one column per method; a method that fails on every sample shows
Samples 0 and nothing crashes."""

from __future__ import annotations

import csv
import json

from pvra_viz.cli import main
from pvra_viz.predictors.bop_csv import BOP_HEADER
from pvra_viz.predictors.records import write_records
from tests.predictors.test_icp_pca import PointSegmenter


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_one_command_scores_icp_beside_the_other_methods(asym_dataset, asym_dataset_path, tmp_path, capsys):
    samples = [asym_dataset.sample(*k) for k in asym_dataset.keys()]
    seg = write_records(tmp_path / "seg.jsonl", [PointSegmenter("seg", n_points=8000).predict(s) for s in samples])
    empty_csv = tmp_path / "fp.csv"  # an estimator that found nothing: every sample a failure
    empty_csv.write_text(",".join(BOP_HEADER) + "\n")
    out = tmp_path / "eval"
    argv = ["evaluate", str(asym_dataset_path), "--pred", "gt", "--pred", "icp-gt", "--pred", f"seg={seg}",
            "--pred", "icp-seg", "--pred", f"fp={empty_csv}", "--pred", "icp-fp", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    n = len(samples)
    header = "| metric | gt | icp-gt | seg | icp-seg | fp | icp-fp |"
    assert header in printed
    assert f"| Samples | {n} / {n} | {n} / {n} | 0 / {n} | {n} / {n} | 0 / {n} | 0 / {n} |" in printed
    md = (out / "report.md").read_text()
    assert header in md and f"- **icp-fp**: {n} sample(s) without a step error" in md
    rows = _rows(out / "samples.csv")
    by_method = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    assert set(by_method) == {"gt", "icp-gt", "seg", "icp-seg", "fp", "icp-fp"}
    for method in ("icp-gt", "icp-seg"):  # the asymmetric kit is recovered to a fraction of its diameter
        assert all(r["failure"] == "" and float(r["e_step"]) < 0.05 and r["pass"] == "1" for r in by_method[method])
        assert all(float(r["time_s"]) > 0 for r in by_method[method])
    assert all(r["failure"].startswith("no masks from 'fp': no prediction") for r in by_method["icp-fp"])
    report = json.loads((out / "report.json").read_text())
    assert report["overall"]["icp-fp"]["evaluated"] == 0 and report["overall"]["icp-gt"]["evaluated"] == n
    assert report["overall"]["icp-gt"]["step_acc"]["0.15"]["value"] == 1.0


def test_icp_methods_run_in_worker_processes(asym_dataset_path, tmp_path, capsys):
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["evaluate", str(asym_dataset_path), "--pred", "icp-gt", "--out", str(one), "--quiet"]) == 0
    assert main(["evaluate", str(asym_dataset_path), "--pred", "icp-gt", "--out", str(two), "--quiet",
                 "--jobs", "2"]) == 0
    capsys.readouterr()
    keep = ("sample_id", "mssd_target_mm", "mssd_assembly_mm", "failure")
    serial = [{k: r[k] for k in keep} for r in _rows(one / "samples.csv")]
    parallel = [{k: r[k] for k in keep} for r in _rows(two / "samples.csv")]
    # Deterministic, and rebuilt from its spec in each worker: the same poses to 1e-9 mm (worker
    # processes may sum in another order, e.g. other BLAS thread counts, at the 1e-13 mm level).
    assert [(r["sample_id"], r["failure"]) for r in serial] == [(r["sample_id"], r["failure"]) for r in parallel]
    for a, b in zip(serial, parallel):
        for k in ("mssd_target_mm", "mssd_assembly_mm"):
            assert (a[k] == b[k] == "") or abs(float(a[k]) - float(b[k])) < 1e-9, (a, b)


def test_icp_of_another_file_beside_its_namesake_is_scored_on_its_own_file(asym_dataset, asym_dataset_path, tmp_path,
                                                                           capsys):
    """``--pred seg=A --pred icp-seg=B``: icp-seg's source is named seg too, but predicts from B; it
    was scored on A's roles (the reuse compared names only)."""
    samples = [asym_dataset.sample(*k) for k in asym_dataset.keys()]
    seg = write_records(tmp_path / "seg.jsonl", [PointSegmenter("seg", n_points=8000).predict(s) for s in samples])
    empty_csv = tmp_path / "none.csv"
    empty_csv.write_text(",".join(BOP_HEADER) + "\n")
    out = tmp_path / "eval"
    assert main(["evaluate", str(asym_dataset_path), "--pred", f"seg={seg}", "--pred", f"icp-seg={empty_csv}",
                 "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    rows = [r for r in _rows(out / "samples.csv") if r["method"] == "icp-seg"]
    assert rows and all(r["failure"].startswith("no masks from 'seg'") for r in rows), rows[0]
