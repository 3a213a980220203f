"""Bad files: each corrupt or missing file fails its own sample with an error naming it; the rest loads."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvra_viz.datasets import DatasetError, SampleError, open_dataset
from pvra_viz.datasets.check import check_dataset


def _others_load(ds, *bad: tuple[int, int]) -> None:
    for key in ds.keys():
        if key not in bad:
            s = ds.sample(*key)
            assert s.rgb.shape == (120, 160, 3)


def _error(ds, step, index) -> str:
    with pytest.raises(SampleError) as e:
        ds.sample(step, index)
    return str(e.value)


def _edit_json_line(path: Path, n: int, fn) -> None:
    lines = path.read_text().splitlines(keepends=True)
    lines[n] = fn(lines[n])
    path.write_text("".join(lines))


# -- 6DAPose ----------------------------------------------------------------------------------


@pytest.fixture
def six(nema17_6dapose, tmp_path, copy_of) -> Path:
    return copy_of(nema17_6dapose, tmp_path)


def test_unreadable_png(six):
    (six / "stage_2" / "rgb" / "1.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    ds = open_dataset(six)
    msg = _error(ds, 2, 1)
    assert "stage_2/rgb/1.png" in msg and "not a readable image" in msg
    _others_load(ds, (2, 1))
    result = check_dataset(ds, progress=False)
    assert result["failed"] == 1 and result["samples"] == 12 and not result["ok"]
    assert result["errors"][0]["id"] == "stage_2/1" and "rgb/1.png" in result["errors"][0]["error"]
    assert result["reproj_mean_mm"] < 1  # the other samples are checked as usual


def test_missing_file(six):
    (six / "stage_1" / "depth" / "0.png").unlink()
    ds = open_dataset(six)
    assert ds.count(1) == 3  # the sample still exists (its rgb and JSON lines do)
    msg = _error(ds, 1, 0)
    assert "stage_1/depth/0.png" in msg and "missing" in msg
    _others_load(ds, (1, 0))


def test_depth_of_the_wrong_size(six):
    path = six / "stage_3" / "depth" / "2.png"
    cv2.imwrite(str(path), np.zeros((60, 80), np.uint16))
    ds = open_dataset(six)
    msg = _error(ds, 3, 2)
    assert "stage_3/depth/2.png" in msg and "80x60" in msg and "160x120" in msg
    _others_load(ds, (3, 2))


def test_depth_of_the_wrong_dtype(six):
    path = six / "stage_3" / "depth" / "0.png"
    cv2.imwrite(str(path), np.zeros((120, 160), np.uint8))
    ds = open_dataset(six)
    msg = _error(ds, 3, 0)
    assert "stage_3/depth/0.png" in msg and "uint16" in msg and "uint8" in msg
    _others_load(ds, (3, 0))


def test_label_map_of_the_wrong_shape(six):
    np.save(six / "stage_4" / "seg_maps" / "1_seg_map.npy", np.zeros((12, 16), np.uint8))
    ds = open_dataset(six)
    msg = _error(ds, 4, 1)
    assert "stage_4/seg_maps/1_seg_map.npy" in msg and "16x12" in msg
    _others_load(ds, (4, 1))


@pytest.mark.parametrize("damage", ["other_key", "deleted", "not_json"])
def test_json_line_without_the_sample(six, damage):
    path = six / "stage_2" / "scene_camera.json"
    if damage == "other_key":
        _edit_json_line(path, 1, lambda line: line.replace('{"1":', '{"7":', 1))
    elif damage == "deleted":
        _edit_json_line(path, 1, lambda line: "")
    else:
        _edit_json_line(path, 1, lambda line: line[: len(line) // 2] + "\n")
    ds = open_dataset(six)
    msg = _error(ds, 2, 1)
    assert "stage_2/scene_camera.json" in msg and "1" in msg
    assert {"other_key": "does not hold sample '1'", "deleted": "does not hold sample '1'",
            "not_json": "not valid JSON"}[damage] in msg
    if damage == "other_key":  # the line now speaks of a sample 7 that has no files: it is listed, and fails
        assert ds.count(2) == 4
        step, index = ds.locate("stage_2/7")
        assert "stage_2/rgb/7.png" in _error(ds, step, index) or "stage_2/depth/7.png" in _error(ds, step, index)
        _others_load(ds, (2, 1), (step, index))
    else:
        assert ds.count(2) == 3
        _others_load(ds, (2, 1))


def test_pose_that_is_not_a_rotation(six):
    path = six / "stage_1" / "scene_w_gt.json"

    def scale(line: str) -> str:
        obj = json.loads(line)
        obj["2"][3]["cam_R_m2c"] = [2 * x for x in obj["2"][3]["cam_R_m2c"]]
        return json.dumps(obj) + "\n"

    _edit_json_line(path, 2, scale)
    ds = open_dataset(six)
    msg = _error(ds, 1, 2)
    assert "stage_1/scene_w_gt.json" in msg and "cam_R_m2c" in msg and "not a rotation" in msg and "carrier" in msg
    _others_load(ds, (1, 2))


def test_camera_field_missing(six):
    path = six / "stage_4" / "scene_camera.json"

    def drop(line: str) -> str:
        obj = json.loads(line)
        del obj["0"]["depth_scale"]
        return json.dumps(obj) + "\n"

    _edit_json_line(path, 0, drop)
    msg = _error(open_dataset(six), 4, 0)
    assert "stage_4/scene_camera.json" in msg and "depth_scale" in msg


def test_indexing_reads_no_images(six, monkeypatch):
    for png in six.rglob("*.png"):
        png.write_bytes(b"garbage")  # every image unreadable: indexing must not notice
    import pvra_viz.datasets.files as files

    def boom(*a, **k):
        raise AssertionError("an image was decoded while indexing")

    monkeypatch.setattr(files, "decode_image", boom)
    ds = open_dataset(six)
    assert len(ds) == 12 and [ds.count(s) for s in ds.steps] == [3, 3, 3, 3]
    assert ds.global_id(2, 1) == "stage_2/1" and ds.locate("stage_2/1") == (2, 1)


# -- BOP --------------------------------------------------------------------------------------


@pytest.fixture
def bop(nema17_bop, tmp_path, copy_of) -> Path:
    return copy_of(nema17_bop, tmp_path)


def test_bop_corrupt_mask_and_missing_entry(bop):
    scene = bop / "train" / "000002"
    (scene / "mask_visib" / "000001_000003.png").write_bytes(b"")
    gt = json.loads((scene / "scene_gt.json").read_text())
    del gt["2"]
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    ds = open_dataset(bop)
    assert ds.count(2) == 3  # image 2 still has its camera entry and images
    msg = _error(ds, 2, 1)
    assert "000002/mask_visib/000001_000003.png" in msg and "empty" in msg
    msg = _error(ds, 2, 2)
    assert "000002/scene_gt.json" in msg and "'2'" in msg
    for key in ds.keys():
        if key not in ((2, 1), (2, 2)):
            ds.sample(*key)
    result = check_dataset(ds, progress=False)
    assert result["failed"] == 2 and result["reproj_mean_mm"] < 1


def test_bop_pose_not_a_rotation(bop):
    path = bop / "train" / "000001" / "scene_gt.json"
    gt = json.loads(path.read_text())
    gt["0"][0]["cam_R_m2c"] = [1, 0, 0, 0, 1, 0, 0, 0, -1]  # a reflection
    path.write_text(json.dumps(gt))
    msg = _error(open_dataset(bop), 1, 0)
    assert "000001/scene_gt.json" in msg and "cam_R_m2c" in msg and "determinant" in msg


def test_bop_corrupt_json_file_fails_only_its_scene(bop):
    (bop / "train" / "000003" / "scene_camera.json").write_text("{ not json")
    ds = open_dataset(bop)
    assert ds.count(3) == 3  # known from rgb/
    msg = _error(ds, 3, 0)
    assert "000003/scene_camera.json" in msg and "not valid JSON" in msg
    ds.sample(2, 0)


# -- Paths ------------------------------------------------------------------------------------


def test_wrong_dataset_path_says_what_was_expected(tmp_path):
    with pytest.raises(DatasetError) as e:
        open_dataset(tmp_path / "nope")
    assert "no such folder" in str(e.value) and "6DAPose" in str(e.value) and "BOP" in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError) as e:
        open_dataset(tmp_path / "empty")
    assert "stage_<s>" in str(e.value) and "scene_gt.json" in str(e.value)
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(DatasetError):
        open_dataset(tmp_path / "file.txt")


def test_bop_without_a_kit_asks_for_one(bop):
    (bop / "kit.json").unlink()
    with pytest.raises(DatasetError) as e:
        open_dataset(bop)
    assert "--kit" in str(e.value) and "obj_id" in str(e.value)


def test_bad_kit_is_a_dataset_error(bop, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(DatasetError) as e:
        open_dataset(bop, kit=bad)
    assert "bad.json" in str(e.value)


def test_bop_split_folder_and_unknown_ids(bop):
    ds = open_dataset(bop / "train")  # the split folder itself
    assert ds.root == bop and ds.split == "train" and len(ds) == 12
    assert ds.locate("000004/000002") == (4, 2)
    with pytest.raises(KeyError, match="no sample"):
        ds.locate("000004/000009")
    with pytest.raises(KeyError, match="not a BOP sample id"):
        ds.locate("stage_4/2")
    with pytest.raises(DatasetError, match="no split 'test'"):
        open_dataset(bop, split="test")


def test_6dapose_unknown_ids(nema17_6dapose):
    ds = open_dataset(nema17_6dapose)
    with pytest.raises(KeyError, match="no sample"):
        ds.locate("stage_9/0")
    with pytest.raises(KeyError, match="not a 6DAPose sample id"):
        ds.locate("000001/000000")
    with pytest.raises(IndexError):
        ds.sample(1, 3)


def test_rgb_of_the_wrong_size(six):
    cv2.imwrite(str(six / "stage_2" / "rgb" / "0.png"), np.zeros((60, 80, 3), np.uint8))
    msg = _error(open_dataset(six), 2, 0)
    assert "stage_2/rgb/0.png" in msg and "80x60" in msg and "160x120" in msg


def test_bop_depth_of_the_wrong_size(bop):
    cv2.imwrite(str(bop / "train" / "000001" / "depth" / "000001.png"), np.zeros((60, 80), np.uint16))
    ds = open_dataset(bop)
    msg = _error(ds, 1, 1)
    assert "000001/depth/000001.png" in msg and "80x60" in msg and "160x120" in msg  # the depth, not the masks
    with pytest.raises(SampleError):
        ds.sample_with_cloud(1, 1)
    ds.sample(1, 0)
