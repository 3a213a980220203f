"""Score methods on a dataset with the paper's metrics: Table 2, threshold curves, per-sample table.

Each --pred NAME=FILE reads a BOP results CSV (.csv: scene_id = step, im_id = the sample's number)
or a prediction-records file (any other name); --pred gt scores the dataset's own ground truth
(every error 0, every accuracy 1: a test of the pipeline on your data). Writes into --out:
samples.csv (one row per sample and method), report.json, report.md (Table 2 overall and per
step) and curves.png; prints the table. --out must be new, empty or a previous evaluate output.
Exit code 0 on success, 2 for bad input (the message names the file and line).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pvra_viz.commands import positive_int


def _steps(text: str) -> list[int]:
    try:
        steps = sorted({int(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected step numbers separated by commas, e.g. 1,2,3; got {text!r}") from None
    if not steps:
        raise argparse.ArgumentTypeError("no step given")
    return steps


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA", help="dataset folder (6DAPose or BOP layout), or 'demo' (the demo dataset)")
    parser.add_argument("--kit", default=None, metavar="SPEC",
                        help="assembly spec .json (needed for BOP unless the dataset has kit.json; "
                             "default for 6DAPose: the dataset's own kit)")
    parser.add_argument("--split", default=None, help="BOP split folder (default: train, else the one that exists)")
    parser.add_argument("--pred", action="append", required=True, metavar="NAME[=FILE]",
                        help="a method to score, repeatable: NAME=FILE.csv (BOP results), NAME=FILE (prediction "
                             "records) or a built-in name (gt)")
    parser.add_argument("--steps", type=_steps, default=None, metavar="1,2,3", help="only these assembly steps")
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N",
                        help="score N samples spread over the (chosen) steps")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (new, empty, or a previous evaluate output)")
    parser.add_argument("--jobs", type=positive_int, default=1, metavar="N", help="worker processes (default 1)")
    parser.add_argument("--batch", type=positive_int, default=1, metavar="B",
                        help="samples each method runs on at once: a checkpoint's network sees B views as one batch "
                             "(the same poses as one at a time, within float tolerance; default 1)")
    parser.add_argument("--device", default="cpu", metavar="DEVICE",
                        help="where checkpoints' networks run: cpu (default), cuda, cuda:N (untested on a GPU)")
    parser.add_argument("--accuracy-interval", choices=("wilson", "clopper-pearson"), default="wilson",
                        help="the 95 %% interval of each accuracy: Wilson's score interval (default) or "
                             "Clopper-Pearson's exact one (wider, never below 95 %% coverage)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz evaluate``: resolve the methods, score every sample, write and print the report."""
    from pvra_viz.datasets import DatasetError, open_dataset
    from pvra_viz.metrics.evaluate import EvaluationError, evaluate, select_keys
    from pvra_viz.metrics.report import OutputDirError, check_output_dir, write_report
    from pvra_viz.metrics.report_html import worst_tiles
    from pvra_viz.metrics.tables import format_table
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.predictors.methods import resolve_methods

    def fail(message: str) -> int:
        print(f"pvra-viz evaluate: {message}", file=sys.stderr)
        return 2

    try:
        check_output_dir(args.out)
    except OutputDirError as e:
        return fail(str(e))
    try:
        if args.data == "demo" and not Path("demo").exists():
            from pvra_viz.datasets.demo_data import demo_dataset_path

            dataset = open_dataset(demo_dataset_path(progress=not args.quiet), kit=args.kit, split=args.split)
        else:
            dataset = open_dataset(args.data, kit=args.kit, split=args.split)
    except DatasetError as e:
        return fail(str(e))
    for w in getattr(dataset, "warnings", []):
        print(f"pvra-viz evaluate: warning: {w}", file=sys.stderr)
    try:
        from pvra_viz.predictors.pvra import use_device

        use_device(args.device)  # before the methods are resolved: their networks load there
        keys = select_keys(dataset, args.steps, args.limit)
        methods = resolve_methods(args.pred, dataset, allow_plugins=True)  # the user typed it
    except (MethodError, ValueError) as e:
        return fail(str(e))
    if not keys:
        return fail(f"{dataset.location}: no samples to score")
    if not args.quiet:
        print(f"{dataset.layout} dataset {dataset.root}: kit '{dataset.kit.name}', scoring {len(keys)} samples "
              f"with {', '.join(m.name for m in methods)}", flush=True)

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(keys), desc="evaluate", unit="sample", file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.update(done - bar.n)

    try:
        result = evaluate(dataset, methods, steps=args.steps, limit=args.limit, jobs=args.jobs, progress=progress,
                          allow_plugins=True,  # the user typed these --pred on the command line
                          batch=args.batch, device=args.device)
        tiles = worst_tiles(result, dataset, methods)  # report.html's images, drawn while the methods are open
    except KeyboardInterrupt:
        return fail("interrupted; nothing written")
    except EvaluationError as e:
        return fail(str(e))
    finally:
        if bar is not None:
            bar.close()
        for m in methods:
            m.close()
    result.accuracy_interval = args.accuracy_interval
    try:
        paths = write_report(result, args.out, tiles=tiles)
    except (OutputDirError, OSError) as e:
        return fail(str(e))
    for line in format_table(result.overall()):
        print(line)
    if result.unreadable:
        print(f"{len(result.unreadable)} sample(s) could not be read (see report.md)")
    print(f"wrote {', '.join(str(p) for p in paths.values())}", flush=True)
    return 0
