"""Issue 28.1: ``pvra-viz corrupt`` writes a corrupted copy in the dataset's own layout that reads
back as the same samples read through the corruption (images, intrinsics, labels under an
occluder), with the ground-truth poses unchanged; the original is untouched."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from pvra_viz.cli import main
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.corrupted import CorruptedDataset
from tests.tiny_data import tiny_6dapose, tiny_bop  # noqa: F401  (fixtures)


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("layout", ["6dapose", "bop"])
@pytest.mark.parametrize("corruption, severity", [("occlusion", 5), ("focal_length", 4), ("darker", 3)])
def test_the_copy_reads_back_as_the_corrupted_samples(layout, corruption, severity, tiny_6dapose, tiny_bop, tmp_path, capsys):
    src = tiny_6dapose if layout == "6dapose" else tiny_bop
    before = _digest(src)
    out = tmp_path / "copy"
    assert main(["corrupt", str(src), "--corruption", corruption, "--severity", str(severity), "--seed", "2",
                 "--out", str(out), "--quiet"]) == 0
    assert "read through" in capsys.readouterr().out
    assert _digest(src) == before  # the original is never written
    copy = open_dataset(out)
    through = CorruptedDataset(open_dataset(src), corruption, severity, seed=2)
    assert copy.layout == layout and list(copy.keys()) == list(through.keys())
    for key in through.keys():
        a, b = copy.sample(*key), through.sample(*key)
        assert a.id == b.id
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_array_equal(a.rgb, b.rgb)  # PNG: lossless
        scale_m = 0.001 * (0.1 if layout == "bop" else 1.0)  # one depth unit of the layout
        np.testing.assert_allclose(a.depth_m, b.depth_m, atol=scale_m * 0.51 + 1e-6)
        np.testing.assert_array_equal(a.labels, b.labels)
        for part, T in b.T_cam_part.items():
            np.testing.assert_allclose(a.T_cam_part[part], T, atol=1e-6)
    assert (out / "corruption.json").is_file()


def test_bad_input_is_one_line_and_writes_nothing(tiny_6dapose, tmp_path, capsys):
    for args, message in ((["--corruption", "fog", "--severity", "2"], "unknown corruption 'fog'"),
                          (["--corruption", "occlusion", "--severity", "0"], "severity 0 is the clean dataset"),
                          (["--corruption", "occlusion", "--severity", "9"], "choose 0 (clean) or 1 .. 5")):
        assert main(["corrupt", str(tiny_6dapose), *args, "--out", str(tmp_path / "x"), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()
    assert main(["corrupt", str(tiny_6dapose), "--corruption", "occlusion", "--severity", "1",
                 "--out", str(tiny_6dapose / "inside"), "--quiet"]) == 2
    assert "inside the dataset" in capsys.readouterr().err and not (tiny_6dapose / "inside").exists()


def test_one_unreadable_sample_is_listed_and_a_bop_set_without_a_root_camera_file_is_copied(tiny_bop, tmp_path, capsys):
    import json
    import shutil

    src = tmp_path / "bop"
    shutil.copytree(tiny_bop, src)
    (src / "camera.json").unlink(missing_ok=True)  # every scene_camera.json entry has its own depth_scale
    broken = sorted((src / "train").rglob("rgb/*.png"))[1]
    broken.write_bytes(b"not a png")
    rc = main(["corrupt", str(src), "--corruption", "occlusion", "--severity", "2", "--out", str(tmp_path / "copy"),
               "--quiet"])
    captured = capsys.readouterr()
    assert rc == 1 and "skipped:" in captured.err and broken.name in captured.err, captured.err
    info = json.loads((tmp_path / "copy" / "corruption.json").read_text())
    assert len(info["skipped"]) == 1
    copy = open_dataset(tmp_path / "copy")
    assert len(copy) == len(open_dataset(src))


def test_depth_beyond_the_png_range_is_no_measurement():
    import cv2

    from pvra_viz.datasets.corrupt_copy import _depth_bytes

    depth = np.array([[0.0, 1.0, 7.0]])  # metres; 7 m at 0.1 mm a unit is past 65535
    raw = cv2.imdecode(np.frombuffer(_depth_bytes(depth, 0.1), np.uint8), cv2.IMREAD_UNCHANGED)
    assert raw.tolist() == [[0, 10000, 0]]
