"""Benchmark of the corruptions and the robustness sweep: one JSON line per figure.

    .venv/bin/python bench/bench_robustness.py [--repeats N] [--only load,sweep]

Figures (goals from issue 28; a benchmark, not a timed test):
- corrupt_load_<name>: read one 640x480 sample of the demo dataset through the corruption at
  severity 3 (``CorruptedDataset.sample_with_cloud`` at PVN3D's 12,288 points, as a method reads
  it), median ms, against the clean read of the same sample just before it (in pairs); ratio =
  the median over rounds of corrupted / clean. Goal: a corruption adds at most 25 % (ratio <= 1.25).
- sweep_overhead: ``robustness.sweep`` over the clean cell and 2 corruptions x 2 severities of
  12 demo samples with ``icp-gt``, against the sum of the plain evaluations of the same cells on
  the same corrupted datasets, each as ``pvra-viz evaluate`` makes it (scores and report folder);
  ratio = sweep / sum. Goal <= 1.1.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit  # noqa: E402
from pvra_viz.datasets import open_dataset  # noqa: E402
from pvra_viz.datasets.corrupted import CorruptedDataset  # noqa: E402
from pvra_viz.datasets.corruptions import CORRUPTIONS  # noqa: E402
from pvra_viz.datasets.demo_data import demo_dataset_path  # noqa: E402

POINTS = 12288


def bench_load(repeats: int) -> None:
    """Each corruption against the clean read, timed in pairs (the clean read of a sample, then its
    corrupted read), so that a machine whose speed drifts (a shared host) moves both alike; the
    figure is the median over rounds of the round's corrupted time over its clean time."""
    ds = open_dataset(demo_dataset_path(progress=False))
    keys = list(ds.keys())[:6]

    def read(d, k) -> float:
        t = time.perf_counter()
        d.sample_with_cloud(*k, n_points=POINTS)
        return time.perf_counter() - t

    for k in keys:
        read(ds, k)
    for name in CORRUPTIONS:
        cd = CorruptedDataset(ds, name, 3)
        for k in keys:
            read(cd, k)
        ratios, clean_ms, corrupted_ms = [], [], []
        for _ in range(repeats):
            pairs = [(read(ds, k), read(cd, k)) for k in keys]
            c, t = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
            ratios.append(t / c)
            clean_ms.append(1000.0 * c / len(keys))
            corrupted_ms.append(1000.0 * t / len(keys))
        emit(f"corrupt_load_{name}", float(np.median(corrupted_ms)), "ms",
             reference=f"clean {np.median(clean_ms):.1f} ms (in pairs)", ratio=round(float(np.median(ratios)), 3),
             goal="ratio <= 1.25")


def bench_sweep() -> None:
    from pvra_viz.metrics.evaluate import evaluate
    from pvra_viz.metrics.report import write_report
    from pvra_viz.metrics.robustness import sweep
    from pvra_viz.predictors.methods import resolve_methods

    ds = open_dataset(demo_dataset_path(progress=False))
    methods = resolve_methods(["icp-gt"], ds)
    cells = [(None, 0), ("depth_noise", 2), ("depth_noise", 5), ("occlusion", 2), ("occlusion", 5)]
    with tempfile.TemporaryDirectory() as tmp:
        # The reference: each cell as `pvra-viz evaluate` makes it (scores and its report folder).
        t0 = time.perf_counter()
        for name, severity in cells:
            read = ds if name is None else CorruptedDataset(ds, name, severity)
            write_report(evaluate(read, methods, limit=12), Path(tmp) / f"plain-{name}-{severity}")
        plain = time.perf_counter() - t0
        t0 = time.perf_counter()
        sweep(ds, methods, Path(tmp) / "rob", ["depth_noise", "occlusion"], [2, 5], limit=12)
        swept = time.perf_counter() - t0
    emit("sweep_overhead", swept, "s", reference=f"plain evaluations {plain:.1f} s", ratio=round(swept / plain, 3),
         goal="ratio <= 1.1", note="5 cells x 12 samples, icp-gt; beyond the cells' reports the sweep writes its summary")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--only", default=None, help="comma-separated: load, sweep (default both)")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else {"load", "sweep"}
    np.random.seed(0)
    if "load" in only:
        bench_load(args.repeats)
    if "sweep" in only:
        bench_sweep()
    return 0


if __name__ == "__main__":
    sys.exit(main())
