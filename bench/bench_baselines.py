"""Benchmark of the CAD-ICP-PCA baseline (issue 11): one JSON line per figure.

    .venv/bin/python bench/bench_baselines.py [--repeats N]

Figures (goal from issue 11: at most 150 ms per sample on 2 cores with 2,000-point model samples):
- icp_pca_per_sample: ``IcpPcaPredictor("gt").predict(sample)`` on the demo dataset's noisy
  640x480 frames (6 per step, all 4 steps): ground-truth masks back-projected, target and base
  each registered (PCA hypotheses, ranking ICP, coarse-to-fine refinement, scoring) and the
  assembled pose derived; the samples are read beforehand. Median over samples of the median of
  ``--repeats`` runs per sample, model caches warm; also the 90th percentile over samples and the
  process CPU time (all threads), which moves less than wall time when other work shares the cores.
- icp_pca_per_part: the same split by part (registration of one part, median over all parts).
- icp_pca_model_sample: the one-time cost of a part's model sample (2,000 surface points with
  normals, PCA, hypotheses, KD-tree), median over the 5 demo parts.
The machine's load average is printed with each figure: other work on the 2 cores shows there.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit  # noqa: E402
from pvra_viz.datasets import open_dataset  # noqa: E402
from pvra_viz.datasets.demo_data import demo_dataset_path  # noqa: E402
from pvra_viz.predictors.icp_pca import IcpPcaPredictor, build_model_sample  # noqa: E402
from pvra_viz.predictors.icp_types import IcpSettings  # noqa: E402

GOAL_MS = 150.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    ds = open_dataset(demo_dataset_path(progress=False))
    samples = [ds.sample(*key) for key in ds.keys()]
    settings = IcpSettings()
    assert settings.model_points == 2000
    predictor = IcpPcaPredictor("gt", settings)
    for s in samples[:: max(1, len(samples) // 4)]:  # warm: every part's model sample built once
        predictor.predict(s)

    per_sample, per_sample_cpu, per_part, failures = [], [], [], 0
    for s in samples:
        times, cpu = [], []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            pred = predictor.predict(s)
            times.append((time.perf_counter() - t) * 1000.0)
            cpu.append((time.process_time() - c) * 1000.0)
        per_sample.append(float(np.median(times)))
        per_sample_cpu.append(float(np.median(cpu)))
        failures += pred.failure is not None
        per_part += [pred.info[role]["total_s"] * 1000.0 for role in ("target", "base")
                     if "total_s" in pred.info.get(role, {})]
    load = round(os.getloadavg()[0], 2)
    size = f"{samples[0].width}x{samples[0].height}"
    emit("icp_pca_per_sample", float(np.median(per_sample)), "ms", goal_ms=GOAL_MS, samples=len(samples),
         p90_ms=round(float(np.percentile(per_sample, 90)), 1), frames=size, model_points=settings.model_points,
         masks="gt", failures=failures, cpu_ms=round(float(np.median(per_sample_cpu)), 1), load_avg=load)
    emit("icp_pca_per_part", float(np.median(per_part)), "ms", parts=len(per_part), load_avg=load)

    build = []
    for part in ds.kit.parts.values():
        t = time.perf_counter()
        build_model_sample(part, settings)
        build.append((time.perf_counter() - t) * 1000.0)
    emit("icp_pca_model_sample", float(np.median(build)), "ms", parts=len(build), model_points=settings.model_points,
         what="one-time per part, cached", load_avg=round(os.getloadavg()[0], 2))


if __name__ == "__main__":
    main()
