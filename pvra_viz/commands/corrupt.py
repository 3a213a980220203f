"""Write a corrupted copy of a dataset in its own layout: the same samples and ground-truth poses,
with the colour and depth images, the intrinsics and (under an occluder) the labels that the
corruption gives, so that a method outside pvra-viz can be run and scored on exactly those inputs.

pvra-viz robustness --list names every corruption and what its severities mean. --out must be new,
empty or a previous corrupted copy; it is written beside and moved into place when complete.
Exit code 0 on success, 2 for bad input (one line naming it).
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", help="dataset folder (6DAPose or BOP layout)")
    parser.add_argument("--kit", default=None, metavar="SPEC", help="assembly spec .json (as for evaluate)")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--corruption", required=True, metavar="NAME", help="one of pvra-viz robustness --list")
    parser.add_argument("--severity", type=int, required=True, metavar="S", help="1 .. 5")
    parser.add_argument("--seed", type=int, default=0, help="the corruption's seed (default 0, as robustness uses)")
    parser.add_argument("--out", required=True, metavar="DIR", help="the copy's folder")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz corrupt``: the dataset read through one corruption, written as a dataset."""
    from pvra_viz.datasets import DatasetError, SampleError, open_dataset
    from pvra_viz.datasets.corrupt_copy import write_corrupted_copy
    from pvra_viz.datasets.corrupted import CorruptedDataset
    from pvra_viz.datasets.corruptions import CorruptionError, check_severity
    from pvra_viz.manifest import OutputDirError

    def fail(message: str) -> int:
        print(f"pvra-viz corrupt: {message}", file=sys.stderr)
        return 2

    try:
        if check_severity(args.severity) == 0:
            raise CorruptionError("severity 0 is the clean dataset itself: choose 1 .. 5")
        dataset = CorruptedDataset(open_dataset(args.data, kit=args.kit, split=args.split), args.corruption,
                                   args.severity, args.seed)
    except (CorruptionError, DatasetError) as e:
        return fail(str(e))
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(dataset), desc="corrupt", unit="sample", file=sys.stderr)
    try:
        out, skipped = write_corrupted_copy(dataset, args.out,
                                            None if bar is None else (lambda d, n: bar.update(d - bar.n)))
    except (OutputDirError, CorruptionError, SampleError, ValueError, OSError) as e:
        return fail(str(e))
    finally:
        if bar is not None:
            bar.close()
    print(f"wrote {len(dataset) - len(skipped)} samples of {dataset.root} read through {dataset.spec} "
          f"(seed {args.seed}) to {out}")
    for reason in skipped:  # copied as they were: unreadable there as here
        print(f"skipped: {reason}", file=sys.stderr)
    return 1 if skipped else 0
