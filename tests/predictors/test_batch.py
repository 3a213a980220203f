"""Issue 30: the network on batches of views (PvraPredictor.predict_batch; evaluate and predict
--batch): the same poses as one view at a time, a bad sample inside a batch is that sample's."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from tests.models.conftest import demo_small  # noqa: F401  (a fixture)


def _rows(path):
    with open(path, newline="") as f:
        return {(r["sample_id"], r["method"]): r for r in csv.DictReader(f)}


def test_a_batch_gives_the_poses_and_roles_of_one_view_at_a_time(demo_small):
    from pvra_viz.datasets import open_dataset
    from pvra_viz.predictors.pvra import PvraPredictor, demo_checkpoint_path

    ds = open_dataset(demo_small)
    samples = [ds.sample(*k) for k in ds.keys()]
    predictor = PvraPredictor(demo_checkpoint_path())
    alone = [predictor.predict(s) for s in samples]
    together = predictor.predict_batch(samples)
    assert [p.sample_id for p in together] == [s.id for s in samples]
    assert all(p.info["batch"] == len(samples) for p in together) and alone[0].info["batch"] == 1
    for a, b in zip(alone, together):
        assert (a.failure is None) == (b.failure is None)
        if a.failure is None:
            np.testing.assert_allclose(b.T_cam_target, a.T_cam_target, atol=1e-4)
            np.testing.assert_allclose(b.T_cam_assembled, a.T_cam_assembled, atol=1e-4)
            assert np.array_equal(a.pixel, b.pixel) and np.mean(a.role == b.role) > 0.999


def test_evaluate_and_predict_with_batch_4_score_what_batch_1_scores(demo_small, tmp_path, capsys):
    """`evaluate --batch 4` on a copy with an unreadable image: the same rows as `--batch 1`
    within float tolerance, the unreadable sample reported as such, its batch-mates scored;
    `predict --batch 3` writes the records of `--batch 1`."""
    from pvra_viz.cli import main
    from pvra_viz.predictors.records import read_records

    data = tmp_path / "data"
    shutil.copytree(demo_small, data)
    (data / "stage_2" / "rgb" / "1.png").write_bytes(b"not a png")
    for batch in ("1", "4"):
        assert main(["evaluate", str(data), "--pred", "pvra", "--pred", "refine-pvra", "--batch", batch,
                     "--out", str(tmp_path / f"eval{batch}"), "--quiet"]) == 0
    one, four = _rows(tmp_path / "eval1" / "samples.csv"), _rows(tmp_path / "eval4" / "samples.csv")
    assert one.keys() == four.keys() and len(one) == 16
    for key, r in one.items():
        s = four[key]
        if key[0] == "stage_2/1":
            assert "could not be read" in r["failure"] and "could not be read" in s["failure"]
            continue
        assert r["pass"] == s["pass"], key
        assert r["failure"] == s["failure"], key
        for column in ("e_target", "e_assembly", "e_step"):
            if r[column] or s[column]:  # empty where the method gave no pose
                assert abs(float(r[column]) - float(s[column])) < 1e-4, (key, column)
    for batch in ("1", "3"):
        assert main(["predict", "--data", str(data), "--batch", batch, "--out", str(tmp_path / f"p{batch}.jsonl"),
                     "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "skipping stage_2/1" in err
    a, b = read_records(tmp_path / "p1.jsonl"), read_records(tmp_path / "p3.jsonl")
    assert [p.sample_id for p in a] == [p.sample_id for p in b] and len(a) == 7
    for p, q in zip(a, b):
        assert (p.T_cam_target is None) == (q.T_cam_target is None) and p.failure == q.failure
        if p.T_cam_target is not None:
            np.testing.assert_allclose(q.T_cam_target, p.T_cam_target, atol=1e-4)


def test_a_device_this_torch_lacks_and_a_bad_batch_are_one_line(demo_small, tmp_path, capsys):
    import torch

    from pvra_viz.cli import main

    if not torch.cuda.is_available():
        rc = main(["evaluate", str(demo_small), "--pred", "pvra", "--device", "cuda", "--out", str(tmp_path / "e"),
                   "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and "--device cuda" in err and "no CUDA device" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as e:  # argparse's one line, as evaluate's --batch
        main(["predict", "--data", str(demo_small), "--batch", "0", "--out", str(tmp_path / "p.jsonl"), "--quiet"])
    assert e.value.code == 2 and "argument --batch: expected a positive integer, got '0'" in capsys.readouterr().err
