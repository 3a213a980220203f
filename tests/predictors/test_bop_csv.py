"""BOP results CSV: import (target row, base row -> assembled pose, highest score), both layouts'
ids, export that reads back, and every bad-file error naming file and line."""

from __future__ import annotations

import numpy as np
import pytest

from tests.tiny_data import tiny_6dapose, tiny_bop, tiny_dataset  # noqa: F401  (fixtures)
from pvra_viz import geometry
from pvra_viz.datasets.bop import bop_obj_ids
from pvra_viz.predictors.bop_csv import BopCsvError, predictions_from_bop_csv, read_bop_csv, write_bop_csv
from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import resolve_method

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def _row(scene, im, obj, T, score=1.0, time=0.5) -> str:
    R, t = geometry.T_to_bop(T)
    return f"{scene},{im},{obj},{score},{' '.join(map(repr, R))},{' '.join(map(repr, t))},{time}"


def _gt(dataset, step=2, index=1):
    s = dataset.sample(step, index)
    return s, s.T_cam_part[s.target], s.T_cam_part[s.base]


def test_target_row_base_row_and_assembled_pose(tiny_dataset, tmp_path):
    ds = tiny_dataset
    s, T_t, T_b = _gt(ds)
    ids = bop_obj_ids(ds.kit)
    scene, im = s.step, int(s.id.rsplit("/", 1)[1])
    T_b_est = T_b @ geometry.rotation_about_axis([0, 0, 1], 0.3)
    path = tmp_path / "est.csv"
    path.write_text("\n".join([HEADER, _row(scene, im, ids[s.target], T_t, time=0.25),
                               _row(scene, im, ids[s.base], T_b_est, time=0.25)]) + "\n")
    p = predictions_from_bop_csv(path, ds, "fp")[s.id]
    np.testing.assert_allclose(p.T_cam_target, T_t, atol=1e-12)
    np.testing.assert_allclose(p.T_cam_base, T_b_est, atol=1e-12)
    np.testing.assert_allclose(p.T_cam_assembled, T_b_est @ ds.kit.T_base_target(s.target), atol=1e-12)
    assert p.time_s == 0.25 and p.failure is None and p.method == "fp"


def test_highest_score_wins(tiny_6dapose, tmp_path):
    from pvra_viz.datasets import open_dataset

    ds = open_dataset(tiny_6dapose)
    s, T_t, T_b = _gt(ds)
    ids = bop_obj_ids(ds.kit)
    off = geometry.make_T(np.eye(3), [0.01, 0, 0]) @ T_t
    path = tmp_path / "est.csv"
    path.write_text("\n".join([HEADER, _row(2, 1, ids[s.target], off, score=0.4), _row(2, 1, ids[s.target], T_t, score=0.9),
                               _row(2, 1, ids[s.target], off, score=0.9), _row(2, 1, ids[s.base], T_b)]) + "\n")
    p = predictions_from_bop_csv(path, ds, "fp")["stage_2/1"]
    np.testing.assert_allclose(p.T_cam_target, T_t, atol=1e-12)  # 0.9 beats 0.4; the first of equal scores stays


def test_ids_of_both_layouts(tiny_6dapose, tiny_bop, tmp_path):
    from pvra_viz.datasets import open_dataset

    for root, expected in ((tiny_6dapose, "stage_3/1"), (tiny_bop, "000003/000001")):
        ds = open_dataset(root)
        s = ds.sample(3, 1)
        path = tmp_path / f"{ds.layout}.csv"
        path.write_text(HEADER + "\n" + _row(3, 1, bop_obj_ids(ds.kit)[s.target], s.T_cam_part[s.target]) + "\n")
        preds = predictions_from_bop_csv(path, ds, "fp")
        assert list(preds) == [expected] == [s.id]
        assert "no row for the base" in preds[expected].failure and preds[expected].T_cam_assembled is None


def test_export_reads_back(tiny_dataset, tmp_path):
    ds = tiny_dataset
    gt = resolve_method("gt", ds)
    preds = [gt.prediction(ds.sample(k, i)) for k, i in list(ds.keys())[:4]]
    preds[1].T_cam_base = None  # only the assembled pose: the export writes the base pose that gives it
    path = write_bop_csv(tmp_path / "out.csv", preds, ds)
    rows = read_bop_csv(path)
    assert len(rows) == 8
    back = predictions_from_bop_csv(path, ds, "gt")
    for p in preds:
        b = back[p.sample_id]
        np.testing.assert_allclose(b.T_cam_target, p.T_cam_target, atol=1e-12)
        np.testing.assert_allclose(b.T_cam_assembled, p.T_cam_assembled, atol=1e-12)


@pytest.mark.parametrize("body, message", [
    ("2,1,2,1.0,1 0 0 0 1 0 0 0 1,0 0 500", "line 2: expected 7 comma-separated fields"),
    ("2,1,2,1.0,1 0 0 0 1 0 0 0,0 0 500,-1", "line 2: column 'R' must be 9 space-separated finite numbers"),
    ("2,1,2,1.0,1 0 0 0 1 0 0 0 1,0 x 500,-1", "line 2: column 't' must be 3 space-separated finite numbers"),
    ("2,one,2,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1", "line 2: column 'im_id' must be an integer"),
    ("2,1,2,1.0,1 0 0 0 1 0 0 0 -1,0 0 500,-1", "line 2: column 'R' is not a rotation matrix (orthonormal, det +1): its determinant is not +1"),
    ("2,1,2,1.0,2 0 0 0 1 0 0 0 1,0 0 500,-1", "line 2: column 'R' is not a rotation matrix"),
    ("9,1,2,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1", "line 2: scene_id 9, im_id 1 is not a sample of"),
    ("2,77,2,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1", "line 2: scene_id 2, im_id 77 is not a sample of"),
    ("2,1,42,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1", "line 2: obj_id 42 is not a part of kit 'demo'"),
])
def test_bad_rows(tiny_dataset, tmp_path, body, message):
    path = tmp_path / "bad.csv"
    path.write_text(HEADER + "\n" + body + "\n")
    with pytest.raises(BopCsvError) as e:
        predictions_from_bop_csv(path, tiny_dataset, "fp")
    assert str(path) in str(e.value) and message in str(e.value)
    with pytest.raises(MethodError) as e2:  # the same through --pred
        resolve_method(f"fp={path}", tiny_dataset)
    assert message in str(e2.value)


def test_bad_header_empty_and_missing_file(tiny_dataset, tmp_path):
    (tmp_path / "h.csv").write_text("scene,im,obj\n")
    with pytest.raises(BopCsvError, match=r"h.csv: line 1: header must be scene_id,im_id,obj_id,score,R,t,time"):
        read_bop_csv(tmp_path / "h.csv")
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(BopCsvError, match="empty file"):
        read_bop_csv(tmp_path / "e.csv")
    with pytest.raises(MethodError, match="no such BOP results file"):
        resolve_method(f"fp={tmp_path / 'none.csv'}", tiny_dataset)


def test_sample_without_rows_is_a_failure(tiny_dataset, tmp_path):
    ds = tiny_dataset
    s, T_t, T_b = _gt(ds)
    ids = bop_obj_ids(ds.kit)
    path = tmp_path / "est.csv"
    path.write_text("\n".join([HEADER, _row(2, 1, ids[s.target], T_t), _row(2, 1, ids[s.base], T_b)]) + "\n")
    m = resolve_method(f"fp={path}", ds)
    other = ds.sample(1, 0)
    p = m.prediction(other)
    assert p.T_cam_target is None and p.failure == "no prediction (est.csv has no row for this image)"
    assert m.prediction(s).has_pose
