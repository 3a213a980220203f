"""--pred NAME[=VALUE]: the grammar, the gt oracle, failures instead of exceptions, clear errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from tests.tiny_data import tiny_6dapose, tiny_bop, tiny_dataset  # noqa: F401  (fixtures)
from pvra_viz.predictors import Prediction, Predictor
from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import (BopCsvMethod, RecordsMethod, method_from_predictor, parse_spec,
                                         resolve_method, resolve_methods)
from pvra_viz.predictors.records import write_records
from pvra_viz.roles import ROLE_BASE, ROLE_TARGET


def test_gt_oracle_gives_the_ground_truth(tiny_dataset):
    m = resolve_method("gt", tiny_dataset)
    assert m.name == "gt" and m.kind == "builtin" and isinstance(m, Predictor)
    s = tiny_dataset.sample(3, 1)
    p = m.prediction(s)
    np.testing.assert_array_equal(p.T_cam_target, s.T_cam_part[s.target])
    np.testing.assert_allclose(p.T_cam_assembled, s.T_cam_part[s.base] @ s.kit.T_base_target(s.target))
    assert len(p.pixel) == 12288 and np.all(s.depth_m.reshape(-1)[p.pixel] > 0)
    np.testing.assert_array_equal(p.role, s.roles().reshape(-1)[p.pixel])
    assert {ROLE_TARGET, ROLE_BASE} <= set(np.unique(p.role).tolist())
    np.testing.assert_array_equal(m.prediction(s).pixel, p.pixel)  # seeded per sample: the same points every time


def test_files_by_suffix(tiny_dataset, tmp_path):
    gt = resolve_method("gt", tiny_dataset)
    preds = [gt.prediction(tiny_dataset.sample(*k)) for k in list(tiny_dataset.keys())[:2]]
    write_records(tmp_path / "p.jsonl", preds)
    (tmp_path / "p.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    assert isinstance(resolve_method(f"a={tmp_path / 'p.jsonl'}", tiny_dataset), RecordsMethod)
    assert isinstance(resolve_method(f"b={tmp_path / 'p.csv'}", tiny_dataset), BopCsvMethod)
    m = resolve_method(f"mine={tmp_path / 'p.jsonl'}", tiny_dataset)
    p = m.prediction(tiny_dataset.sample(*tiny_dataset.locate(preds[0].sample_id)))
    assert p.method == "mine" and p.has_pose and p.role is not None


def test_sample_missing_from_records_is_a_failure(tiny_dataset, tmp_path):
    gt = resolve_method("gt", tiny_dataset)
    first = tiny_dataset.sample(1, 0)
    write_records(tmp_path / "p.jsonl", [gt.prediction(first)])
    m = resolve_method(f"mine={tmp_path / 'p.jsonl'}", tiny_dataset)
    p = m.prediction(tiny_dataset.sample(2, 0))
    assert not p.has_pose and p.failure == "no prediction (p.jsonl has no record of this sample)"


def test_record_of_a_sample_not_in_the_dataset(tiny_dataset, tmp_path):
    p = Prediction(sample_id="stage_9/0" if tiny_dataset.layout == "6dapose" else "000009/000000", method="m",
                   T_cam_target=np.eye(4), T_cam_assembled=np.eye(4))
    ok = resolve_method("gt", tiny_dataset).prediction(tiny_dataset.sample(1, 0))
    write_records(tmp_path / "p.jsonl", [ok, p])
    with pytest.raises(MethodError) as e:
        resolve_method(f"mine={tmp_path / 'p.jsonl'}", tiny_dataset)
    assert f"{tmp_path / 'p.jsonl'}: line 2: a record for sample {p.sample_id!r}, which is not in the dataset" in str(e.value)


@pytest.mark.parametrize("spec, message", [
    ("nothing", "unknown method 'nothing': built-in methods are gt, pvra, icp-gt, icp-<method>, refine-<method>"),
    ("", "expected NAME=FILE or a built-in name"),
    ("a=", "nothing after '='"),
    ("../x=p.jsonl", "method name '../x' cannot be used"),
    ("preds.jsonl", "a file needs a name for its column: NAME=FILE, e.g. mine=preds.jsonl"),
])
def test_bad_specs(spec, message):
    with pytest.raises(MethodError) as e:
        resolve_method(spec)
    assert message in str(e.value)


@pytest.mark.parametrize("spec", ["net=model.pth", "plug=mypkg.mod:make"])
def test_a_method_that_cannot_be_had_is_an_error_not_a_fallback(spec, tmp_path, monkeypatch):
    """A checkpoint that is not there, a plugin that cannot be imported: each a MethodError naming
    the spec, never another method in its place."""
    monkeypatch.chdir(tmp_path)  # model.pth does not exist here
    with pytest.raises(MethodError) as e:
        resolve_method(spec)
    assert f"--pred {spec!r}" in str(e.value)


def test_duplicate_names_and_unreadable_file(tmp_path):
    with pytest.raises(MethodError, match="a second method named 'gt'"):
        resolve_methods(["gt", "gt"])
    with pytest.raises(MethodError, match="no such prediction records file"):
        resolve_method(f"x={tmp_path / 'none.jsonl'}")
    with pytest.raises(MethodError, match="is a folder"):
        resolve_method(f"x={tmp_path}")


class _Raising:
    name = "broken"

    def predict(self, sample):
        raise RuntimeError("out of memory")


def test_a_method_never_raises(tiny_dataset):
    m = method_from_predictor(_Raising())
    p = m.prediction(tiny_dataset.sample(1, 0))
    assert p.failure.startswith("RuntimeError: out of memory") and not p.has_pose and p.method == "broken"


def test_spec_is_what_a_worker_resolves_again(tiny_dataset):
    m = resolve_method("gt", tiny_dataset)
    again = resolve_method(pickle.loads(pickle.dumps(m.spec)), tiny_dataset)
    s = tiny_dataset.sample(1, 1)
    np.testing.assert_array_equal(again.prediction(s).pixel, m.prediction(s).pixel)
    assert parse_spec(" fp = a.csv ") == ("fp", "a.csv")
