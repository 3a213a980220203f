"""Benchmark of training at scale (issue 30): one JSON line per figure.

    .venv/bin/python bench/bench_training.py [--only prepare,epoch,evaluate,memory] [--work DIR]
                                             [--memory-views 1000,8620] [--memory-size 320x240]

Figures (the datasets are generated under --work once and reused by later runs):
- prepare_jobs2_speedup: ``pvra-viz prepare`` of 400 generated 640x480 views (``small``) into a
  fresh cache with ``--jobs 1`` against ``--jobs 2`` (wall time, the processes' start included).
  Goal: >= 1.6x on 2 cores.
- epoch_cached_ratio: ``pvra-viz train`` (``small``, batch 8, 2 epochs of 96 views, no
  validation): the time of an epoch over a prepared cache against the second epoch of the
  in-memory trainer (``--cache none``; its first epoch makes the views), and the same over the
  cache with ``--workers 2`` beside it. Goal: <= 1.1.
- evaluate_batch8_ratio: ``evaluate`` of the demo checkpoint (``pvra``) on 48 of those views with
  ``batch=8`` against ``batch=1`` (the best of two runs each). Goal: <= 1.0 on CPU.
- train_private_mb_<N>: the peak private memory (``RssAnon + RssShmem`` of every process of the
  run summed, sampled every 20 ms; a memory-mapped cache's file pages do not count) of the
  trainer's data path over one whole epoch of N generated views at the ``paper`` preset, read
  from a prepared cache by 2 persistent loader workers, with a training step of the ``paper``
  network (AdamW, one view a step) before and after the epoch; beside it the same without the
  epoch (``steps_only_mb``: the model, the optimiser and a step's activations). Its ratio between
  the largest and the smallest N: goal <= 1.1, and at most 2 GB above the steps alone. The trainer's epoch of 8,620
  paper views takes hours on CPU, so the epoch here draws every view as the trainer's loader does
  (the same TrainingViews, EpochSampler, collate and workers) and steps the network only at its
  ends. ``train_private_mb_memory_<N>``: the same data path with the views kept in memory, as the
  trainer did before, on the training thread (the smallest N only; its steps alone beside it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import ROOT, emit  # noqa: E402

PVRA = [sys.executable, "-m", "pvra_viz.cli"]
ANNOTATIONS = ROOT / "annotations"


def dataset(work: Path, name: str, views_per_step: int, size: tuple[int, int], seed: int) -> Path:
    """A generated demo dataset under ``work``, made once (the synth manifest says it is complete)."""
    out = work / name
    if not (out / ".pvra-viz-synth.json").is_file():
        subprocess.run([*PVRA, "synth", "--out", str(out), "--views-per-step", str(views_per_step), "--width",
                        str(size[0]), "--height", str(size[1]), "--noise", "--distractors", "2", "--seed", str(seed),
                        "--overwrite", "--quiet"], check=True)
    return out


def bench_prepare(work: Path) -> None:
    data = dataset(work, "prepare400", 100, (640, 480), 3100)
    times = {}
    for jobs in (1, 2):
        cache = Path(tempfile.mkdtemp(dir=work, prefix=f"cache-jobs{jobs}-"))
        t0 = time.perf_counter()
        subprocess.run([*PVRA, "prepare", str(data), "--annotations", str(ANNOTATIONS), "--jobs", str(jobs),
                        "--cache", str(cache), "--quiet"], check=True, stdout=subprocess.DEVNULL)
        times[jobs] = time.perf_counter() - t0
        size_mb = sum(p.stat().st_size for p in cache.rglob("*.view")) / 1e6
        shutil.rmtree(cache)
    emit("prepare_jobs1", times[1], "s", views=400, size="640x480", preset="small", cache_mb=round(size_mb, 1))
    emit("prepare_jobs2", times[2], "s", views=400)
    emit("prepare_jobs2_speedup", times[1] / times[2], "x", goal=">= 1.6", load_average_1min=round(os.getloadavg()[0], 2))


def _epochs(out: Path) -> list[float]:
    return [json.loads(line)["train_s"] for line in (out / "log.jsonl").read_text().splitlines()]


def bench_epoch(work: Path) -> None:
    data = dataset(work, "epoch96", 24, (640, 480), 3200)
    cache = Path(tempfile.mkdtemp(dir=work, prefix="cache-epoch-"))
    subprocess.run([*PVRA, "prepare", str(data), "--annotations", str(ANNOTATIONS), "--cache", str(cache), "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    runs = {}
    for name, extra in (("memory", ["--cache", "none"]), ("cached", ["--cache", str(cache)]),
                        ("cached_workers2", ["--cache", str(cache), "--workers", "2"])):
        out = Path(tempfile.mkdtemp(dir=work, prefix=f"run-{name}-"))
        subprocess.run([*PVRA, "train", "--data", str(data), "--annotations", str(ANNOTATIONS), "--epochs", "2",
                        "--batch", "8", "--seed", "0", "--out", str(out), "--overwrite", "--quiet", *extra],
                       check=True, stdout=subprocess.DEVNULL)
        runs[name] = _epochs(out)
        shutil.rmtree(out)
    shutil.rmtree(cache)
    ref = runs["memory"][1]
    emit("epoch_memory_second", ref, "s", views=96, first_epoch_s=runs["memory"][0])
    cached = min(runs["cached"])
    emit("epoch_cached", cached, "s", epochs_s=runs["cached"])
    emit("epoch_cached_ratio", cached / ref, "x", goal="<= 1.1", reference="epoch_memory_second")
    emit("epoch_cached_workers2_ratio", min(runs["cached_workers2"]) / ref, "x", epochs_s=runs["cached_workers2"],
         load_average_1min=round(os.getloadavg()[0], 2))


def bench_evaluate(work: Path) -> None:
    """`evaluate` of the demo checkpoint on 48 views, one at a time and 8 at once (pairs, alternating)."""
    import torch

    from pvra_viz.metrics.evaluate import evaluate

    torch.set_num_threads(os.cpu_count() or 1)
    data = dataset(work, "epoch96", 24, (640, 480), 3200)
    evaluate(data, ["pvra"], limit=8)  # warm-up: the checkpoint, the first decode
    times = {1: [], 8: []}
    for _ in range(2):
        for batch in (1, 8):
            t0 = time.perf_counter()
            r = evaluate(data, ["pvra"], limit=48, batch=batch)
            times[batch].append(time.perf_counter() - t0)
            assert len(r.scores) == 48
    one, eight = min(times[1]), min(times[8])
    emit("evaluate_batch1", one, "s", views=48, method="pvra", runs_s=[round(t, 2) for t in times[1]])
    emit("evaluate_batch8", eight, "s", views=48, runs_s=[round(t, 2) for t in times[8]])
    emit("evaluate_batch8_ratio", eight / one, "x", goal="<= 1.0", reference="evaluate_batch1",
         load_average_1min=round(os.getloadavg()[0], 2))


# -- memory: a child process per measurement, sampled from here ----------------------------------------

def _private_kb(pid: int) -> int:
    total = 0
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("RssAnon:", "RssShmem:")):
                    total += int(line.split()[1])
    except OSError:
        pass
    return total


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except OSError:
            pass
    return out


def _measure(cmd: list[str]) -> tuple[float, dict]:
    """(peak private MB of the process tree, the child's last JSON line)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    peak = [0]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], sum(_private_kb(p) for p in _tree(proc.pid)))
            time.sleep(0.02)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    out, _ = proc.communicate()
    done.set()
    t.join()
    if proc.returncode:
        raise RuntimeError(f"{cmd}: exit status {proc.returncode}")
    return peak[0] / 1024, json.loads(out.strip().splitlines()[-1])


def child(data: str, cache: str, mode: str) -> None:
    """The trainer's data path over every view (``mode`` "epoch"; "steps": without it), with a
    training step of the paper network at both ends."""
    import torch
    from torch.utils.data import DataLoader

    from pvra_viz.allocator import keep_freed_memory
    from pvra_viz.datasets import open_dataset
    from pvra_viz.models.config import ModelConfig
    from pvra_viz.models.data import EpochSampler, TrainingViews, collate
    from pvra_viz.models.loss import pvra_loss
    from pvra_viz.models.network import PvraNet
    from pvra_viz.models.prepared import prepare
    from pvra_viz.models.targets import load_kit_keypoints

    keep_freed_memory()
    torch.set_num_threads(os.cpu_count() or 1)
    torch.manual_seed(0)
    ds = open_dataset(data)
    cfg = ModelConfig.from_preset("paper", n_steps=ds.kit.n_steps)
    keypoints = load_kit_keypoints(ds.kit, ANNOTATIONS, cfg.k_keypoints)
    views = TrainingViews(ds, cfg, keypoints, augment=True, seed=0)
    if cache != "none":
        views.use_prepared(prepare(ds, cfg, keypoints, root=cache, progress=False))
    net = PvraNet(cfg)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4)
    sampler = EpochSampler(torch.utils.data.RandomSampler(views, generator=torch.Generator().manual_seed(0)))
    workers = 2 if cache != "none" else 0  # kept in memory, every worker would hold its own copy
    loader = DataLoader(views, batch_size=1, sampler=sampler, collate_fn=collate, num_workers=workers,
                        persistent_workers=workers > 0)

    def step(batch):
        out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
        loss = pvra_loss(out, batch, cfg.seg_role_weights, cfg.twist_loss_weight)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    it = iter(loader)
    batch = next(it)
    step(batch)
    n, t0 = 1, time.perf_counter()
    if mode == "epoch":
        for batch in it:  # the rest of the epoch: every view read, drawn, augmented and collated
            n += len(batch["step"])
    epoch_s = time.perf_counter() - t0
    step(batch)
    print(json.dumps({"views": n, "epoch_s": epoch_s}))


def bench_memory(work: Path, counts: list[int], size: tuple[int, int]) -> None:
    cache = work / f"cache-memory-{size[0]}x{size[1]}"  # kept: preparing 8,620 views is most of this figure
    peaks = {}
    for n in counts:
        per_step = -(-n // 4)
        data = dataset(work, f"memory{per_step * 4}-{size[0]}x{size[1]}", per_step, size, 3300)
        t0 = time.perf_counter()
        subprocess.run([*PVRA, "prepare", str(data), "--annotations", str(ANNOTATIONS), "--preset", "paper",
                        "--cache", str(cache), "--quiet"], check=True, stdout=subprocess.DEVNULL)
        prepare_s = time.perf_counter() - t0
        peak, info = _measure([sys.executable, __file__, "--child", str(data), str(cache), "epoch"])
        steps, _ = _measure([sys.executable, __file__, "--child", str(data), str(cache), "steps"])
        peaks[n] = peak
        emit(f"train_private_mb_{n}", peak, "MB", views=info["views"], steps_only_mb=round(steps),
             above_steps_mb=round(peak - steps), epoch_s=round(info["epoch_s"], 1), prepare_s=round(prepare_s, 1),
             size=f"{size[0]}x{size[1]}", preset="paper", workers=2)
        if n == min(counts):  # the views kept in memory, as before: no workers (each would hold a copy)
            peak_mem, info_mem = _measure([sys.executable, __file__, "--child", str(data), "none", "epoch"])
            steps_mem, _ = _measure([sys.executable, __file__, "--child", str(data), "none", "steps"])
            emit(f"train_private_mb_memory_{n}", peak_mem, "MB", views=info_mem["views"], steps_only_mb=round(steps_mem),
                 above_steps_mb=round(peak_mem - steps_mem), epoch_s=round(info_mem["epoch_s"], 1), workers=0)
    if len(peaks) > 1:
        emit("train_private_mb_ratio", peaks[max(counts)] / peaks[min(counts)], "x", goal="<= 1.1",
             views=f"{max(counts)} / {min(counts)}", load_average_1min=round(os.getloadavg()[0], 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="prepare,epoch,evaluate,memory")
    parser.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "pvra-bench-training"))
    parser.add_argument("--memory-views", default="1000,8620")
    parser.add_argument("--memory-size", default="320x240")
    parser.add_argument("--child", nargs=3, metavar=("DATA", "CACHE", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    only = set(args.only.split(","))
    if "prepare" in only:
        bench_prepare(work)
    if "epoch" in only:
        bench_epoch(work)
    if "evaluate" in only:
        bench_evaluate(work)
    if "memory" in only:
        w, h = (int(x) for x in args.memory_size.split("x"))
        bench_memory(work, [int(x) for x in args.memory_views.split(",")], (w, h))


if __name__ == "__main__":
    main()
