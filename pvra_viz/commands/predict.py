"""Run a method (a PVRA checkpoint, a plugin, or any --pred method) on a dataset and write its
prediction records, so a model trained on a GPU machine can be scored and browsed elsewhere.

    pvra-viz predict --checkpoint runs/x/best.pth.tar --data DIR --out preds.jsonl
    pvra-viz predict --model mypkg.module:factory --data DIR --out preds.jsonl

The records file is JSON lines plus a side .npz of per-point arrays (see docs/file-formats.md,
"Prediction records"); `pvra-viz evaluate DIR --pred NAME=preds.jsonl` scores it.
"""

from __future__ import annotations

import argparse
import sys

from pvra_viz.commands import positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", metavar="FILE", help="a PVRA checkpoint (.pth.tar); default: the demo checkpoint")
    src.add_argument("--model", metavar="package.module:factory", help="a plugin Predictor")
    src.add_argument("--pred", metavar="NAME[=VALUE]", help="any method evaluate accepts (e.g. icp-gt)")
    parser.add_argument("--name", default=None, help="method name written in the records (default: pvra / the plugin's)")
    parser.add_argument("--data", required=True, help="dataset folder (6DAPose or BOP layout)")
    parser.add_argument("--kit", default=None, help="assembly spec (default: the dataset's own kit)")
    parser.add_argument("--split", default=None, help="BOP split folder")
    from pvra_viz.commands.evaluate import _steps

    parser.add_argument("--steps", type=_steps, default=None, metavar="1,2,3", help="comma-separated steps (default: all)")
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N", help="N samples spread over the dataset")
    parser.add_argument("--votes", action="store_true", help="also store per-point votes and inliers (large)")
    parser.add_argument("--out", required=True, help="records file to write (.jsonl; its .npz goes beside it)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing records file")
    parser.add_argument("--batch", type=positive_int, default=1, metavar="B",
                        help="samples the method runs on at once (a checkpoint's network: one batch; default 1)")
    parser.add_argument("--device", default="cpu", metavar="DEVICE",
                        help="where a checkpoint's network runs: cpu (default), cuda, cuda:N (untested on a GPU)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from pvra_viz.datasets import DatasetError, SampleError, open_dataset
    from pvra_viz.metrics.evaluate import select_keys
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.predictors.methods import resolve_method
    from pvra_viz.predictors.records import DEFAULT_ARRAYS, RecordError, RecordWriter, check_records_target

    out = Path(args.out)
    try:
        check_records_target(out, args.overwrite)  # the .jsonl and the .npz beside it
    except RecordError as e:
        print(f"pvra-viz predict: {e}", file=sys.stderr)
        return 2
    try:
        dataset = open_dataset(args.data, kit=args.kit, split=args.split)
        steps = args.steps
    except (DatasetError, ValueError) as e:
        print(f"pvra-viz predict: {e}", file=sys.stderr)
        return 2
    if args.model:
        spec = f"{args.name or 'plugin'}={args.model}"
    elif args.pred:
        spec = args.pred
    else:
        spec = f"{args.name or 'pvra'}={args.checkpoint}" if args.checkpoint else "pvra"
    try:
        keys = select_keys(dataset, steps, args.limit)  # a step the dataset lacks: one line
        from pvra_viz.predictors.pvra import use_device

        use_device(args.device)  # before the method is resolved: its network loads there
        method = resolve_method(spec, dataset, allow_plugins=True)  # the user typed it
    except (MethodError, ValueError) as e:
        print(f"pvra-viz predict: {e}", file=sys.stderr)
        return 2
    arrays = DEFAULT_ARRAYS + (("xyz", "votes_target_cam", "votes_assembled_cam", "voters_target",
                                "voters_assembled", "inliers_target", "inliers_assembled") if args.votes else ())
    n_fail = n_written = 0
    with RecordWriter(out, arrays=arrays) as writer:
        bar = tqdm(total=len(keys), desc=f"predict {method.name}", disable=args.quiet, file=sys.stderr)
        for start in range(0, len(keys), args.batch):
            samples = []
            for step, index in keys[start:start + args.batch]:
                try:
                    samples.append(dataset.sample(step, index))
                except SampleError as e:
                    print(f"skipping {dataset.global_id(step, index)}: {e}", file=sys.stderr)
            for pred in method.predictions(samples):
                n_fail += pred.failure is not None
                n_written += 1
                writer.add(pred)
            bar.update(min(args.batch, len(keys) - start))
        bar.close()
        try:
            check_records_target(out, args.overwrite)  # again: predicting takes a while, someone may have written there
        except RecordError as e:
            writer.abort()
            method.close()
            print(f"pvra-viz predict: {e}; the predictions were not written", file=sys.stderr)
            return 2
    method.close()
    skipped = len(keys) - n_written
    print(f"wrote {n_written} predictions of {method.name!r} ({n_fail} without a pose"
          + (f", {skipped} sample(s) unreadable" if skipped else "") + f") to {out}")
    return 0
