"""pvra-viz: the command line. Each subcommand lives in pvra_viz/commands/<name>.py.

A command module has a docstring (its first line is the help text), ``add_arguments(parser)``
and ``run(args) -> int``. Modules are imported only when their command runs, so
``pvra-viz --help`` stays fast and one broken command cannot take the others down.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pvra_viz.allocator import keep_freed_memory

# subcommand -> module under pvra_viz.commands
COMMANDS = {
    "app": "app",
    "synth": "synth",
    "check-data": "check_data",
    "keypoints": "keypoints",
    "prepare": "prepare",
    "train": "train",
    "predict": "predict",
    "evaluate": "evaluate",
    "export-bop": "export_bop",
    "figure": "figure",
    "robustness": "robustness",
    "corrupt": "corrupt",
    "gt-info": "gt_info",
    "check-labels": "check_labels",
    "import-frames": "import_frames",
}

_HELP = {
    "app": "Run the viewer in the browser (same as python app.py).",
    "synth": "Generate a synthetic progressive-assembly RGB-D dataset (6DAPose or BOP layout).",
    "check-data": "Check a dataset's ground truth: reprojection error against the CAD models, counts.",
    "keypoints": "Pick keypoints on every part of a kit by farthest point sampling and export them.",
    "prepare": "Prepare a dataset's training views once on every core, into a cache that train reads memory-mapped.",
    "train": "Train the PVRA network (one device, or torchrun for several) and write checkpoints.",
    "predict": "Run a checkpoint or a plugin on a dataset and write prediction records.",
    "evaluate": "Score methods (prediction files, BOP CSV, gt) with the paper's metrics: Table 2, curves, per-sample table.",
    "export-bop": "Export a method's predictions (records, gt, ...) to a BOP results CSV.",
    "figure": "Write the qualitative figure: chosen samples x methods, predicted boxes solid, ground truth dashed.",
    "robustness": "Measure how methods degrade under corruptions (sensor noise, calibration, reflections, light, occlusion).",
    "corrupt": "Write a corrupted copy of a dataset (one corruption at one severity) in its own layout.",
    "gt-info": "Write a BOP dataset's scene_gt_info.json and masks from its scene_gt.json, the CAD and the depth.",
    "check-labels": "Snap every ground-truth pose to the depth and rank the poses by how far it moved and how badly the depth disagrees.",
    "import-frames": "Make recorded colour and depth frames a BOP scene (checking intrinsics, depth unit, sizes).",
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``pvra-viz`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    keep_freed_memory()  # image-sized temporaries reuse their pages (pvra_viz/allocator.py says why)
    parser = argparse.ArgumentParser(prog="pvra-viz", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        sub.add_parser(name, help=_HELP[name], add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_usage(sys.stderr)
            print(f"pvra-viz: unknown command {argv[0]!r} (choose from {', '.join(COMMANDS)})", file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    module = importlib.import_module(f"pvra_viz.commands.{COMMANDS[argv[0]]}")
    cmd_parser = argparse.ArgumentParser(prog=f"pvra-viz {argv[0]}", description=module.__doc__,
                                         formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(cmd_parser)
    return int(module.run(cmd_parser.parse_args(argv[1:])) or 0)


if __name__ == "__main__":
    sys.exit(main())
