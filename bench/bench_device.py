"""Issue 30's GPU figures in one call of the device tool: one JSON line per figure.

A device call is a short, costly thing (15 minutes of device time a session, the machine's start
included) on a machine that has torch, numpy, scipy, OpenCV, tqdm and matplotlib but neither
trimesh nor open3d nor viser, and that reaches nothing outside it. The network's path (prepare,
train, evaluate) needs trimesh alone of those (docs/models-and-training.md), so the views are made
here and travel with the wheel:

    echo /.device/ >> .git/info/exclude
    .venv/bin/python bench/bench_device.py --stage .device        # here: 40 unseen views + the trimesh wheel (42 MB)
    # then one call of the device tool (a few minutes of work; the limit leaves room for a rerun):
    #   run(command="bash bench/device_check.sh", carry=[".device"], timeout_s=480)
    .venv/bin/python bench/bench_device.py --data .device/views --devices cpu   # the same figures here, CPU only

Figures (each device in its own process, after a warm-up; ``--devices cpu,cuda`` by default where
torch sees a GPU, else ``cpu``; views not staged yet are staged first):
- evaluate_views_per_s_<device>: ``evaluate`` of the demo checkpoint on every staged view with
  ``batch=8``, the best of two runs (torch threads = the cores). ``evaluate_cuda_speedup``: cuda
  against cpu in the same run. Goal (issue 30): >= 10.
- evaluate_cuda_against_cpu: the largest difference of e_step between the two devices' poses
  (float tolerance: the network's sums run in another order on a GPU) and the passes that flip.
- train_views_per_s_<device>: ``pvra-viz train`` of a fresh ``small`` network on the staged
  views (batch 8; on cuda ``--precision bf16``, 4 loader workers, ``--iterations`` iterations; on
  cpu one epoch), from log.jsonl's last epoch. ``train_cuda_speedup``: their ratio.
- cuda_checkpoint_scores_on_cpu: the checkpoint trained on cuda with bf16, evaluated on CPU
  (8 views): the views whose roles it scored and the views that failed with an error (the issue:
  "a checkpoint trained this way loads and scores on CPU").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import ROOT, emit  # noqa: E402

PVRA = [sys.executable, "-m", "pvra_viz.cli"]
DEMO = ROOT / "pvra_viz" / "models" / "demo" / "pvra_demo_small.pth.tar"


def stage(out: Path) -> None:
    """Here: the views (10 a step, 640x480, seed 3000 as the unseen test set, noise, 2
    distractors) and the trimesh wheel the device image lacks."""
    import trimesh

    out.mkdir(parents=True, exist_ok=True)
    views = out / "views"
    if not (views / ".pvra-viz-synth.json").is_file():
        subprocess.run([*PVRA, "synth", "--out", str(views), "--views-per-step", "10", "--noise", "--distractors", "2",
                        "--seed", "3000", "--overwrite", "--quiet"], check=True)
    subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
                    "-d", str(out / "whl"), f"trimesh=={trimesh.__version__}"], check=True)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    emit("staged_mb", size / 2**20, "MB", folder=str(out), limit_mb=64 - 16)


def child_evaluate(data: str, device: str) -> None:
    """In its own process: the demo checkpoint evaluated on ``device``, warm-up first."""
    import torch

    from pvra_viz.metrics.evaluate import evaluate

    torch.set_num_threads(os.cpu_count() or 1)
    spec = f"demo={DEMO}"
    evaluate(data, [spec], limit=8, batch=8, device=device)  # the checkpoint, CUDA's start, the first decode
    runs, result = [], None
    for _ in range(2):
        t0 = time.perf_counter()
        result = evaluate(data, [spec], batch=8, device=device)
        runs.append(time.perf_counter() - t0)
    print(json.dumps({"seconds": runs, "views": len(result.scores),
                      "e_step": {s.sample_id: s.e_step for s in result.scores},
                      "passed": {s.sample_id: bool(s.passed) for s in result.scores},
                      "ssa": [s.ssa for s in result.scores if s.ssa is not None]}))


class Failed(RuntimeError):
    """A step failed: its command's last words, for the figure's error line."""


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise Failed(f"exit {r.returncode}: {(r.stderr or r.stdout)[-1500:]}")
    return r


def _evaluate_on(data: Path, device: str) -> dict:
    r = _run([sys.executable, __file__, "--child-evaluate", str(data), device])
    return json.loads(r.stdout.strip().splitlines()[-1])


def _train_on(data: Path, device: str, out: Path, iterations: int) -> dict:
    """``pvra-viz train`` of a fresh small network; its last epoch's line of log.jsonl."""
    from pvra_viz.datasets import open_dataset

    views = len(list(open_dataset(data).keys()))
    epochs = max(1, -(-iterations * 8 // views)) if device != "cpu" else 1
    extra = ["--precision", "bf16", "--workers", "4"] if device != "cpu" else []
    _run([*PVRA, "train", "--data", str(data), "--preset", "small", "--batch", "8", "--epochs", str(epochs), "--seed", "0",
          "--device", device, "--threads", str(os.cpu_count() or 1), "--cache", str(out / "cache"), "--out",
          str(out / f"run_{device}"), "--max-minutes", "4", "--quiet", "--overwrite", *extra])
    lines = (out / f"run_{device}" / "log.jsonl").read_text().splitlines()
    return json.loads(lines[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", metavar="DIR", help="make the folder the device call carries, and stop")
    parser.add_argument("--data", default=str(ROOT / ".device" / "views"), help="the staged views")
    parser.add_argument("--devices", default=None, help="default: cpu,cuda where torch sees a GPU, else cpu")
    parser.add_argument("--iterations", type=int, default=300, help="training iterations on a GPU")
    parser.add_argument("--out", default=os.environ.get("OUT", "/tmp/pvra-bench-device"))
    parser.add_argument("--child-evaluate", nargs=2, metavar=("DATA", "DEVICE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_evaluate:
        child_evaluate(*args.child_evaluate)
        return
    if args.stage:
        stage(Path(args.stage))
        return
    import torch

    devices = (args.devices or ("cpu,cuda" if torch.cuda.is_available() else "cpu")).split(",")
    data, out = Path(args.data), Path(args.out)
    if not (data / ".pvra-viz-synth.json").is_file():  # here (run_all.py): staged first; there it travels
        stage(data.parent)
    out.mkdir(parents=True, exist_ok=True)
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    emit("machine", os.cpu_count() or 1, "cores", torch=torch.__version__, gpu=gpu)
    evals, trains = {}, {}
    for device in devices:  # each step on its own: a failure is its figure's error line, the rest go on
        with attempt(f"evaluate_views_per_s_{device}"):
            e = evals[device] = _evaluate_on(data, device)
            emit(f"evaluate_views_per_s_{device}", e["views"] / min(e["seconds"]), "views/s", batch=8, views=e["views"],
                 runs_s=[round(t, 2) for t in e["seconds"]], ssa=round(sum(e["ssa"]) / max(len(e["ssa"]), 1), 4))
    if "cpu" in evals and "cuda" in evals:
        cpu, cuda = evals["cpu"], evals["cuda"]
        emit("evaluate_cuda_speedup", min(cpu["seconds"]) / min(cuda["seconds"]), "x", goal=">= 10", reference="cpu")
        both = [k for k in cpu["e_step"] if cpu["e_step"][k] is not None and cuda["e_step"].get(k) is not None]
        diff = max((abs(cpu["e_step"][k] - cuda["e_step"][k]) for k in both), default=float("nan"))
        emit("evaluate_cuda_against_cpu", diff, "d (largest e_step difference)", digits=5, views=len(both),
             passes_flipped=sum(cpu["passed"][k] != cuda["passed"].get(k) for k in cpu["passed"]))
    for device in devices:
        with attempt(f"train_views_per_s_{device}"):
            line = trains[device] = _train_on(data, device, out, args.iterations)
            emit(f"train_views_per_s_{device}", float(line["views_per_s"]), "views/s", epoch=line["epoch"],
                 iterations=line.get("it"), train_loss=line.get("train_loss"),
                 precision="bf16" if device != "cpu" else "fp32")
    if "cpu" in trains and "cuda" in trains:
        emit("train_cuda_speedup", float(trains["cuda"]["views_per_s"]) / float(trains["cpu"]["views_per_s"]), "x",
             reference="cpu")
    if "cuda" in trains:
        with attempt("cuda_checkpoint_scores_on_cpu"):
            folder = out / "eval_cuda_checkpoint_on_cpu"
            _run([*PVRA, "evaluate", str(data), "--pred", f"cuda_bf16={out / 'run_cuda' / 'last.pth.tar'}", "--device",
                  "cpu", "--limit", "8", "--out", str(folder), "--quiet"])
            import csv

            rows = list(csv.DictReader((folder / "samples.csv").open()))
            emit("cuda_checkpoint_scores_on_cpu", sum(r["ssa"] != "" for r in rows), "views scored", views=len(rows),
                 errors=sum("Error" in r["failure"] for r in rows))


@contextmanager
def attempt(name: str):
    """A figure's step: on a failure, one JSON line {"name", "error"} and the next step."""
    try:
        yield
    except Exception as e:  # noqa: BLE001  (a bench reports every failure and goes on)
        FAILURES.append(name)
        print(json.dumps({"name": name, "error": f"{type(e).__name__}: {e}"[-2000:]}), flush=True)


FAILURES: list[str] = []  # the steps that failed: the script's exit status is 1 when there is one

if __name__ == "__main__":
    main()
    sys.exit(1 if FAILURES else 0)
