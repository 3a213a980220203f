"""Pick keypoints on every part of a kit by farthest point sampling and export them.

Writes, for each part, <out>/<kit>/<part>/: farthest.txt (K = 8) and farthest_<K>.txt
(one `x y z` line per keypoint, metres, part frame, as PVN3D reads them), corners.txt,
center.txt, radius.txt and keypoints.json (the mesh's geometry hash, method, seed, per-keypoint
origin and surface location). The same files as the Keypoints view of the app exports.

A part whose existing keypoints.json holds manual, imported or fixed keypoints is left alone
(FPS never silently overwrites a manual edit): pass --keep-fixed to keep its fixed keypoints
and sample only the others, or --force to replace them all.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pvra_viz.io import UnsafePathError
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import KeypointAnnotation, ManualOverwriteError, initial_annotation
from pvra_viz.keypoints.fps import DEFAULT_K, DEFAULT_N_SAMPLES, DEFAULT_SEED, SOURCES, FPSSettings
from pvra_viz.keypoints.limits import K_MAX, K_MIN, KeypointCountError, check_k
from pvra_viz.kits.catalog import load_kit
from pvra_viz.kits.spec import KitError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kit", default="demo", help="'demo' (built in), a kit spec .json or a 6DAPose folder (default: demo)")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help=f"keypoints per part, {K_MIN} to {K_MAX} (default: {DEFAULT_K})")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"random seed of the surface sample and of the first keypoint (default: {DEFAULT_SEED})")
    parser.add_argument("--source", choices=SOURCES, default="surface",
                        help="sample FPS from a uniform surface sample or from the mesh vertices, as upstream PVN3D (default: surface)")
    parser.add_argument("--n-samples", type=int, default=DEFAULT_N_SAMPLES,
                        help=f"size of the surface sample (default: {DEFAULT_N_SAMPLES})")
    parser.add_argument("--init-center", action="store_true",
                        help="start FPS from the bounding-box centre (PVN3D's init_center) instead of a random point")
    parser.add_argument("--out", default="annotations", help="annotations folder; files go to OUT/<kit>/<part>/ (default: annotations)")
    parser.add_argument("--part", action="append", dest="parts", metavar="NAME", help="only this part (repeatable; default: every part)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--keep-fixed", action="store_true", help="keep the fixed keypoints of an existing export and sample only the rest")
    group.add_argument("--force", action="store_true", help="replace existing keypoints even where they were edited by hand")


def run(args: argparse.Namespace) -> int:
    try:
        settings = FPSSettings(source=args.source, n_samples=args.n_samples, seed=args.seed, init_center=args.init_center)
    except ValueError as e:
        print(f"pvra-viz keypoints: {e}", file=sys.stderr)
        return 2
    try:
        check_k(args.k, "--k")
    except KeypointCountError as e:
        print(f"pvra-viz keypoints: {e}", file=sys.stderr)
        return 2
    try:
        kit = load_kit(args.kit)
    except KitError as e:
        print(f"pvra-viz keypoints: cannot load kit: {e}", file=sys.stderr)
        return 2
    names = args.parts or list(kit.parts)
    unknown = [n for n in names if n not in kit.parts]
    if unknown:
        print(f"pvra-viz keypoints: kit '{kit.name}' has no part {', '.join(unknown)} (parts: {', '.join(kit.parts)})", file=sys.stderr)
        return 2
    out = Path(args.out)
    units = files.kit_mesh_units(kit)
    failed = 0
    for name in names:
        part = kit.parts[name]
        try:
            folder = files.annotation_dir(out, kit.name, name)
        except UnsafePathError as e:
            print(f"{name}: not written: {e}", file=sys.stderr)
            failed += 1
            continue
        try:
            ann = _sample(kit.name, part, folder, args.k, settings, args.keep_fixed, args.force)
        except ManualOverwriteError as e:
            print(f"{name}: not written: the keypoints in {folder} were edited by hand ({e}); "
                  "pass --keep-fixed to keep the fixed ones or --force to replace them", file=sys.stderr)
            failed += 1
            continue
        except files.KeypointFileError as e:
            print(f"{name}: not written: the existing keypoints cannot be read: {e}; pass --force to replace them", file=sys.stderr)
            failed += 1
            continue
        left: list[str] = []
        paths = files.write_export(out, kit.name, part, ann.state, units, ann.surface, notes=left)
        print(f"{name}: {ann.state.k} keypoints -> {folder} ({', '.join(p.name for p in paths)})")
        for note in left:
            print(f"  note: {note}")
        for check in ann.checks():
            print(f"  {check.severity}: {check.message}")
        if (folder / files.DRAFT_NAME).is_file():
            print(f"  note: the app's unsaved draft {folder / files.DRAFT_NAME} was left as it is")
    return 1 if failed else 0


def _sample(kit_name: str, part, folder: Path, k: int, settings: FPSSettings, keep_fixed: bool, force: bool) -> KeypointAnnotation:
    existing = None
    if not force and folder.is_dir() and ((folder / files.JSON_NAME).is_file() or any(folder.glob("farthest*.txt"))):
        existing = files.read_export(folder, part)
    if existing is None:
        return initial_annotation(kit_name, part, k, settings)
    ann = KeypointAnnotation(kit_name, part, existing.state)
    ann.rerun_fps("unfixed" if keep_fixed else "all", k=k, settings=settings)
    return ann
