"""The trainer: one device, or several processes under torchrun (DistributedDataParallel).

``torchrun --nproc_per_node G -m pvra_viz.cli train ...`` starts G processes; each sees its shard
of every epoch (DistributedSampler), gradients are averaged by DDP (NCCL on GPUs, gloo on CPU),
and rank 0 alone validates, logs and writes checkpoints. The same command without torchrun runs
in one process on one device. On CPU, with a seed, two runs give the same weights.

Each epoch: a progress bar with the loss; validation on the ``--val`` views through the same
inference path as ``pvra-viz predict`` (voting and fit included), scored by ``pvra_viz.metrics``
(SSA, Step Acc@0.15d, SLA-AUC; :mod:`~pvra_viz.training.validation`); a line in ``log.jsonl``;
``last.pth.tar`` and, when the validation SLA-AUC (failures counted as misses) improves,
``best.pth.tar``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class TrainOptions:
    data: str
    out: str = "runs/pvra"
    val: str | None = None
    kit: str | None = None
    annotations: str = "annotations"
    preset: str = "small"
    epochs: int = 20
    batch: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    device: str = "cpu"
    resume: bool = False
    limit: int | None = None          # train on this many views (spread over the dataset)
    val_limit: int | None = 100
    max_minutes: float | None = None  # stop after the epoch that passes this wall time
    cnn_weights: str | None = None    # a local state dict of pretrained RGB-stream weights
    init: str | None = None           # a checkpoint whose weights the network starts from (fine-tuning)
    threads: int | None = None        # torch threads per process (default: cores / processes)
    overrides: dict = field(default_factory=dict)  # ModelConfig fields
    corruption_rate: float = 0.0      # share of each epoch's views read through a random corruption and severity
    corruptions: tuple[str, ...] | None = None  # the corruptions drawn from (default all)
    workers: int = 0                  # DataLoader worker processes drawing points and augmentation
    cache: str | None = None          # prepared views' root (default ~/.cache/pvra-viz/prepared); "none": in memory
    precision: str = "fp32"           # "bf16": the forward pass under bfloat16 autocast (weights stay float32)
    quiet: bool = False


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("pvra-viz")
    except Exception:  # not installed as a distribution (a plain checkout on sys.path)
        return "unknown"


def load_cnn_weights(net, path: str) -> tuple[int, int]:
    """Load a local state dict (e.g. torchvision's resnet34 weights) into the RGB stream; keys
    that match by name and shape load, the rest are reported. Returns (loaded, in the file)."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    own = net.rgb.state_dict()
    usable = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not usable:
        raise ValueError(f"{path}: no tensor of this file fits the RGB stream (expected torchvision ResNet names "
                         f"such as conv1.weight, layer1.0.conv1.weight)")
    net.rgb.load_state_dict(usable, strict=False)
    return len(usable), len(state)


def load_init_weights(net, path: str, kit) -> list[str]:
    """Load the weights of checkpoint ``path`` into ``net``; returns the names of the network's
    tensors the file lacks (a head added since, such as the twist head: they keep their fresh
    initialisation). CheckpointError naming the file for another kit, tensors the network does
    not have, or shapes that differ."""
    from pvra_viz.models.checkpoint import CheckpointError, check_kit, load_checkpoint
    from pvra_viz.models.network import fold_stem_weights

    ck = load_checkpoint(path, map_location="cpu")
    check_kit(ck.config, kit, str(path))
    own = net.state_dict()
    stem = "rgb.conv1.weight"
    if (stem in own and stem in ck.model_state and own[stem].shape[1] == 12 and ck.model_state[stem].shape[1] == 3
            and own[stem].shape[0] == ck.model_state[stem].shape[0]):
        # A resized-image checkpoint into a space-to-depth network: the same features to start from.
        ck.model_state[stem] = fold_stem_weights(ck.model_state[stem])
    unexpected = sorted(set(ck.model_state) - set(own))
    shapes = [k for k in set(own) & set(ck.model_state) if tuple(own[k].shape) != tuple(ck.model_state[k].shape)]
    if unexpected or shapes:
        raise CheckpointError(f"--init {path}: its weights are not this network's (another preset or --set?): "
                              f"{len(unexpected)} tensors the network lacks ({', '.join(unexpected[:6])}), "
                              f"{len(shapes)} of other shapes ({', '.join(sorted(shapes)[:6])})")
    net.load_state_dict(ck.model_state, strict=False)
    return sorted(set(own) - set(ck.model_state))


def plan_epochs(done: int, planned: int, left_s: float, last_epoch_s: float) -> int:
    """The epochs a run under --max-minutes ends with, after ``done`` of them: as many more as the
    last one's time fits in ``left_s``, never more than ``planned`` (the plan so far). Never more:
    the cosine decay was re-planned to end with the plan, and a longer plan would raise the
    learning rate again (a first epoch that also fills the cache is slower than the next ones)."""
    return min(planned, done + max(0, int(left_s // max(last_epoch_s, 1e-9))))


def _check_resumable(ck, kit, cfg) -> None:
    """--resume continues the run in OUT: with its kit and its network, or not at all (the tensors'
    shapes may match across kits or settings, and the run would go on silently as another)."""
    had_kit = ck.config.get("kit", {})
    if had_kit.get("name") != kit.name or list(had_kit.get("order", [])) != list(kit.order):
        raise ValueError(f"--resume: {ck.path} trained kit {had_kit.get('name')!r} (parts {had_kit.get('order')}), "
                         f"not {kit.name!r} (parts {list(kit.order)}); resume with its kit or start a new --out")
    had, now = ck.config.get("model", {}), cfg.to_dict()
    changed = sorted(k for k in set(had) | set(now) if had.get(k) != now.get(k))
    if changed:
        shown = ", ".join(f"{k}: {had.get(k)!r} -> {now.get(k)!r}" for k in changed[:4])
        raise ValueError(f"--resume: {ck.path} was trained with other model settings ({shown}); pass its "
                         "--preset and --set, or start a new --out")


def data_summary(dataset) -> dict:
    return {"path": str(dataset.root), "layout": dataset.layout, "kit": dataset.kit.name,
            "samples": {str(s): dataset.count(s) for s in dataset.steps}}


def train(opts: TrainOptions) -> Path:
    """Train PVRA as ``opts`` says; returns the run folder."""
    import torch
    import torch.distributed as dist
    from torch.utils.data import DataLoader
    from torch.utils.data.distributed import DistributedSampler

    from pvra_viz.datasets import open_dataset
    from pvra_viz.models.checkpoint import load_checkpoint, load_state_checked, save_checkpoint
    from pvra_viz.models.config import ModelConfig
    from pvra_viz.models.data import EpochSampler, TrainingViews, collate
    from pvra_viz.models.loss import pvra_loss
    from pvra_viz.models.network import PvraNet, count_parameters
    from pvra_viz.models.targets import load_kit_keypoints
    from pvra_viz.training.validation import epoch_predictor, headline, validate

    rank, world, local_rank = _distributed()
    is_main = rank == 0
    device = torch.device(opts.device if opts.device != "cuda" else f"cuda:{local_rank}")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.set_num_threads(opts.threads or max(1, (os.cpu_count() or 1) // world))
    torch.manual_seed(opts.seed)

    out = Path(opts.out)
    dataset = open_dataset(opts.data, kit=opts.kit)
    kit = dataset.kit
    cfg = ModelConfig.from_preset(opts.preset, n_steps=kit.n_steps, **opts.overrides)
    keypoints = load_kit_keypoints(kit, opts.annotations, cfg.k_keypoints)
    views = TrainingViews(dataset, cfg, keypoints, augment=True, seed=opts.seed, limit=opts.limit,
                          corruption_rate=opts.corruption_rate, corruptions=opts.corruptions)
    if opts.precision not in ("fp32", "bf16"):
        raise ValueError(f"--precision {opts.precision!r}: expected fp32 or bf16")
    if opts.workers < 0:
        raise ValueError(f"--workers {opts.workers}: expected 0 or more")
    if opts.cache != "none":
        # Every process asks for the views it trains on; the first to take the lock prepares what is
        # missing (on --workers processes), the others wait and then find it done.
        from pvra_viz.models.prepared import prepare

        prepared = prepare(dataset, cfg, keypoints, root=opts.cache, indices=views.positions,
                           jobs=max(1, opts.workers), progress=is_main and not opts.quiet, data=opts.data, kit=opts.kit)
        views.use_prepared(prepared)
        if is_main and views.skipped:
            print(f"skipping {len(views.skipped)} sample(s) that could not be read: " + "; ".join(views.skipped[:5]),
                  file=sys.stderr)
    val = open_dataset(opts.val, kit=kit) if opts.val else None

    net = PvraNet(cfg).to(device)
    if opts.cnn_weights:
        n, total = load_cnn_weights(net, opts.cnn_weights)
        if is_main:
            print(f"RGB stream: loaded {n} of {total} tensors from {opts.cnn_weights}")
    if opts.init:
        if opts.resume:
            raise ValueError("--init and --resume: choose one (--resume continues OUT's own run)")
        fresh = load_init_weights(net, opts.init, kit)
        if is_main:
            heads = sorted({k.split(".")[0] for k in fresh})
            print(f"started from {opts.init}" + (f"; fresh: {', '.join(heads)} ({len(fresh)} tensors)" if fresh else ""))
    optimizer = torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    iters_per_epoch = math.ceil(len(views) / world / opts.batch)
    total_iters = max(1, opts.epochs * iters_per_epoch)
    start_epoch, it, best = 0, 0, -1.0
    if opts.resume and (out / "last.pth.tar").is_file():
        ck = load_checkpoint(out / "last.pth.tar", map_location=str(device))
        _check_resumable(ck, kit, cfg)
        load_state_checked(net, ck.model_state, str(ck.path))
        if ck.optimizer_state:
            optimizer.load_state_dict(ck.optimizer_state)
        start_epoch, it, best = ck.epoch + 1, ck.it, ck.best_prec
        if is_main:
            print(f"resuming {ck.path} after epoch {ck.epoch} (iteration {it})")

    def lr_at(i: int) -> float:  # linear warm-up, then cosine to 1 % of the base rate
        warm = min(200, total_iters // 10)  # total_iters is read at call time (re-planned below)
        if i < warm:
            return opts.lr * (i + 1) / warm
        p = (i - warm) / max(1, total_iters - warm)
        return opts.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))

    model = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[local_rank] if device.type == "cuda" else None)
    # The order's generator is the sampler's alone: the loader draws a seed for its workers from its own
    # generator once per epoch without workers and once in all with persistent ones, and a shared
    # generator would make the order depend on --workers.
    order = torch.Generator().manual_seed(opts.seed)
    base = DistributedSampler(views, num_replicas=world, rank=rank, shuffle=True, seed=opts.seed) if world > 1 \
        else torch.utils.data.RandomSampler(views, generator=order)
    if world == 1:
        for _ in range(start_epoch):  # a resumed run: the orders of the epochs before it drawn again
            for _ in base:
                pass
    sampler = EpochSampler(base)  # each index carries its epoch to the workers: the same draws with any --workers
    loader = DataLoader(views, batch_size=opts.batch, sampler=sampler, collate_fn=collate, num_workers=opts.workers,
                        persistent_workers=opts.workers > 0, pin_memory=device.type == "cuda",
                        generator=torch.Generator().manual_seed(opts.seed + 1), drop_last=False)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.precision == "bf16")

    config = {"model": cfg.to_dict(), "kit": {"name": kit.name, "order": list(kit.order)},
              "keypoints": keypoints.to_config(), "offset_normalisation": cfg.offset_normalisation,
              "training": {**{k: v for k, v in asdict(opts).items() if k not in ("quiet",)},
                           "data_summary": data_summary(dataset), "world_size": world,
                           "parameters": count_parameters(net)},
              "pvra_viz_version": _version()}
    val_keys = None
    if val is not None:
        keys = list(val.keys())
        if opts.val_limit and len(keys) > opts.val_limit:
            keys = [keys[i] for i in np.linspace(0, len(keys) - 1, opts.val_limit).round().astype(int)]
        val_keys = keys
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        print(f"training {cfg.preset} ({count_parameters(net):,} parameters) on {len(views)} views of {dataset.root}, "
              f"{opts.epochs} epochs x {iters_per_epoch} iterations, batch {opts.batch} x {world} process(es), {device}")

    t_start = time.time()
    log_path = out / "log.jsonl"
    planned = opts.epochs  # --max-minutes can only shorten this
    for epoch in range(start_epoch, opts.epochs):
        views.set_epoch(epoch)
        sampler.set_epoch(epoch)
        model.train()
        sums = {"loss": 0.0, "seg": 0.0, "kpof": 0.0, "akpof": 0.0, **({"twist": 0.0} if cfg.twist_code else {})}
        n_batches = 0
        t_epoch = time.time()
        bar = None
        if is_main and not opts.quiet:
            from tqdm import tqdm

            bar = tqdm(total=iters_per_epoch, desc=f"epoch {epoch + 1}/{opts.epochs}", file=sys.stderr, leave=False)
        for batch in loader:
            if world > 1:  # every process skips together, or DDP's gradient all-reduce pairs up wrongly
                have = torch.tensor([0 if batch is None else 1], device=device)
                dist.all_reduce(have, op=dist.ReduceOp.MIN)
                if int(have.item()) == 0:
                    continue
            elif batch is None:  # every view of the batch could not be read
                continue
            for g in optimizer.param_groups:
                g["lr"] = lr_at(it)
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            with autocast:
                outputs = model(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
            # The loss in float32 whatever the forward pass ran in (its sums and logs need the range).
            outputs = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in outputs.items()}
            losses = pvra_loss(outputs, batch, cfg.seg_role_weights, cfg.twist_loss_weight)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimizer.step()
            it += 1
            n_batches += 1
            for k in sums:
                sums[k] += float(losses[k].detach())
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{sums['loss'] / n_batches:.4f}", seg=f"{sums['seg'] / n_batches:.4f}")
        if bar is not None:
            bar.close()
        train_s = time.time() - t_epoch
        if is_main:  # the log, the validation and the checkpoints
            record = {"epoch": epoch + 1, "it": it, "lr": lr_at(it), "train_s": round(train_s, 1),
                      "views_per_s": round(n_batches * opts.batch / max(train_s, 1e-9), 2),
                      **{f"train_{k}": v / max(n_batches, 1) for k, v in sums.items()}}
            ck_state = {"epoch": epoch, "it": it, "model_state": net.state_dict(),
                        "optimizer_state": optimizer.state_dict(), "config": config}
            prec = None
            if val_keys:
                t_val = time.time()
                net.eval()
                predictor = epoch_predictor(net, config, epoch, it, best, str(device))
                h = headline(validate(predictor, val, val_keys))
                record.update({f"val_{k}": v for k, v in h.items()}, val_s=round(time.time() - t_val, 1))
                prec = h["sla_auc"] if h["sla_auc"] is not None else 0.0
            if prec is not None and prec > best:
                best = prec
                save_checkpoint(out / "best.pth.tar", best_prec=best, **ck_state)
            save_checkpoint(out / "last.pth.tar", best_prec=max(best, 0.0), **ck_state)
            with open(log_path, "a") as f:
                f.write(json.dumps(record) + "\n")
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()), flush=True)
        if opts.max_minutes is not None:
            # Fit the schedule to the time budget: as many epochs as the last one's time allows,
            # and the cosine decay re-planned to end with them (so a cut run still anneals). Rank 0
            # plans and every process takes its plan: the same learning rates, the same last epoch.
            left_s = opts.max_minutes * 60 - (time.time() - t_start)
            plan = [plan_epochs(epoch + 1, planned, left_s, time.time() - t_epoch)]
            if world > 1:
                dist.broadcast_object_list(plan, src=0)
            planned = plan[0]
            total_iters = max(it, planned * iters_per_epoch)
            if epoch + 1 >= planned:
                if planned < opts.epochs and is_main:
                    print(f"stopping after epoch {epoch + 1}: --max-minutes {opts.max_minutes} reached")
                break
    if val_keys is None and is_main and best <= 0 and (out / "last.pth.tar").is_file():
        # Without validation (now, and none that chose a best before a --resume) the last
        # checkpoint is the one to use: a resumed run's best is its new last, not the old one.
        from pvra_viz.io import atomic_write_bytes

        atomic_write_bytes(out / "best.pth.tar", (out / "last.pth.tar").read_bytes())
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return out
