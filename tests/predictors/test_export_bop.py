"""pvra-viz export-bop: prediction records (or any method) to a BOP results CSV that imports back."""

from __future__ import annotations

import numpy as np

from pvra_viz.cli import main
from pvra_viz.datasets import open_dataset
from pvra_viz.predictors.bop_csv import predictions_from_bop_csv
from pvra_viz.predictors.methods import resolve_method
from pvra_viz.predictors.records import write_records

from tests.tiny_data import tiny_6dapose, tiny_bop  # noqa: F401  (fixtures)


def test_records_to_csv_and_back(tiny_bop, tmp_path, capsys):
    ds = open_dataset(tiny_bop)
    gt = resolve_method("gt", ds)
    preds = [gt.prediction(ds.sample(*k)) for k in ds.keys()]
    preds[2].T_cam_target = preds[2].T_cam_assembled = preds[2].T_cam_base = None  # no pose: no row
    write_records(tmp_path / "p.jsonl", preds)
    out = tmp_path / "p.csv"
    assert main(["export-bop", str(tiny_bop), "--pred", f"mine={tmp_path / 'p.jsonl'}", "--out", str(out)]) == 0
    assert f"wrote {out}: 7 of 8 samples with a pose" in capsys.readouterr().out
    lines = out.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 1 + 2 * 7
    back = predictions_from_bop_csv(out, ds, "mine")
    assert preds[2].sample_id not in back
    for p in preds[:2] + preds[3:]:
        np.testing.assert_allclose(back[p.sample_id].T_cam_target, p.T_cam_target, atol=1e-12)
        np.testing.assert_allclose(back[p.sample_id].T_cam_assembled, p.T_cam_assembled, atol=1e-12)
    # an existing file is not replaced without --overwrite
    before = out.read_bytes()
    assert main(["export-bop", str(tiny_bop), "--pred", "gt", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == before


def test_a_built_in_method_runs_on_the_samples(tiny_6dapose, tmp_path, capsys):
    out = tmp_path / "gt.csv"
    assert main(["export-bop", str(tiny_6dapose), "--pred", "gt", "--out", str(out), "--steps", "2"]) == 0
    ds = open_dataset(tiny_6dapose)
    back = predictions_from_bop_csv(out, ds, "gt")
    assert sorted(back) == ["stage_2/0", "stage_2/1"]
    s = ds.sample(2, 1)
    np.testing.assert_allclose(back[s.id].T_cam_target, s.T_cam_part[s.target], atol=1e-12)
