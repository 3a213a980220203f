"""`pvra-viz keypoints`: the headless batch, and the demo keypoints committed under annotations/."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pvra_viz.cli import main
from pvra_viz.keypoints.surface import MeshSurface

ROOT = Path(__file__).resolve().parents[2]
FILES = ["center.txt", "corners.txt", "farthest.txt", "farthest_8.txt", "keypoints.json", "radius.txt"]


def test_batch_writes_every_part_of_the_demo_kit(tmp_path, capsys, demo):
    assert main(["keypoints", "--kit", "demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name, part in demo.parts.items():
        folder = tmp_path / "demo" / name
        assert sorted(p.name for p in folder.iterdir()) == FILES
        kp = np.loadtxt(folder / "farthest.txt")
        assert kp.shape == (8, 3) and MeshSurface(part.mesh).distance(kp).max() < 1e-5
        assert f"{name}: 8 keypoints -> {folder}" in out


def test_batch_options(tmp_path, nema17_spec):
    out = tmp_path / "a"
    assert main(["keypoints", "--kit", str(nema17_spec), "--k", "12", "--seed", "4", "--source", "vertices",
                 "--init-center", "--part", "cover", "--out", str(out)]) == 0
    folder = out / "nema17_reducer" / "cover"
    assert not (folder / "farthest.txt").exists()
    kp = np.loadtxt(folder / "farthest_12.txt")
    assert kp.shape == (12, 3)
    meta = json.loads((folder / "keypoints.json").read_text())
    assert meta["method"] == {"algorithm": "fps", "source": "vertices", "n_samples": None, "seed": 4, "init_center": True}
    assert meta["mesh"]["file"] == "cover.ply"
    assert not (out / "nema17_reducer" / "housing").exists()


def test_batch_refuses_to_overwrite_manual_keypoints_unless_told(tmp_path, capsys):
    assert main(["keypoints", "--part", "cover", "--out", str(tmp_path)]) == 0
    folder = tmp_path / "demo" / "cover"
    meta = json.loads((folder / "keypoints.json").read_text())
    meta["keypoints"][2]["origin"] = "manual"
    meta["keypoints"][2]["fixed"] = True
    (folder / "keypoints.json").write_text(json.dumps(meta))
    before = (folder / "farthest.txt").read_bytes()
    capsys.readouterr()

    assert main(["keypoints", "--part", "cover", "--seed", "5", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "edited by hand" in err and "#2" in err and "--keep-fixed" in err
    assert (folder / "farthest.txt").read_bytes() == before

    assert main(["keypoints", "--part", "cover", "--seed", "5", "--keep-fixed", "--out", str(tmp_path)]) == 0
    kept = np.loadtxt(folder / "farthest.txt")
    np.testing.assert_array_equal(kept[2], np.loadtxt(np.array(before.decode().splitlines()))[2])
    assert json.loads((folder / "keypoints.json").read_text())["keypoints"][2]["origin"] == "manual"
    assert not np.array_equal(kept, np.loadtxt(np.array(before.decode().splitlines())))

    assert main(["keypoints", "--part", "cover", "--seed", "5", "--force", "--out", str(tmp_path)]) == 0
    assert json.loads((folder / "keypoints.json").read_text())["keypoints"][2]["origin"] == "fps"


def test_batch_errors_are_messages(tmp_path, capsys):
    assert main(["keypoints", "--kit", str(tmp_path / "nope.json"), "--out", str(tmp_path)]) == 2
    assert "cannot load kit" in capsys.readouterr().err
    assert main(["keypoints", "--part", "gear", "--out", str(tmp_path)]) == 2
    assert "no part gear" in capsys.readouterr().err
    assert main(["keypoints", "--k", "0", "--out", str(tmp_path)]) == 2


def test_committed_demo_keypoints_are_what_the_command_makes_today(tmp_path):
    committed = ROOT / "annotations" / "demo"
    assert main(["keypoints", "--kit", "demo", "--out", str(tmp_path)]) == 0
    for folder in sorted((tmp_path / "demo").iterdir()):
        for name in FILES:
            assert (committed / folder.name / name).read_bytes() == (folder / name).read_bytes(), (
                f"annotations/demo/{folder.name}/{name} is stale: regenerate with "
                "`pvra-viz keypoints --kit demo --out annotations`")
