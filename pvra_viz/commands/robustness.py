"""Measure how methods degrade under sensor noise, calibration errors, reflections, lighting and
occlusion: every --pred on the dataset clean and through each corruption at each severity.

Writes into --out one evaluation folder per cell (clean/, <corruption>-<severity>/, each opened
by the Failures view like any evaluation) and robustness.json / robustness.md / robustness.html
with robustness_curves.png: per method, corruption and severity, Step Acc@0.15d (failures as
misses) with its 95 % interval and the drop from clean; the mean corruption accuracy and the
corruption error relative to --reference (ImageNet-C's mCE). Stopped (Ctrl-C) or failed part-way,
it keeps every finished cell: run the same command again to go on.

--list prints every corruption, one a line: its name, family and what severities 1..5 mean.
Exit code 0 on success, 2 for bad input (one line naming it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", nargs="?",
                        help="dataset folder (6DAPose or BOP layout), or 'demo' (the demo dataset)")
    parser.add_argument("--list", action="store_true", help="print every corruption and what its severities mean, then exit")
    parser.add_argument("--kit", default=None, metavar="SPEC", help="assembly spec .json (as for evaluate)")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--pred", action="append", default=[], metavar="NAME[=FILE]",
                        help="a method, repeatable, as for evaluate (a checkpoint, refine-X, icp-X, gt, a plugin)")
    parser.add_argument("--corruptions", default=None, metavar="NAME,NAME", help="default: every corruption (--list)")
    parser.add_argument("--severities", default="1-5", metavar="1-5|1,3,5", help="default 1-5; the clean run is always made")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="N samples spread over the steps")
    parser.add_argument("--reference", default=None, metavar="NAME", help="the method mCE is relative to (default: the first --pred)")
    parser.add_argument("--seed", type=int, default=0, help="corruption seed (default 0: the same inputs on every run)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes per evaluation (default 1)")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (new, empty, or a robustness run to resume)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def list_corruptions() -> list[str]:
    """One line per corruption: name, family, and severities 1..5."""
    from pvra_viz.datasets.corruptions import CORRUPTIONS, summary_line

    return [f"{c.name:20s} {c.family:20s} {summary_line(c)}" for c in CORRUPTIONS.values()]


def run(args: argparse.Namespace) -> int:
    """``pvra-viz robustness``: the sweep (or the list of corruptions)."""
    from pvra_viz.datasets import DatasetError, open_dataset
    from pvra_viz.datasets.corruptions import CORRUPTIONS, CorruptionError, get_corruption
    from pvra_viz.metrics.evaluate import EvaluationError
    from pvra_viz.metrics.report import OutputDirError
    from pvra_viz.metrics.robustness import parse_severities, sweep
    from pvra_viz.metrics.robustness_report import summary_rows
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.predictors.methods import resolve_methods

    def fail(message: str) -> int:
        print(f"pvra-viz robustness: {message}", file=sys.stderr)
        return 2

    if args.list:
        print("\n".join(list_corruptions()))
        return 0
    if args.data is None or not args.pred or args.out is None:
        return fail("give DATA, at least one --pred and --out (or --list)")
    try:
        corruptions = ([c.strip() for c in args.corruptions.split(",") if c.strip()] if args.corruptions
                       else list(CORRUPTIONS))
        for name in corruptions:
            get_corruption(name)
        severities = parse_severities(args.severities)
    except (CorruptionError, ValueError) as e:
        return fail(str(e))
    if args.limit is not None and args.limit < 1:
        return fail(f"--limit {args.limit}: expected a positive number of samples")
    try:
        if args.data == "demo" and not Path("demo").exists():
            from pvra_viz.datasets.demo_data import demo_dataset_path

            dataset = open_dataset(demo_dataset_path(progress=not args.quiet), kit=args.kit, split=args.split)
        else:
            dataset = open_dataset(args.data, kit=args.kit, split=args.split)
        methods = resolve_methods(args.pred, dataset, allow_plugins=True)  # the user typed them
    except (DatasetError, MethodError, ValueError) as e:
        return fail(str(e))
    n_cells = 1 + len(corruptions) * len(severities)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        print(f"{dataset.layout} dataset {dataset.root}: {', '.join(m.name for m in methods)} on {n_cells} cells "
              f"(clean + {len(corruptions)} corruptions x {len(severities)} severities)", flush=True)
        bar = tqdm(total=n_cells, desc="robustness", unit="cell", file=sys.stderr)

    def progress(cell: str, done: int, total: int) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{cell} {done}/{total}")

    def cell_done(result) -> None:
        if bar is not None:
            bar.update(len(result.cells) - bar.n)

    try:
        result = sweep(dataset, methods, args.out, corruptions, severities, limit=args.limit, reference=args.reference,
                       seed=args.seed, jobs=args.jobs, allow_plugins=True, progress=progress, on_cell=cell_done)
    except KeyboardInterrupt:
        return fail(f"interrupted; the finished cells are in {args.out}: run the same command again to go on")
    except (OutputDirError, EvaluationError, CorruptionError, MethodError, ValueError, OSError) as e:
        return fail(str(e))
    finally:
        if bar is not None:
            bar.close()
        for m in methods:
            m.close()
    print(f"{'method':24s} clean   mCA    mCE")
    for row in summary_rows(result):
        print(f"{row[0]:24s} {row[1]:>24s} {row[2]:>6s} {row[3]:>6s}")
    for m in result.methods:
        accs = {c: [x.acc for s in result.severities if (x := result.cell(m, c, s)) is not None and x.acc is not None]
                for c in result.corruptions}
        worst = sorted((sum(v) / len(v), c) for c, v in accs.items() if v)[:3]
        print(f"{m}: hardest corruptions (mean accuracy over the severities): "
              + ", ".join(f"{c} {acc:.2f}" for acc, c in worst))
    print(f"wrote {Path(args.out) / 'robustness.md'}, robustness.json, robustness.html and {len(result.cells)} evaluation folders")
    return 0
