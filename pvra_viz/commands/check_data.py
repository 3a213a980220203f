"""Check a dataset's ground truth: reprojection error against the CAD models, counts.

For every sample (or --limit of them, spread over the dataset) the visible pixels of each part are
back-projected, moved into the part's frame with the ground-truth pose and measured against its
mesh. Prints per-step statistics, then, as its last line, one JSON object:
{"samples", "failed", "empty_target", "reproj_mean_mm", "reproj_p95_mm"}. Exits non-zero when a
sample fails to load or reproj_mean_mm >= the threshold (1 mm), saying why on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", help="dataset folder (6DAPose or BOP layout)")
    parser.add_argument("--kit", default=None,
                        help="assembly spec .json (needed for BOP unless the dataset has kit.json; "
                             "default for 6DAPose: the dataset's own kit)")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="check N samples spread over the dataset")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--threshold-mm", type=float, default=1.0, metavar="MM",
                        help="fail when the mean reprojection error reaches this (default 1.0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no per-step table")


def run(args: argparse.Namespace) -> int:
    from pvra_viz.datasets import DatasetError, open_dataset
    from pvra_viz.datasets.check import check_dataset, format_report

    if args.limit is not None and args.limit < 1:
        print("pvra-viz check-data: --limit must be >= 1", file=sys.stderr)
        return 2
    try:
        dataset = open_dataset(args.dir, kit=args.kit, split=args.split)
    except DatasetError as e:
        print(f"pvra-viz check-data: {e}", file=sys.stderr)
        return 2
    for w in getattr(dataset, "warnings", []):
        print(f"pvra-viz check-data: warning: {w}", file=sys.stderr)
    if not args.quiet:
        print(f"{dataset.layout} dataset {dataset.root}: kit '{dataset.kit.name}', {len(dataset)} samples in steps "
              f"{dataset.steps}", flush=True)
    result = check_dataset(dataset, limit=args.limit, progress=not args.quiet, threshold_mm=args.threshold_mm)
    if not args.quiet:
        for line in format_report(result, dataset.kit):
            print(line)
    sys.stdout.flush()
    for problem in result["problems"]:
        print(f"pvra-viz check-data: FAIL: {problem}", file=sys.stderr)
    sys.stderr.flush()
    keys = ("samples", "failed", "empty_target", "reproj_mean_mm", "reproj_p95_mm")
    print(json.dumps({k: result[k] for k in keys}), flush=True)
    return 0 if result["ok"] else 1
