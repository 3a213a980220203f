"""Run the viewer: the kit assembled step by step, the keypoint editor and the dataset browser.

Binds 127.0.0.1 unless --host says otherwise; refuses a busy port instead of moving to another.
Refuses requests from other sites' pages; beyond loopback every request needs the printed token
(pvra_viz/viewer/security.py).
"""

from __future__ import annotations

import argparse
import sys
import threading


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pvra_viz.commands import positive_int  # evaluate's --batch, the same check
    parser.add_argument("--kit", default="demo",
                        help="kit to show: 'demo' (built in), an assembly spec .json, or a 6DAPose dataset folder (default: demo)")
    parser.add_argument("--data", default=None,
                        help="dataset folder for the Dataset view (6DAPose or BOP layout; default: the built-in demo dataset)")
    parser.add_argument("--annotations", default="annotations",
                        help="folder where keypoint files are exported, as <kit>/<part>/ (default: ./annotations)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 opens the app to the network)")
    parser.add_argument("--port", type=int, default=8080, help="port to listen on (default 8080; 0 = any free port)")
    parser.add_argument("--token", default=None,
                        help="a secret every request must carry (?token=... in the URL); default: none on 127.0.0.1, "
                             "a new random one printed in the URL with any other --host")
    parser.add_argument("--evaluations", default=None, metavar="DIR",
                        help="the folder under which the Evaluation view may write its output folders "
                             "(default: the user cache's evaluations/)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="FILE",
                        help="a PVRA checkpoint to run on the shown sample (repeatable; default: the demo checkpoint "
                             "on the demo dataset)")
    parser.add_argument("--model", action="append", default=[], metavar="package.module:factory",
                        help="a plugin: factory() returns a pvra_viz.predictors.Predictor (repeatable; the only "
                             "way to load one: the browser never makes the app import code)")
    parser.add_argument("--predictions", action="append", default=[], metavar="NAME=FILE",
                        help="predictions from a file: prediction records, or a BOP results CSV (.csv) (repeatable)")
    parser.add_argument("--no-auto-evaluate", dest="auto_evaluate", action="store_false",
                        help="do not evaluate the loaded methods on the dataset in the background at start (it is "
                             "also off with --evaluation)")
    parser.add_argument("--evaluation", default=None, metavar="DIR",
                        help="a pvra-viz evaluate output folder for the Failures view to open")
    parser.add_argument("--device", default="cpu", metavar="DEVICE",
                        help="where checkpoints' networks run: cpu (default), cuda, cuda:N (untested on a GPU)")
    parser.add_argument("--batch", type=positive_int, default=1, metavar="B",
                        help="samples each method runs on at once in the app's evaluations (the start-up one and "
                             "the Evaluation view's): a checkpoint's network sees B views as one batch (default 1)")
    parser.add_argument("--annotate", default=None, metavar="DATA",
                        help="a BOP dataset of captures (pvra-viz import-frames) for the Annotate view; the app "
                             "writes its drafts and scene_gt.json there")


def _prepare_dataset(app, path: str, methods: list[tuple[str, str]] | None = None, auto_evaluate: bool = False) -> None:
    """Open (for the demo: generate on first use) the dataset while the user looks at the kit, so
    the Dataset view opens at once, then load the methods against it. A bad dataset is reported
    here and again in the view."""
    try:
        dataset = app.dataset(path)
    except Exception as e:  # reported, never fatal: the other views work without a dataset
        print(f"pvra-viz: cannot open dataset {path}: {e}", file=sys.stderr, flush=True)
        dataset = None
    else:
        print(f"pvra-viz: dataset {dataset.root} ({dataset.layout}, {len(dataset)} samples)", flush=True)
    load_methods(app, methods or [], dataset, default_demo=path == "demo")
    if auto_evaluate:  # the first look: the Failures and Evaluation views open on real rows
        from pvra_viz.viewer.evaluation.auto_evaluate import start_auto_evaluation

        start_auto_evaluation(app, dataset)


def auto_evaluate_wanted(args: argparse.Namespace) -> bool:
    """Evaluate in the background at start unless --no-auto-evaluate or the user gave an evaluation."""
    return bool(args.auto_evaluate and not args.evaluation)


def method_options(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(kind, value) of every --checkpoint, --model and --predictions, in that order."""
    return ([("checkpoint", v) for v in args.checkpoint] + [("model", v) for v in args.model]
            + [("predictions", v) for v in args.predictions])


def load_methods(app, methods: list[tuple[str, str]], dataset, default_demo: bool) -> None:
    """Load the methods into the app. A bad one is printed and shown to each tab as a red
    notification; the others load. With none given on the demo dataset, the demo checkpoint."""
    from pvra_viz.viewer.prediction_methods import MethodLoadError

    registry = app.methods
    kit = dataset.kit if dataset is not None else app.kit
    if not methods and default_demo:
        path = _demo_checkpoint()
        if path is None:
            registry.default_note = "No method loaded (the demo checkpoint is not in this install yet)."
            return
        methods = [("predictions", "pvra")]  # the built-in name of the demo checkpoint
    for kind, value in methods:
        try:
            # Only the command line may name code to import (--model); the GUI never can.
            method = registry.load(kind, value, dataset=dataset, kit=kit, allow_plugins=kind == "model")
        except MethodLoadError as e:
            print(f"pvra-viz: cannot load method: {e}", file=sys.stderr, flush=True)
            registry.start_messages.append(("Cannot load method", str(e), True))
            registry.notify_all("Cannot load method", str(e), True)
            continue
        print(f"pvra-viz: method {method.name} from {value}", flush=True)


def _demo_checkpoint():
    """The demo checkpoint's path if this install has one."""
    try:
        from pvra_viz.predictors.pvra import demo_checkpoint_path
    except ImportError:
        return None
    path = demo_checkpoint_path()
    return path if path is not None and path.is_file() else None


def run(args: argparse.Namespace) -> int:
    """Start the server, print its URL and serve until Ctrl-C."""
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.kits.spec import KitError
    from pvra_viz.viewer.security import is_loopback
    from pvra_viz.viewer.app import PortBusyError, ViewerApp
    from pvra_viz.viewer.security import SeamChangedError

    try:
        kit = load_kit(args.kit)
    except KitError as e:
        print(f"pvra-viz: cannot load kit: {e}", file=sys.stderr)
        return 2
    try:
        from pvra_viz.predictors.pvra import use_device

        use_device(args.device)  # before any method loads: their networks are built there
    except ValueError as e:
        print(f"pvra-viz: {e}", file=sys.stderr)
        return 2
    if not is_loopback(args.host):
        print(f"pvra-viz: WARNING: listening on {args.host}: anyone who can reach this machine and has the URL "
              "with its token can open the app and read the files it can read (plain HTTP: keep it to a "
              "network you trust).", file=sys.stderr)
    try:
        app = ViewerApp(kit, host=args.host, port=args.port, data=args.data, annotations_root=args.annotations,
                        token=args.token, evaluations_root=args.evaluations,
                        evaluation_dir=args.evaluation,  # the Failures view opens it on first use
                        annotate_data=args.annotate, evaluation_batch=args.batch)
    except (PortBusyError, SeamChangedError, ValueError) as e:  # ValueError: a --token that cannot travel in a URL
        print(f"pvra-viz: {e}", file=sys.stderr)
        return 2
    print(f"pvra-viz: kit '{kit.name}' ({len(kit.parts)} parts, {kit.n_steps} steps)")
    threading.Thread(target=_prepare_dataset, args=(app, args.data or "demo", method_options(args),
                                                     auto_evaluate_wanted(args)), daemon=True).start()
    print(f"pvra-viz: open {app.open_url} in a browser (Ctrl-C to stop)", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
