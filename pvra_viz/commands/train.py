"""Train the PVRA network on a dataset (6DAPose or BOP layout) and write checkpoints.

Writes into --out: log.jsonl (one line per epoch: losses, validation SSA / Step Acc@0.15d /
SLA-AUC, times), last.pth.tar and best.pth.tar (best validation SLA-AUC, failures counted as
misses). On several GPUs (or CPU processes, gloo):
    torchrun --nproc_per_node G -m pvra_viz.cli train --data DIR ...
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pvra_viz.commands import positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="training dataset folder")
    parser.add_argument("--val", default=None, help="validation dataset folder (scored every epoch)")
    parser.add_argument("--kit", default=None, help="assembly spec (default: the dataset's own kit)")
    parser.add_argument("--annotations", default="annotations",
                        help="keypoint folder: <DIR>/<kit>/<part>/farthest_<K>.txt (default: ./annotations)")
    parser.add_argument("--preset", default="small", choices=["small", "paper"], help="network size (default small)")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--batch", type=int, default=8, help="views per batch and process")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/pvra", help="run folder (default runs/pvra)")
    again = parser.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from OUT/last.pth.tar")
    again.add_argument("--overwrite", action="store_true",
                       help="OUT holds a previous run: start afresh, removing its log.jsonl, last.pth.tar and "
                            "best.pth.tar (other files are kept); without it such a folder is refused")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N", help="train on N views of the dataset")
    parser.add_argument("--val-limit", type=int, default=100, metavar="N", help="validate on N views (default 100)")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop after the epoch that passes this time")
    parser.add_argument("--cnn-weights", default=None, metavar="FILE",
                        help="local state dict of pretrained RGB-stream weights (torchvision ResNet names)")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT",
                        help="start from this checkpoint's weights (same kit and network; heads it lacks, such as "
                             "the twist head, start fresh); the schedule and optimiser start anew")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per process (default: cores / processes)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a model config field, e.g. --set n_points=4096 (repeatable)")
    parser.add_argument("--corruption-rate", type=float, default=0.0, metavar="R",
                        help="share of each epoch's views read through a random corruption and severity "
                             "(pvra-viz robustness --list; default 0)")
    parser.add_argument("--corruptions", default=None, metavar="NAME,NAME", help="the corruptions drawn from (default all)")
    parser.add_argument("--workers", type=int, default=0, metavar="N",
                        help="loader processes drawing points and augmentation beside training (persistent; "
                             "pinned memory on CUDA); they also prepare missing views. The same weights with any N "
                             "on CPU (default 0: on the training thread)")
    parser.add_argument("--cache", default=None, metavar="DIR",
                        help="where the prepared views are kept and read memory-mapped (pvra-viz prepare; default "
                             "$PVRA_VIZ_CACHE/prepared or ~/.cache/pvra-viz/prepared); 'none' keeps them in memory")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                        help="bf16: the forward pass under bfloat16 autocast (the loss, gradients and checkpoints "
                             "stay float32; default fp32)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _overrides(items: list[str]) -> dict:
    import json

    from pvra_viz.models.config import ModelConfig

    fields = ModelConfig.__dataclass_fields__
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(fields)}")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        try:
            ModelConfig.from_dict({key: v})  # the field's type, said now rather than as a traceback mid-build
        except (TypeError, ValueError) as e:
            raise ValueError(f"--set {item!r}: {e}") from None
        out[key] = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
    return out


def _check_cnn_weights(path: str) -> None:
    """ValueError naming the file unless it is a state dict torch reads with weights_only=True."""
    import pickle

    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"--cnn-weights {path}: no such file") from None
    except pickle.UnpicklingError as e:
        raise ValueError(f"--cnn-weights {path}: not a torch file of plain tensors (read with weights_only=True; nothing in it "
                         f"was run): {str(e).splitlines()[0][:120]}") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as e:
        raise ValueError(f"--cnn-weights {path}: not a readable torch file: {str(e).splitlines()[0][:200]}") from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"--cnn-weights {path}: expected a state dict (names -> tensors), got {type(state).__name__}")


# What the trainer writes into --out (pvra_viz/training/trainer.py); a previous run is these files.
RUN_FILES = ("log.jsonl", "last.pth.tar", "best.pth.tar")


class RunFolderError(ValueError):
    """A --out the trainer must not write into as asked; the message says why and what to pass."""


def check_run_folder(out: Path, resume: bool, overwrite: bool) -> list[Path]:
    """The previous run's files that training into ``out`` would replace or append to (those
    ``--overwrite`` removes); RunFolderError if that was not asked for. Reads only."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out}: is a file, not a run folder")
    old = [out / name for name in RUN_FILES if (out / name).exists()]
    if resume:
        if old and not (out / "last.pth.tar").is_file():
            raise RunFolderError(f"{out}: --resume, but there is no last.pth.tar to resume from (the folder holds "
                                 f"{', '.join(p.name for p in old)}); nothing was changed")
        return []
    if old and not overwrite:
        raise RunFolderError(f"{out}: holds a previous run ({', '.join(p.name for p in old)}): pass --resume to "
                             f"continue it, --overwrite to replace it, or choose another --out; nothing was changed")
    return old


def _is_main_process() -> bool:
    import os

    return os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 touches the run folder


def run(args: argparse.Namespace) -> int:
    import os
    import shutil
    import tempfile

    from pvra_viz.datasets import DatasetError
    from pvra_viz.models.checkpoint import CheckpointError
    from pvra_viz.models.prepared import PreparedError
    from pvra_viz.models.targets import KeypointsMissingError
    from pvra_viz.training.trainer import TrainOptions, train

    out_dir = Path(args.out)
    try:
        old = check_run_folder(out_dir, args.resume, getattr(args, "overwrite", False))
    except RunFolderError as e:
        print(f"pvra-viz train: {e}", file=sys.stderr)
        return 2
    # --overwrite: the old run's files go aside (not deleted) until training has written its own,
    # so a run that fails at the start (a typo in --data) gives them back.
    aside = None
    if old and _is_main_process():
        aside = Path(tempfile.mkdtemp(prefix=".previous-run-", dir=out_dir))
        for p in old:
            os.rename(p, aside / p.name)

    def restore_or_drop() -> None:
        if aside is None:
            return
        if any((out_dir / name).exists() for name in RUN_FILES):  # the new run has begun: the old one is replaced
            shutil.rmtree(aside, ignore_errors=True)
            return
        for p in aside.iterdir():
            os.rename(p, out_dir / p.name)
        aside.rmdir()

    try:
        if args.cnn_weights:
            _check_cnn_weights(args.cnn_weights)
        opts = TrainOptions(data=args.data, val=args.val, kit=args.kit, annotations=args.annotations,
                            preset=args.preset, epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed,
                            out=args.out, resume=args.resume, device=args.device, limit=args.limit,
                            val_limit=args.val_limit, max_minutes=args.max_minutes, cnn_weights=args.cnn_weights,
                            init=args.init, threads=args.threads, overrides=_overrides(args.set), quiet=args.quiet,
                            corruption_rate=args.corruption_rate, workers=args.workers, cache=args.cache,
                            precision=args.precision,
                            corruptions=tuple(c.strip() for c in args.corruptions.split(",") if c.strip())
                            if args.corruptions else None)
        out = train(opts)
    except (DatasetError, KeypointsMissingError, CheckpointError, PreparedError, ValueError) as e:
        print(f"pvra-viz train: {e}", file=sys.stderr)
        return 2
    finally:
        restore_or_drop()
    print(f"checkpoints in {out}: best.pth.tar, last.pth.tar; log {out / 'log.jsonl'}")
    return 0
