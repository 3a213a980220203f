"""A capture as ``pvra-viz import-frames`` makes it, from a step of a generated BOP dataset (whose
poses are then the truth to compare with)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def import_capture(bop_root: Path, folder: Path, step: int = 3) -> dict:
    """{"out": the imported dataset, "scene": its scene folder, "truth": the source scene_gt.json}."""
    scene = bop_root / "train" / f"{step:06d}"
    recording = folder / "recording"
    (recording / "rgb").mkdir(parents=True)
    (recording / "depth").mkdir()
    for png in sorted((scene / "rgb").glob("*.png")):
        shutil.copy(png, recording / "rgb" / png.name)
        shutil.copy(scene / "depth" / png.name, recording / "depth" / png.name)
    out = folder / "capture"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "import-frames", str(recording), "--camera",
                        str(bop_root / "camera.json"), "--kit", str(bop_root / "kit.json"), "--step", str(step),
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return {"out": out, "scene": out / "train" / f"{step:06d}",
            "truth": json.loads((scene / "scene_gt.json").read_text()), "fixture": bop_root}


def true_pose(capture: dict, kit, image: int, part: str):
    from pvra_viz import geometry
    from pvra_viz.datasets.bop import bop_obj_ids

    oid = bop_obj_ids(kit)[part]
    entry = next(e for e in capture["truth"][str(image)] if e["obj_id"] == oid)
    return geometry.T_from_bop(entry["cam_R_m2c"], entry["cam_t_m2c"])


@pytest.fixture(scope="module")
def moving_camera(tmp_path_factory, nema17_kit):
    """A Nema17 BOP set whose parts stay put in each scene while the camera moves (layout 'step'),
    320x240 with sensor noise; its scene_gt.json set aside as the truth."""
    from pvra_viz.datasets.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("propagate") / "moving"
    generate(nema17_kit, out, SynthConfig(width=320, height=240, views_per_step=4, seed=8, format="bop", noise=True,
                                          layout="step"), progress=False)
    return out


def unannotated_copy(moving_camera, folder, step: int, drop_camera_poses: bool = False):
    """A copy without poses (an unannotated recording); returns (root, truth {image: {part: T}})."""
    root = folder / "capture"
    shutil.copytree(moving_camera, root)
    scene = root / "train" / f"{step:06d}"
    gt = json.loads((scene / "scene_gt.json").read_text())
    (scene / "scene_gt.json").unlink()
    for name in ("scene_gt_info.json",):
        (scene / name).unlink(missing_ok=True)
    from pvra_viz import geometry
    from pvra_viz.annotation.frames import Recording
    from pvra_viz.datasets.bop import bop_obj_ids

    ids = {v: k for k, v in bop_obj_ids(Recording(root).kit).items()}
    truth = {int(im): {ids[e["obj_id"]]: geometry.T_from_bop(e["cam_R_m2c"], e["cam_t_m2c"]) for e in entries
                       if e["obj_id"] in ids} for im, entries in gt.items()}
    if drop_camera_poses:
        cams = json.loads((scene / "scene_camera.json").read_text())
        for cam in cams.values():
            cam.pop("cam_R_w2c"), cam.pop("cam_t_w2c")
        (scene / "scene_camera.json").write_text(json.dumps(cams))
    return root, truth
