"""Prepare a dataset's training views once, on every core: each view's candidates (plane removal,
normals, the resized image), roles and keypoint targets written to a cache on disk that every
training process reads memory-mapped (pvra_viz/models/prepared.py has the layout).

The cache is keyed by the dataset's files, its split, the kit's contents and the settings that shape a view (--preset, --set of
those fields, the keypoints): pass the same ones train will get. A stopped run resumes where it
stopped; `train` prepares whatever is still missing itself. An unreadable sample is listed and
skipped (exit code 1), as training skips it. Exit code 2 for bad input (one line naming it).
"""

from __future__ import annotations

import argparse
import sys

from pvra_viz.commands import positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", help="dataset folder (6DAPose or BOP layout)")
    parser.add_argument("--kit", default=None, help="assembly spec (default: the dataset's own kit)")
    parser.add_argument("--annotations", default="annotations",
                        help="keypoint folder: <DIR>/<kit>/<part>/farthest_<K>.txt (default: ./annotations)")
    parser.add_argument("--preset", default="small", choices=["small", "paper"], help="network size (default small)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a model config field train will get, e.g. --set max_candidates=32768 (repeatable)")
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N",
                        help="only the N views train --limit N --seed S draws")
    parser.add_argument("--seed", type=int, default=0, help="with --limit: train's --seed (default 0)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N", help="processes (default: every core)")
    parser.add_argument("--cache", default=None, metavar="DIR",
                        help="cache root (default $PVRA_VIZ_CACHE/prepared or ~/.cache/pvra-viz/prepared)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz prepare``: fill the prepared-view cache of a dataset."""
    import os
    import time

    from pvra_viz.commands.train import _overrides
    from pvra_viz.datasets import DatasetError, open_dataset
    from pvra_viz.models.config import ModelConfig
    from pvra_viz.models.views import drawn_positions
    from pvra_viz.models.prepared import PreparedError, prepare
    from pvra_viz.models.targets import KeypointsMissingError, load_kit_keypoints

    def fail(message: str) -> int:
        print(f"pvra-viz prepare: {message}", file=sys.stderr)
        return 2

    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        return fail(f"--jobs {jobs}: expected 1 or more")
    try:
        dataset = open_dataset(args.data, kit=args.kit)
        cfg = ModelConfig.from_preset(args.preset, n_steps=dataset.kit.n_steps, **_overrides(args.set))
        keypoints = load_kit_keypoints(dataset.kit, args.annotations, cfg.k_keypoints)
        positions = drawn_positions(len(dataset), args.limit, args.seed)  # those train takes
        t0 = time.perf_counter()
        prepared = prepare(dataset, cfg, keypoints, root=args.cache, indices=positions, jobs=jobs,
                           progress=not args.quiet, data=args.data, kit=args.kit)
    except (DatasetError, KeypointsMissingError, PreparedError, ValueError) as e:
        return fail(str(e))
    skipped = prepared.skipped(positions)
    n = len(positions)
    print(f"{n - len(skipped)} of {n} views prepared in {prepared.folder} ({time.perf_counter() - t0:.1f} s)")
    for reason in skipped:
        print(f"skipped: {reason}", file=sys.stderr)
    return 1 if skipped else 0
