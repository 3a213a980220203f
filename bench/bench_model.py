"""Benchmark of the PVRA network (issue 9): one JSON line per figure.

    .venv/bin/python bench/bench_model.py [--repeats N] [--checkpoint FILE]

Figures, on the demo dataset's noisy 640x480 frames (6 per step), the demo checkpoint
(``small`` preset), torch threads = the machine's cores:
- pvra_infer_total: ``PvraPredictor.predict(sample)`` with every preprocessing step included (table
  plane, candidates, normals, image resize, sampling), the network and the voting; the sample is
  read beforehand. Median over samples of the median of --repeats runs. Goal: <= 100 ms.
- pvra_infer_preprocess / pvra_infer_network / pvra_infer_voting: the same split by stage.
- refine_pvra_total: ``refine-pvra`` per view, the network's prediction included (its own
  ``time_s`` plus the CAD refinement of both poses), with the refinement alone beside it
  (``refine_pvra_refinement``) and its ratio to the network's time. Goal: <= 120 ms in all.
- pvra_target_points_median: the target's point count among the N the network sees (ground-truth
  labels at the sampled pixels), median over the samples (how well plane removal concentrates the
  points on the parts).
- pvra_train_views_per_s: training throughput (forward, loss, backward, AdamW step) on batches of
  8 views of the same preset, the views' candidates cached as the trainer caches them; beside it
  the same for the full image (``image_scale=1.0``) through the same stem (``_full_image``) and
  folded 2x2 into conv1's channels (``_space_to_depth``, ``cnn_stem_input``), with their ratios.
The load average is printed with each figure: other work on the 2 cores shows there.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit  # noqa: E402


def main() -> None:
    import torch

    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.models.targets import KitKeypoints
    from pvra_viz.predictors.pvra import PvraPredictor, demo_checkpoint_path
    from pvra_viz.roles import ROLE_TARGET

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--checkpoint", default=str(demo_checkpoint_path()))
    parser.add_argument("--train-batches", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)

    dataset = open_dataset(demo_dataset_path())
    samples = [dataset.sample(s, i) for s, i in dataset.keys()]
    predictor = PvraPredictor(args.checkpoint)
    stages = {"total": [], "preprocess": [], "network": [], "voting": []}
    target_points = []
    for sample in samples:
        runs = []
        for _ in range(args.repeats + 1):
            pred = predictor.predict(sample)
            runs.append((pred.time_s, pred.info["preprocess_s"], pred.info["network_s"], pred.info["voting_s"]))
        runs = np.array(runs[1:]) * 1000.0  # the first run warms caches
        for key, col in zip(stages, np.median(runs, axis=0)):
            stages[key].append(col)
        gt_role = sample.roles().reshape(-1)[pred.pixel]
        target_points.append(int((gt_role == ROLE_TARGET).sum()))
    load = os.getloadavg()[0]
    for key, values in stages.items():
        extra = {"goal_ms": 100} if key == "total" else {}
        emit(f"pvra_infer_{key}", float(np.median(values)), "ms", samples=len(samples), load=round(load, 1), **extra)

    from pvra_viz.predictors.refine import RefinePredictor

    refiner = RefinePredictor(predictor, name="refine-pvra")
    for sample in samples:  # build each part's model sample once, as a long-running app would have
        refiner.refine_prediction(sample, predictor.predict(sample))
    refine_total, refine_only = [], []
    for sample in samples:
        runs = []
        for _ in range(args.repeats):
            given = predictor.predict(sample)
            refined = refiner.refine_prediction(sample, given)
            runs.append((refined.time_s, refined.info["refine"]["time_s"]))
        runs = np.array(runs) * 1000.0
        refine_total.append(float(np.median(runs[:, 0])))
        refine_only.append(float(np.median(runs[:, 1])))
    network_ms = float(np.median(stages["total"]))
    emit("refine_pvra_total", float(np.median(refine_total)), "ms", samples=len(samples), goal_ms=120,
         load=round(os.getloadavg()[0], 1))
    emit("refine_pvra_refinement", float(np.median(refine_only)), "ms", reference="pvra_infer_total",
         ratio=round(float(np.median(refine_only)) / network_ms, 3), load=round(os.getloadavg()[0], 1))
    emit("pvra_target_points_median", float(np.median(target_points)), "points", n_points=predictor.cfg.n_points,
         samples=len(samples))

    cfg = predictor.cfg
    keypoints = KitKeypoints.from_config(predictor.checkpoint.config["keypoints"])
    shipped = train_views_per_s(dataset, cfg, keypoints, args.train_batches)
    emit("pvra_train_views_per_s", shipped, "views/s", batch=8, preset=cfg.preset,
         image=f"{cfg.cnn_stem_input} at {cfg.image_scale}", load=round(os.getloadavg()[0], 1))
    # The RGB stream's other ways to see the full image (the twist needed full resolution, BENCHMARKS.md):
    # the image at full size through the same stem, and folded 2x2 into conv1's channels.
    for name, stem in (("full_image", "resize"), ("space_to_depth", "space_to_depth")):
        other = dataclasses.replace(cfg, image_scale=1.0, cnn_stem_input=stem)
        value = train_views_per_s(dataset, other, keypoints, args.train_batches)
        emit(f"pvra_train_views_per_s_{name}", value, "views/s", batch=8, preset=cfg.preset,
             image=f"{stem} at 1.0", reference="pvra_train_views_per_s", reference_value=round(shipped, 3),
             ratio=round(value / shipped, 3), load=round(os.getloadavg()[0], 1))


def train_views_per_s(dataset, cfg, keypoints, batches: int) -> float:
    """Training throughput of a fresh network of ``cfg``: forward, loss, backward and AdamW step on
    batches of 8 views, the views' candidates cached first as the trainer caches them."""
    import torch

    from pvra_viz.models.data import TrainingViews, collate
    from pvra_viz.models.loss import pvra_loss
    from pvra_viz.models.network import PvraNet

    views = TrainingViews(dataset, cfg, keypoints, augment=True, seed=0)
    for i in range(len(views)):
        views.view(i)  # cache, as the trainer does in its first epoch
    torch.manual_seed(0)
    net = PvraNet(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    times = []
    for b in range(batches + 1):
        t = time.perf_counter()
        batch = collate([views[int(i)] for i in rng.choice(len(views), 8, replace=False)])
        out = net(batch["xyz"], batch["features"], batch["uv"], batch["image"], batch["step"])
        loss = pvra_loss(out, batch, cfg.seg_role_weights)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if b:  # the first batch warms the allocator up
            times.append(time.perf_counter() - t)
    return 8 / float(np.median(times))

if __name__ == "__main__":
    main()
