"""A capture as ``pvra-viz import-frames`` makes it, from a step of a generated BOP dataset (whose
poses are then the truth to compare with)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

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
