"""Make recorded RGB-D frames a BOP scene that the app, gt-info and the annotation read.

FOLDER holds colour and depth images: rgb/ (or color/) beside depth/, paired by name, or
<stem>_color.png beside <stem>_depth.png. --camera is one camera file: BOP's camera.json (fx, fy,
cx, cy, width, height, depth_scale in mm per depth unit) or {"cam_K", "width", "height",
"depth_scale"}. The frames become scene --step of the BOP dataset --out (new, or a previous
import's: another step is another scene), the originals copied and never changed; frames.json
says which original each image is.

Before anything is written it names what makes a recording unusable: missing or inconsistent
intrinsics, depth in the wrong unit (the depth scale that would fit is suggested), colour and
depth of different sizes. One unreadable frame is that frame's error, the others imported.
Exit code 0, 1 when some frames failed, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folder", metavar="FOLDER", help="the recording: colour and depth images")
    parser.add_argument("--camera", required=True, metavar="FILE", help="camera file (intrinsics, size, depth_scale)")
    parser.add_argument("--kit", required=True, metavar="SPEC", help="the kit recorded: 'demo' or an assembly spec .json")
    parser.add_argument("--step", type=int, required=True, metavar="N", help="the assembly step the frames show (1..)")
    parser.add_argument("--out", required=True, metavar="DIR", help="the BOP dataset to write (new, or a previous import)")
    parser.add_argument("--split", default="train", help="BOP split folder (default train)")
    parser.add_argument("--depth-scale", type=float, default=None, metavar="MM",
                        help="mm per depth unit, instead of the camera file's")
    parser.add_argument("--overwrite", action="store_true", help="import a step that was imported already again")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz import-frames``: a recording as a BOP scene."""
    import math
    from pathlib import Path

    from pvra_viz.datasets import DatasetError
    from pvra_viz.datasets.import_frames import import_frames
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.kits.spec import KitError

    def fail(message: str) -> int:
        print(f"pvra-viz import-frames: {message}", file=sys.stderr)
        return 2

    if args.depth_scale is not None and (not math.isfinite(args.depth_scale) or args.depth_scale <= 0):
        return fail(f"--depth-scale must be a positive number of mm per unit, got {args.depth_scale}")
    try:
        kit = load_kit(args.kit)
        result = import_frames(Path(args.folder), Path(args.camera), Path(args.out), kit, args.step, args.split,
                               args.depth_scale, args.overwrite)
    except (DatasetError, KitError) as e:
        return fail(str(e))
    for line in result.failures:
        print(f"pvra-viz import-frames: FAIL: {line}", file=sys.stderr)
    print(json.dumps({"scene": str(result.scene), "frames": result.frames, "failed": len(result.failures)}), flush=True)
    return 1 if result.failures else 0
