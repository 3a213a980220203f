"""Check the ground-truth poses of a dataset against its depth: every pose is snapped (robust
point-to-plane ICP from several starts over the part's symmetry, as refine-X searches; bounded
move) and compared with the observed depth before and after.

Writes --out/labels.csv, one row per pose, worst first: sample id, step, part, its role at the
step, the suspicion (>= 1: flagged), the snap's move (MSSD, mm and x d), the depth agreement and
mean residual before and after, BOP's visible fraction, the points fitted and what the snap did.
Prints the flagged poses, then one JSON line {"samples", "poses", "flagged", "failed"}. The dataset
is only read. Exit code 0 on success (flagged poses included), 1 when samples failed to load,
2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", help="dataset folder (6DAPose or BOP layout), or 'demo'")
    parser.add_argument("--kit", default=None, metavar="SPEC", help="assembly spec .json (as for evaluate)")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="check N samples spread over the dataset")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (new, empty, or a previous run's)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="processes (default 1); the same rows with any N")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz check-labels``: the labels most likely wrong, first."""
    from pathlib import Path

    from pvra_viz.annotation.check_labels import CheckLabelsError, check_labels, labels_csv
    from pvra_viz.datasets import DatasetError, open_dataset
    from pvra_viz.io import atomic_write_text
    from pvra_viz.manifest import OutputDirError, check_replaceable, record_folder

    def fail(message: str) -> int:
        print(f"pvra-viz check-labels: {message}", file=sys.stderr)
        return 2

    if args.limit is not None and args.limit < 1:
        return fail("--limit must be >= 1")
    if args.jobs < 1:
        return fail(f"--jobs {args.jobs}: expected 1 or more")
    try:
        out = check_replaceable(Path(args.out), "check-labels")
        dataset = open_dataset(args.data, kit=args.kit, split=args.split)
    except (OutputDirError, DatasetError) as e:
        return fail(str(e))
    try:
        rows, errors = check_labels(dataset, limit=args.limit, progress=not args.quiet, jobs=args.jobs)
    except CheckLabelsError as e:  # a worker process that stopped: one line, nothing written
        return fail(str(e))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "labels.csv", labels_csv(rows))
    record_folder(out, "check-labels")
    flagged = [r for r in rows if r.flagged]
    for r in flagged[:20]:
        agreement = "-" if r.agreement_before is None else f"{r.agreement_before:.0%}"
        print(f"flagged: {r.sample_id} {r.part} ({r.role}): snap moved {r.move_mm:.1f} mm ({r.move_d:.3f} d), "
              f"depth agrees on {agreement}; {r.snap}")
    if len(flagged) > 20:
        print(f"... and {len(flagged) - 20} more in {out / 'labels.csv'}")
    for e in errors:
        print(f"pvra-viz check-labels: FAIL: {e}", file=sys.stderr)
    samples = len({r.sample_id for r in rows})
    print(json.dumps({"samples": samples, "poses": len(rows), "flagged": len(flagged), "failed": len(errors)}), flush=True)
    return 1 if errors else 0
