"""Write the paper's qualitative figure: chosen samples (columns) seen by chosen methods (rows).

Each tile is the sample's RGB image with the target box (green) and the assembly box (red) of the
target part, a method's solid and the ground truth dashed, projected with the sample's
intrinsics, and the caption "T/A: x/y mm, e_step = z, pass/fail" from the metrics module.
Methods: --checkpoint FILE (PVRA checkpoints) and --pred NAME[=FILE] (a prediction-records file,
a BOP results CSV, or a built-in method such as gt); with none, the demo checkpoint.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (6DAPose or BOP layout), or 'demo'")
    parser.add_argument("--samples", required=True, metavar="ID[,ID ...]",
                        help="sample ids, comma-separated, e.g. stage_2/0,stage_3/4 (the figure's columns)")
    parser.add_argument("--out", required=True, metavar="FIG.png", help="the PNG to write")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="FILE", help="a PVRA checkpoint (repeatable)")
    parser.add_argument("--pred", action="append", default=[], metavar="NAME[=FILE]",
                        help="a prediction-records file or BOP CSV (NAME=FILE), or a built-in method (gt) (repeatable)")
    parser.add_argument("--kit", default=None, help="assembly spec .json (BOP datasets without kit.json)")
    parser.add_argument("--split", default=None, help="BOP split folder")
    parser.add_argument("--tile-width", type=int, default=480, metavar="PX", help="width of each image in the grid (default 480)")


def method_specs(args: argparse.Namespace) -> list[str]:
    """The methods in row order, as ``--pred`` specs; the demo checkpoint when none is given. A
    checkpoint's row is named after its file (``runs/best.pth.tar`` -> ``best``). ValueError for a
    --checkpoint that is not a checkpoint file name."""
    import re
    from pathlib import Path

    from pvra_viz.predictors.methods import CHECKPOINT_SUFFIXES

    specs = []
    for c in args.checkpoint:
        if not Path(c).name.lower().endswith(CHECKPOINT_SUFFIXES):
            raise ValueError(f"--checkpoint {c}: expected a checkpoint file ({', '.join(CHECKPOINT_SUFFIXES)})")
        name = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(c).name.split(".")[0]).strip("._-") or "checkpoint"
        specs.append(f"{name}={c}")
    return specs + list(args.pred) or ["pvra"]


def run(args: argparse.Namespace) -> int:
    from pvra_viz.datasets import DatasetError, SampleError, open_dataset
    from pvra_viz.figures import qualitative_figure, write_png
    from pvra_viz.metrics.errors import score_sample

    ids = [s.strip() for s in args.samples.split(",") if s.strip()]
    if not ids:
        print("pvra-viz figure: --samples needs at least one sample id", file=sys.stderr)
        return 2
    if not 64 <= args.tile_width <= 4096:
        print(f"pvra-viz figure: --tile-width must be in 64..4096, got {args.tile_width}", file=sys.stderr)
        return 2
    try:
        if args.data == "demo":
            from pvra_viz.datasets.demo_data import demo_dataset_path
            from pvra_viz.kits.demo import demo_kit

            dataset = open_dataset(demo_dataset_path(progress=True), kit=demo_kit())
        else:
            dataset = open_dataset(args.data, kit=args.kit, split=args.split)
    except DatasetError as e:
        print(f"pvra-viz figure: {e}", file=sys.stderr)
        return 2
    samples = []
    for sid in ids:
        try:
            samples.append(dataset.sample(*dataset.locate(sid)))
        except KeyError as e:
            print(f"pvra-viz figure: --samples: {e.args[0] if e.args else e}", file=sys.stderr)
            return 2
        except SampleError as e:
            print(f"pvra-viz figure: sample {sid} cannot be read: {e}", file=sys.stderr)
            return 2
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.predictors.methods import resolve_methods

    try:
        methods = resolve_methods(method_specs(args), dataset, allow_plugins=True)  # the user typed it
    except (MethodError, ValueError) as e:  # names the spec, the file and the line
        print(f"pvra-viz figure: {e}", file=sys.stderr)
        return 2
    # The same per-sample scores evaluate writes (the captions match samples.csv).
    image, tiles = qualitative_figure(samples, methods, score_sample, tile_width=args.tile_width)
    try:
        path = write_png(args.out, image)
    except OSError as e:
        print(f"pvra-viz figure: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    for method, row in zip(methods, tiles):
        for tile in row:
            print(f"{method.name:>16}  {tile.sample.id:<16} {tile.caption}")
    print(f"wrote {path} ({image.shape[1]}x{image.shape[0]} px, {len(methods)} methods x {len(samples)} samples)")
    return 0

