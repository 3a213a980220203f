"""Write scene_gt_info.json, mask/ and mask_visib/ of every scene of a BOP dataset from its
scene_gt.json (the poses), scene_camera.json and depth images, by rendering each CAD model at its
pose: what bop_toolkit's calc_gt_info.py and calc_gt_masks.py compute, without an OpenGL renderer
(exact ray casting; bop19 visibility with --delta-mm, 15 by default).

The models: the --kit's parts by obj_id (or the dataset's kit.json), else models/obj_<id>.ply.
Files of those names that pvra-viz gt-info did not write are never replaced without --overwrite
(nothing is written then, and the files are named). One unreadable image is that image's error:
listed on stderr, the others written. Exit code 0 on success, 1 when some images failed, 2 for
bad input (one line naming it).
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", help="BOP dataset folder")
    parser.add_argument("--kit", default=None, metavar="SPEC",
                        help="assembly spec .json whose parts carry obj ids (default: the dataset's kit.json if "
                             "it has one, else the meshes of models/)")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--delta-mm", type=float, default=15.0, metavar="MM",
                        help="visibility tolerance: rendered at most this far behind the observed depth (default 15)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace scene_gt_info.json and masks that another tool wrote")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz gt-info``: BOP's per-pose info and masks, rendered from the CAD."""
    import math
    from pathlib import Path

    from pvra_viz.datasets import DatasetError
    from pvra_viz.datasets.bop import KIT_FILE, PREFERRED_SPLITS, find_splits
    from pvra_viz.datasets.gt_info_files import write_gt_info
    from pvra_viz.kits.spec import KitError, load_spec

    def fail(message: str) -> int:
        print(f"pvra-viz gt-info: {message}", file=sys.stderr)
        return 2

    root = Path(args.data)
    if not root.is_dir():
        return fail(f"{root}: no such folder (expected a BOP dataset)")
    if not math.isfinite(args.delta_mm) or args.delta_mm <= 0:
        return fail(f"--delta-mm must be a positive number of mm, got {args.delta_mm}")
    splits = find_splits(root)
    split = args.split or next((s for s in PREFERRED_SPLITS if s in splits), splits[0] if splits else None)
    if split is None or split not in splits:
        return fail(f"{root}: no split {'named ' + repr(split) + ' ' if split else ''}with <scene:06d>/scene_gt.json "
                    f"folders (splits found: {', '.join(splits) or 'none'})")
    kit = None
    spec = args.kit or (root / KIT_FILE if (root / KIT_FILE).is_file() else None)
    if spec is not None:
        try:
            kit = load_spec(spec)
        except KitError as e:
            return fail(f"cannot load the kit {spec}: {e}")
    try:
        result = write_gt_info(root, split, kit=kit, delta_mm=args.delta_mm, overwrite=args.overwrite,
                               progress=not args.quiet)
    except DatasetError as e:
        return fail(str(e))
    for line in result.failures:
        print(f"pvra-viz gt-info: FAIL: {line}", file=sys.stderr)
    print(json.dumps({"scenes": result.scenes, "images": result.images, "poses": result.poses,
                      "failed": len(result.failures)}), flush=True)
    return 1 if result.failures else 0
