"""Frame mix-ups written into copies of good datasets make check-data fail loudly, naming part and step."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pvra_viz import geometry
from pvra_viz.commands import check_data
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.check import check_dataset
from pvra_viz.datasets.synth import T_BODY_OPTICAL


def run_check(root: Path, *extra: str) -> tuple[int, str, str, dict]:
    import contextlib
    import io

    parser = argparse.ArgumentParser()
    check_data.add_arguments(parser)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = check_data.run(parser.parse_args([str(root), "--quiet", *extra]))
    last = out.getvalue().strip().splitlines()[-1]
    return rc, out.getvalue(), err.getvalue(), json.loads(last)


def _map_json_lines(path: Path, fn) -> None:
    out = []
    for line in path.read_text().splitlines():
        obj = json.loads(line)
        (key, value), = obj.items()
        out.append(json.dumps({key: fn(int(key), value)}))
    path.write_text("\n".join(out) + "\n")


def _assert_fails_loudly(root: Path, *extra: str, hint: str | None = None, min_mm: float = 10) -> dict:
    rc, out, err, summary = run_check(root, *extra)
    assert rc == 1
    assert summary["failed"] == 0 and summary["reproj_mean_mm"] > min_mm, summary  # far beyond depth noise
    assert "FAIL" in err and "frames do not line up" in err and "step " in err
    assert any(p in err for p in ("Nema17", "housing", "cover", "carrier", "sun_gear"))
    if hint is not None:
        assert hint in err, err
    return summary


def test_optical_poses_where_body_poses_belong(nema17_6dapose, tmp_path, copy_of):
    root = copy_of(nema17_6dapose, tmp_path)
    good = open_dataset(nema17_6dapose)
    for step in good.steps:
        stage = root / f"stage_{step}"
        (stage / "scene_w_gt.json").unlink()  # the reader falls back to scene_gt.json (body frame) + cam_*_w2c

        def optical(n, entries, step=step):
            s = good.sample(step, n)
            parts = good.kit.order
            out = []
            for e in entries:
                R, t = geometry.T_to_bop(s.T_cam_part[parts[int(e["obj_id"])]])
                out.append({"obj_id": e["obj_id"], "cam_R_m2c": R, "cam_t_m2c": t})
            return out

        _map_json_lines(stage / "scene_gt.json", optical)
    # The untouched body-frame file alone still lines up ...
    fallback = copy_of(nema17_6dapose, tmp_path / "fallback")
    for step in good.steps:
        (fallback / f"stage_{step}" / "scene_w_gt.json").unlink()
    assert check_dataset(open_dataset(fallback), progress=False)["reproj_mean_mm"] < 0.5
    # ... the optical-frame poses in its place do not.
    _assert_fails_loudly(root, hint="optical and body frames are swapped")


def test_body_pose_where_the_optical_pose_belongs(nema17_6dapose, tmp_path, copy_of):
    root = copy_of(nema17_6dapose, tmp_path)
    for step in range(1, 5):
        def swap(n, cam):
            cam = dict(cam)
            cam["dptopt_cam_R_w2c"], cam["cam_R_w2c"] = cam["cam_R_w2c"], cam["dptopt_cam_R_w2c"]
            cam["dptopt_cam_t_w2c"], cam["cam_t_w2c"] = cam["cam_t_w2c"], cam["dptopt_cam_t_w2c"]
            return cam

        _map_json_lines(root / f"stage_{step}" / "scene_camera.json", swap)
    result = check_dataset(open_dataset(root), progress=False)
    assert not result["ok"] and result["reproj_mean_mm"] > 10
    assert {o["step"] for o in result["parts_off"]} == {1, 2, 3, 4}
    _assert_fails_loudly(root, hint="optical and body frames are swapped")


def _map_bop(root: Path, fname: str, fn) -> None:
    for scene in sorted((root / "train").iterdir()):
        path = scene / fname
        content = json.loads(path.read_text())
        path.write_text(json.dumps({k: fn(v) for k, v in content.items()}))


def test_bop_body_frame_poses(nema17_bop, tmp_path, copy_of):
    root = copy_of(nema17_bop, tmp_path)

    def to_body(entries):
        out = []
        for e in entries:
            T = T_BODY_OPTICAL @ geometry.T_from_bop(e["cam_R_m2c"], e["cam_t_m2c"])
            R, t = geometry.T_to_bop(T)
            out.append({**e, "cam_R_m2c": R, "cam_t_m2c": t})
        return out

    _map_bop(root, "scene_gt.json", to_body)
    _assert_fails_loudly(root)


def test_bop_transposed_rotations(nema17_bop, tmp_path, copy_of):
    root = copy_of(nema17_bop, tmp_path)

    def transpose(entries):
        return [{**e, "cam_R_m2c": np.asarray(e["cam_R_m2c"]).reshape(3, 3).T.reshape(-1).tolist()} for e in entries]

    _map_bop(root, "scene_gt.json", transpose)
    # Parts stand upright, so a transposed rotation mostly turns them about their own axis: the
    # points stay near the surface (mean ~6 mm) yet far beyond the 1 mm threshold.
    _assert_fails_loudly(root, hint="rotation is transposed", min_mm=3)


def test_bop_translation_in_metres(nema17_bop, tmp_path, copy_of):
    root = copy_of(nema17_bop, tmp_path)
    _map_bop(root, "scene_gt.json", lambda es: [{**e, "cam_t_m2c": [x / 1000 for x in e["cam_t_m2c"]]} for e in es])
    _assert_fails_loudly(root, hint="translation is 1000x too small")


def test_bop_depth_scale_ignored(nema17_bop, tmp_path, copy_of):
    root = copy_of(nema17_bop, tmp_path)
    _map_bop(root, "scene_camera.json", lambda cam: {**cam, "depth_scale": 1.0})  # the files hold 0.1 mm units
    _assert_fails_loudly(root, hint="depth scale is off by 10x")


def test_good_dataset_passes_the_command(nema17_bop):
    rc, out, err, summary = run_check(nema17_bop, "--limit", "5")
    assert rc == 0, err
    assert summary["samples"] == 5 and summary["failed"] == 0 and summary["reproj_mean_mm"] < 1
    assert set(summary) == {"samples", "failed", "empty_target", "reproj_mean_mm", "reproj_p95_mm"}
