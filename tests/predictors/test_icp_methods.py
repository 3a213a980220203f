"""``--pred icp-gt`` and ``--pred icp-<method>``: resolved like every method, with the masks of
the method of that name on the same command line, rebuilt from their spec alone (worker processes)."""

from __future__ import annotations

import numpy as np
import pytest

from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import resolve_method, resolve_methods
from pvra_viz.predictors.records import write_records
from tests.predictors.test_icp_pca import PointSegmenter, max_vertex_error_mm


def test_icp_gt_is_a_builtin_method(asym_dataset):
    (method,) = resolve_methods(["icp-gt"], asym_dataset)
    assert method.name == "icp-gt" and method.kind == "builtin"
    sample = asym_dataset.sample(1, 0)
    pred = method.prediction(sample)
    assert pred.method == "icp-gt" and pred.failure is None
    assert max_vertex_error_mm(sample.kit.parts["ell"], pred.T_cam_target, sample.T_cam_part["ell"]) < 3.0


def test_icp_method_takes_the_masks_of_the_method_beside_it(asym_dataset, tmp_path):
    samples = [asym_dataset.sample(*k) for k in asym_dataset.keys()]
    records = write_records(tmp_path / "seg.jsonl", [PointSegmenter("seg").predict(s) for s in samples])
    seg, icp = resolve_methods([f"seg={records}", "icp-seg"], asym_dataset)
    assert icp.name == "icp-seg" and icp.masks_from == "seg"
    assert icp.spec == f"icp-seg={records}"  # self-contained: a worker resolves it alone
    sample = samples[1]
    pred = icp.prediction(sample)
    assert pred.failure is None and pred.info["masks"] == "seg"
    assert set(pred.pixel) <= set(seg.prediction(sample).pixel)
    assert max_vertex_error_mm(sample.kit.parts["plate"], pred.T_cam_base, sample.T_cam_part["plate"]) < 3.0
    rebuilt = resolve_method(icp.spec, asym_dataset)
    assert np.array_equal(rebuilt.prediction(sample).T_cam_target, pred.T_cam_target)
    shared = icp.prediction_with_masks(sample, seg.prediction(sample))  # evaluate's shortcut
    assert np.array_equal(shared.T_cam_target, pred.T_cam_target) and shared.method == "icp-seg"
    for m in (seg, icp, rebuilt):
        m.close()


def test_masks_of_a_method_without_roles_fail_on_every_sample(asym_dataset, tmp_path):
    csv = tmp_path / "fp.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    fp, icp = resolve_methods([f"fp={csv}", "icp-fp"], asym_dataset)
    for key in asym_dataset.keys():
        pred = icp.prediction(asym_dataset.sample(*key))
        assert not pred.has_pose
        assert pred.failure.startswith("no masks from 'fp': no prediction")


def test_bad_icp_specs_are_clear_errors(asym_dataset, tmp_path):
    with pytest.raises(MethodError, match="icp-gt registers the dataset's own masks and takes no file"):
        resolve_method("icp-gt=masks.jsonl", asym_dataset)
    with pytest.raises(MethodError, match=r"--pred 'icp-nope': its masks come from the method 'nope'.*unknown method"):
        resolve_method("icp-nope", asym_dataset)
    with pytest.raises(MethodError, match="no such prediction records file"):
        resolve_methods([f"seg={tmp_path / 'missing.jsonl'}", "icp-seg"], asym_dataset)


def test_icp_gives_the_same_pose_to_the_last_bit_every_time(asym_dataset):
    """open3d's ICP sums over its threads in an order that varies from call to call; run on one
    thread, the same sample gives the same pose (before: 14 of 15 repeats differed in the last bits
    on 640x480 demo views)."""
    (method,) = resolve_methods(["icp-gt"], asym_dataset)
    for key in asym_dataset.keys():
        sample = asym_dataset.sample(*key)
        poses = {method.prediction(sample).T_cam_target.tobytes() for _ in range(4)}
        assert len(poses) == 1, sample.id


def test_single_threaded_open3d_blocks_restore_the_setting_after_the_last_one_ends():
    """Blocks overlap across Python threads (the prediction worker, an evaluation job) and need not
    end in the order they began: the setting is 1 while any of them is open and comes back only
    when the last one ends (a plain save-and-restore would give 2 back while the second block still
    runs, then leave open3d stuck at 1)."""
    import threading

    import open3d as o3d

    from pvra_viz.open3d_threads import single_threaded

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(2)
    try:
        entered, release, left = threading.Event(), threading.Event(), threading.Event()

        def first():
            with single_threaded():
                entered.set()
                release.wait(10)
            left.set()

        t = threading.Thread(target=first)
        t.start()
        assert entered.wait(10)
        with single_threaded():        # the second block begins while the first is open...
            release.set()
            assert left.wait(10)       # ...and the first ends while the second still runs
            assert o3d.utility.get_max_threads() == 1
        t.join(10)
        assert o3d.utility.get_max_threads() == 2
    finally:
        o3d.utility.set_max_threads(before)
