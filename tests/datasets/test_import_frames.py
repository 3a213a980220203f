"""``pvra-viz import-frames`` (issue 29.1): a folder of colour and depth frames with one camera
file becomes a BOP scene, the originals untouched; what real recordings get wrong is named."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(command, *args):
    return subprocess.run([sys.executable, "-m", "pvra_viz.cli", command, *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def recording(nema17_bop, tmp_path):
    """Step 3 of the Nema17 fixture as a camera gives it: rgb/ and depth/ named by frame, a camera file."""
    scene = nema17_bop / "train" / "000003"
    folder = tmp_path / "recording"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for k, png in enumerate(sorted((scene / "rgb").glob("*.png"))):
        shutil.copy(png, folder / "rgb" / f"frame_{k + 1}.png")
        shutil.copy(scene / "depth" / png.name, folder / "depth" / f"frame_{k + 1}.png")
    camera = json.loads((nema17_bop / "camera.json").read_text())
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    return {"folder": folder, "camera": tmp_path / "camera.json", "scene": scene, "spec": nema17_bop / "kit.json"}


def test_frames_become_a_bop_scene_that_gt_info_and_the_reader_take(recording, tmp_path, nema17_bop):
    from pvra_viz.datasets import open_dataset

    before = _hashes(recording["folder"])
    out = tmp_path / "captured"
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", recording["spec"],
             "--step", 3, "--out", out)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["frames"] == 3
    assert _hashes(recording["folder"]) == before  # the originals untouched
    scene = out / "train" / "000003"
    for k in range(3):  # copied as they were, in the recording's order
        original = recording["folder"] / "depth" / f"frame_{k + 1}.png"
        assert (scene / "depth" / f"{k:06d}.png").read_bytes() == original.read_bytes()
        assert json.loads((scene / "frames.json").read_text())["images"][str(k)]["depth"] == str(original.resolve())
    cameras = json.loads((scene / "scene_camera.json").read_text())
    truth = json.loads((recording["scene"] / "scene_camera.json").read_text())
    assert np.allclose(cameras["0"]["cam_K"], truth["0"]["cam_K"])
    assert json.loads((scene / "scene_gt.json").read_text()) == {}
    # Not annotated yet: the reader says so for each frame.
    dataset = open_dataset(out)
    with pytest.raises(Exception, match="not annotated"):
        dataset.sample(3, 0)
    # Annotated (here: the fixture's true poses), gt-info renders the masks, and the reader reads it all.
    shutil.copy(recording["scene"] / "scene_gt.json", scene / "scene_gt.json")
    r = _run("gt-info", out, "--quiet")
    assert r.returncode == 0, r.stderr
    ours, truth_ds = open_dataset(out).sample(3, 1), open_dataset(nema17_bop).sample(3, 1)
    assert np.array_equal(ours.depth_m, truth_ds.depth_m)
    target = ours.kit.order.index(ours.target) + 1
    assert ((ours.labels == target) & (truth_ds.labels == target)).sum() >= 0.9 * (truth_ds.labels == target).sum()
    r = _run("check-data", out, "--quiet")
    assert r.returncode == 0, r.stderr

    # The same step again is refused, --overwrite imports it again; another step is another scene.
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", recording["spec"],
             "--step", 3, "--out", out)
    assert r.returncode == 2 and "imported already" in r.stderr
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", recording["spec"],
             "--step", 2, "--out", out)
    assert r.returncode == 0 and (out / "train" / "000002" / "rgb" / "000000.png").is_file()


def test_depth_in_the_wrong_unit_is_named_with_the_scale_that_fits(recording, tmp_path):
    camera = json.loads(recording["camera"].read_text())
    right = camera["depth_scale"]
    camera["depth_scale"] = right * 1000  # a sensor's 0.1 mm units declared as 100 mm
    bad = tmp_path / "bad_camera.json"
    bad.write_text(json.dumps(camera))
    out = tmp_path / "out"
    r = _run("import-frames", recording["folder"], "--camera", bad, "--kit", recording["spec"], "--step", 3,
             "--out", out)
    assert r.returncode == 2 and "wrong unit" in r.stderr and f"--depth-scale {right:g}" in r.stderr
    assert not out.exists()
    r = _run("import-frames", recording["folder"], "--camera", bad, "--kit", recording["spec"], "--step", 3,
             "--out", out, "--depth-scale", right)
    assert r.returncode == 0, r.stderr


def test_bad_intrinsics_and_sizes_are_named(recording, tmp_path):
    camera = json.loads(recording["camera"].read_text())
    cases = {"fx": ("missing field 'fx'", lambda c: c.pop("fx")),
             "swapped": ("principal point", lambda c: c.update(width=c["height"], height=c["width"], cx=c["cx"] * 3))}
    for name, (expected, damage) in cases.items():
        c = dict(camera)
        damage(c)
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(c))
        r = _run("import-frames", recording["folder"], "--camera", path, "--kit", recording["spec"], "--step", 3,
                 "--out", tmp_path / f"out_{name}")
        assert r.returncode == 2 and expected in r.stderr and len(r.stderr.strip().splitlines()) == 1, (name, r.stderr)

    # One frame whose colour is another size: that frame's error, the others imported.
    colour = recording["folder"] / "rgb" / "frame_2.png"
    cv2.imwrite(str(colour), np.zeros((60, 80, 3), np.uint8))
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", recording["spec"],
             "--step", 3, "--out", tmp_path / "out_sizes")
    assert r.returncode == 1 and "frame_2.png is 80x60" in r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["frames"] == 2


def test_an_import_never_deletes_annotations_nor_writes_outside_its_folder(recording, tmp_path):
    def imp(*extra, out=tmp_path / "captured", spec=recording["spec"]):
        return _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", spec,
                    "--step", 3, "--out", out, *extra)

    out = tmp_path / "captured"
    assert imp().returncode == 0
    scene = out / "train" / "000003"
    # --overwrite of a scene as it was imported: imported again.
    (recording["folder"] / "rgb" / "frame_3.png").unlink()
    r = imp("--overwrite")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (scene / "rgb").iterdir()) == ["000000.png", "000001.png"]
    assert not list(scene.parent.glob(".*"))  # no staging folder left beside it
    # Poses saved on it since: --overwrite is refused, and they stay.
    poses = (recording["scene"] / "scene_gt.json").read_bytes()
    (scene / "scene_gt.json").write_bytes(poses)
    r = imp("--overwrite")
    assert r.returncode == 2 and "scene_gt.json" in r.stderr and "Nothing was changed" in r.stderr, r.stderr
    assert (scene / "scene_gt.json").read_bytes() == poses

    # A split that is a path: refused before anything is read or written.
    r = imp("--split", "../elsewhere", out=tmp_path / "other")
    assert r.returncode == 2 and "--split '../elsewhere'" in r.stderr, r.stderr
    assert not (tmp_path / "elsewhere").exists() and not (tmp_path / "other").exists()

    # Another kit into the same folder would renumber the parts of the scenes annotated before.
    spec = json.loads(recording["spec"].read_text())
    spec["name"] = "another_kit"
    shutil.copytree(recording["spec"].parent / "models", tmp_path / "kit2" / "models")
    (tmp_path / "kit2" / "kit.json").write_text(json.dumps(spec))
    kit_before = (out / "kit.json").read_bytes()
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit",
             tmp_path / "kit2" / "kit.json", "--step", 2, "--out", out)
    assert r.returncode == 2 and "another_kit" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert (out / "kit.json").read_bytes() == kit_before and not (out / "train" / "000002").exists()

    # The folder's camera file damaged: named, one line.
    (out / "camera.json").write_text("{not json")
    r = _run("import-frames", recording["folder"], "--camera", recording["camera"], "--kit", recording["spec"],
             "--step", 2, "--out", out)
    assert r.returncode == 2 and "camera.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
