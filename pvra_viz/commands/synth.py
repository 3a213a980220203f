"""Generate a synthetic progressive-assembly RGB-D dataset (6DAPose or BOP layout).

Renders each assembly step of a kit on the CPU by exact ray casting: the parts assembled before
the step stand assembled on a table, the target and the parts still to come lie loose beside them,
cameras are drawn like the original 6DAPose generator's (0.25-0.5625 m, 35-65 degrees elevation,
any azimuth). Writes RGB, uint16 depth, label maps and every JSON file of the chosen layout.
Deterministic for a seed. Domain randomisation: see --colours, --lighting, --layout, --distractors, --noise.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kit", default="demo",
                        help="kit: 'demo' (built in), an assembly spec .json, or a 6DAPose dataset folder (default: demo)")
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty, unless --overwrite)")
    parser.add_argument("--views-per-step", type=int, default=8, metavar="N", help="views per assembly step (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same bytes (default 0)")
    parser.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    parser.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    parser.add_argument("--format", choices=["6dapose", "bop"], default="6dapose", help="dataset layout (default 6dapose)")
    parser.add_argument("--noise", action="store_true",
                        help="sensor noise: depth noise sigma = 6.25e-3 z^2 (1 mm at 0.4 m), dropped pixels at depth edges "
                             "and grazing angles, colour gain, exposure and noise (default off)")
    parser.add_argument("--colours", choices=["metal", "distinct"], default="metal",
                        help="part colours: 'metal' = drawn per layout from shared greys, metals and a few paints; "
                             "'distinct' = one fixed colour per part (default metal)")
    parser.add_argument("--lighting", choices=["random", "fixed"], default="random",
                        help="light direction, ambient level and table colour drawn per layout, or fixed (default random)")
    parser.add_argument("--layout", choices=["view", "step"], default="view",
                        help="'view': a new table layout (assembly place and yaw, loose parts) per view; "
                             "'step': one layout per step, the camera moves around it, as the original (default view)")
    parser.add_argument("--distractors", type=int, default=0, metavar="N",
                        help="up to N random boxes, cylinders and capsules on the table per layout (default 0)")
    parser.add_argument("--fov", type=float, default=60.0, metavar="DEG",
                        help="horizontal field of view in degrees (default 60, Gazebo's default camera)")
    parser.add_argument("--no-shadows", action="store_true", help="do not cast shadows")
    parser.add_argument("--depth-scale", type=float, default=None, metavar="MM",
                        help="mm per depth unit in the depth PNGs (default 1.0 for 6dapose, 0.1 for bop)")
    parser.add_argument("--split", default="train", help="BOP split folder (default train)")
    parser.add_argument("--overwrite", action="store_true", help="replace the output folder if it is a dataset this generator wrote (it holds pvra_synth.json and nothing else); any other non-empty folder is refused and left untouched")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pvra_viz.datasets.synth import OutputExistsError, SynthConfig, generate
    from pvra_viz.io import UnsafePathError
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.kits.spec import KitError

    try:
        config = SynthConfig(views_per_step=args.views_per_step, seed=args.seed, width=args.width, height=args.height,
                             format=args.format, noise=args.noise, colours=args.colours, lighting=args.lighting,
                             layout=args.layout, distractors=args.distractors, hfov_deg=args.fov,
                             shadows=not args.no_shadows, depth_scale=args.depth_scale, split=args.split)
    except ValueError as e:
        print(f"pvra-viz synth: {e}", file=sys.stderr)
        return 2
    try:
        kit = load_kit(args.kit)
    except KitError as e:
        print(f"pvra-viz synth: cannot load kit: {e}", file=sys.stderr)
        return 2
    try:
        summary = generate(kit, args.out, config, progress=not args.quiet, overwrite=args.overwrite)
    except (OutputExistsError, UnsafePathError, KitError) as e:
        print(f"pvra-viz synth: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"pvra-viz synth: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    print(f"pvra-viz synth: wrote {summary['samples']} samples ({summary['steps']} steps x {config.views_per_step} views, "
          f"{config.width}x{config.height}) of kit '{kit.name}' in the {config.format} layout to {summary['out']}")
    return 0
