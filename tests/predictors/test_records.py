"""Prediction records: a Prediction survives the round trip; bad files name file and line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pvra_viz import geometry
from pvra_viz.predictors import Prediction
from pvra_viz.predictors.records import (ARRAY_FIELDS, RecordError, RecordFile, RecordWriter, read_records,
                                         side_npz_path, write_records)


def _pose(seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    return geometry.make_T(Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 0.2)


def _full_prediction(sample_id: str = "stage_1/0") -> Prediction:
    rng = np.random.default_rng(1)
    n, m, k = 50, 7, 8
    return Prediction(
        sample_id=sample_id, method="pvra", T_cam_target=_pose(1), T_cam_assembled=_pose(2), T_cam_base=_pose(3),
        pixel=np.sort(rng.choice(64 * 48, n, replace=False)).astype(np.int64), role=rng.integers(0, 3, n).astype(np.uint8),
        role_prob=rng.random((n, 3)).astype(np.float32), xyz=rng.random((n, 3)).astype(np.float32),
        keypoints_target_cam=rng.random((k, 3)).astype(np.float32), keypoints_assembled_cam=rng.random((k, 3)).astype(np.float32),
        votes_target_cam=rng.random((m, k, 3)).astype(np.float32), votes_assembled_cam=rng.random((m, k, 3)).astype(np.float32),
        voters_target=np.arange(m), voters_assembled=np.arange(m), inliers_target=rng.random((k, m)) > 0.5,
        inliers_assembled=rng.random((k, m)) > 0.5, time_s=0.125, failure=None,
        info={"stage_ms": {"net": np.float32(3.5)}, "n": np.int64(4), "list": np.arange(3)})


def test_round_trip_every_field(tmp_path):
    p = _full_prediction()
    failed = Prediction(sample_id="stage_2/5", method="pvra", T_cam_target=None, T_cam_assembled=None,
                        failure="voting failed: 3 target points")
    path = write_records(tmp_path / "preds.jsonl", [p, failed], arrays=ARRAY_FIELDS)
    assert path.is_file() and side_npz_path(path).is_file()
    back = read_records(path)
    assert [b.sample_id for b in back] == ["stage_1/0", "stage_2/5"]
    b = back[0]
    for name in ("T_cam_target", "T_cam_assembled", "T_cam_base"):
        np.testing.assert_allclose(getattr(b, name), getattr(p, name), atol=1e-12)
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(b, name), getattr(p, name))
        assert getattr(b, name).dtype == getattr(p, name).dtype, name
    assert b.time_s == 0.125 and b.failure is None
    assert b.info == {"stage_ms": {"net": 3.5}, "n": 4, "list": [0, 1, 2]}
    f = back[1]
    assert f.T_cam_target is None and f.pixel is None and f.failure == "voting failed: 3 target points"


def test_file_is_documented_json_lines(tmp_path):
    path = write_records(tmp_path / "preds.jsonl", [_full_prediction()])
    line = json.loads(path.read_text().splitlines()[0])
    assert line["format"] == "pvra-viz-prediction" and line["version"] == 1
    np.testing.assert_allclose(line["T_cam_target"]["t"], _pose(1)[:3, 3] * 1000.0)  # mm, as BOP
    np.testing.assert_allclose(line["T_cam_target"]["R"], _pose(1)[:3, :3].reshape(-1))  # row-major
    assert line["arrays"] == {"file": "preds.npz", "prefix": "r000000"}
    # votes are not kept by default (large); the roles and keypoints are
    b = read_records(path)[0]
    assert b.votes_target_cam is None and b.role is not None and b.keypoints_target_cam is not None


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "preds.jsonl"
    write_records(path, [_full_prediction("stage_1/0")])
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        with RecordWriter(path) as w:
            w.add(_full_prediction("stage_1/1"))
            raise RuntimeError("crash mid-write")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["preds.jsonl", "preds.npz"]  # no temporary left


def _write_lines(tmp_path, lines) -> "Path":
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


def _good_line(**over) -> str:
    rec = {"format": "pvra-viz-prediction", "version": 1, "sample_id": "stage_1/0", "method": "m",
           "T_cam_target": {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 500]}, "T_cam_assembled": None,
           "T_cam_base": None, "time_s": None, "failure": None, "info": {}, "arrays": None}
    rec.update(over)
    return json.dumps(rec)


@pytest.mark.parametrize("line, message", [
    ("{not json", "line 2: not valid JSON"),
    (_good_line(sample_id="stage_1/1", T_cam_target={"R": [1, 0, 0, 0, 1, 0, 0, 0, 2], "t": [0, 0, 1]}),
     "line 2: field 'T_cam_target'.R: not a rotation matrix"),
    (_good_line(sample_id="stage_1/1", T_cam_target={"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0]}),
     "line 2: field 'T_cam_target'.t: expected 3 finite numbers"),
    (_good_line(sample_id="stage_1/1", version=2), "line 2: format version 2 is newer"),
    (_good_line(sample_id="stage_1/1", format="other"), "line 2: field 'format' must be 'pvra-viz-prediction'"),
    (_good_line(), "line 2: a second record for sample 'stage_1/0' (the first is on line 1)"),
    (_good_line(sample_id="stage_1/1", arrays={"file": "missing.npz", "prefix": "r0"}), "line 2: its arrays file"),
    (_good_line(sample_id="stage_1/1", arrays={"file": "../x.npz", "prefix": "r0"}), "line 2: field 'arrays.file'"),
])
def test_bad_line_names_file_and_line(tmp_path, line, message):
    path = _write_lines(tmp_path, [_good_line(), line])
    with pytest.raises(RecordError) as e:
        RecordFile(path)
    assert str(path) in str(e.value) and message in str(e.value)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(RecordError, match="no such prediction records file"):
        RecordFile(tmp_path / "none.jsonl")
    (tmp_path / "empty.jsonl").write_text("\n")
    with pytest.raises(RecordError, match="no records"):
        RecordFile(tmp_path / "empty.jsonl")


def test_inconsistent_array_shapes_are_an_error(tmp_path):
    p = _full_prediction()
    p.role = p.role[:-1]
    path = write_records(tmp_path / "preds.jsonl", [p])
    with pytest.raises(RecordError, match=r"line 1: array 'role' has shape \(49,\), expected \(50\)"):
        read_records(path)
