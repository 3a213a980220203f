"""Export a method's predictions to a BOP results CSV (scene_id,im_id,obj_id,score,R,t,time).

--pred is resolved as in evaluate: a prediction-records file (NAME=FILE), a BOP CSV, or a built-in
method (gt, ...). Per sample with a pose: a row for the target (T_cam_target) and one for the base
(T_cam_base, or the base pose that gives T_cam_assembled), so importing the CSV gives the same
poses back. scene_id = the assembly step, im_id = the sample's number (both layouts). A records
file is read directly (no images); other methods run on every sample. Samples without a pose have
no row. --out is written atomically and never replaces a file unless --overwrite.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pvra_viz.commands import positive_int
    from pvra_viz.commands.evaluate import _steps

    parser.add_argument("data", metavar="DATA", help="dataset folder (6DAPose or BOP layout), or 'demo'")
    parser.add_argument("--pred", required=True, metavar="NAME[=FILE]", help="the method, as for evaluate")
    parser.add_argument("--out", required=True, metavar="FILE.csv", help="the BOP results CSV to write")
    parser.add_argument("--kit", default=None, metavar="SPEC", help="assembly spec .json (as for evaluate)")
    parser.add_argument("--split", default=None, help="BOP split folder")
    parser.add_argument("--steps", type=_steps, default=None, metavar="1,2,3", help="only these assembly steps")
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N", help="N samples spread over the steps")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args: argparse.Namespace) -> int:
    """``pvra-viz export-bop``: one method's predictions to a BOP results CSV."""
    from pvra_viz.datasets import DatasetError, SampleError, open_dataset
    from pvra_viz.metrics.evaluate import select_keys
    from pvra_viz.predictors.bop_csv import write_bop_csv
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.predictors.methods import RecordsMethod, resolve_method
    from pvra_viz.predictors.records import RecordError

    def fail(message: str) -> int:
        print(f"pvra-viz export-bop: {message}", file=sys.stderr)
        return 2

    out = Path(args.out)
    if out.suffix.lower() != ".csv":
        return fail(f"{out}: the output must be a .csv file")
    if out.exists() and not args.overwrite:
        return fail(f"{out}: exists; pass --overwrite to replace it")
    try:
        if args.data == "demo" and not Path("demo").exists():
            from pvra_viz.datasets.demo_data import demo_dataset_path

            dataset = open_dataset(demo_dataset_path(progress=False), kit=args.kit, split=args.split)
        else:
            dataset = open_dataset(args.data, kit=args.kit, split=args.split)
        keys = select_keys(dataset, args.steps, args.limit)
        method = resolve_method(args.pred, dataset, allow_plugins=True)  # the user typed it
    except (DatasetError, MethodError, ValueError) as e:
        return fail(str(e))
    predictions, skipped = [], 0
    try:
        for step, index in keys:
            sample_id = dataset.global_id(step, index)
            if isinstance(method, RecordsMethod):  # no need to read the images
                if sample_id not in method.file:
                    continue
                try:
                    p = method.file.get(sample_id)
                except RecordError as e:
                    return fail(str(e))
            else:
                try:
                    p = method.prediction(dataset.sample(step, index))
                except SampleError as e:
                    print(f"pvra-viz export-bop: warning: {e}", file=sys.stderr)
                    skipped += 1
                    continue
            if p.T_cam_target is not None or p.T_cam_assembled is not None or p.T_cam_base is not None:
                predictions.append(p)
    finally:
        method.close()
    write_bop_csv(out, predictions, dataset)
    print(f"wrote {out}: {len(predictions)} of {len(keys)} samples with a pose"
          + (f", {skipped} unreadable" if skipped else ""), flush=True)
    return 0
