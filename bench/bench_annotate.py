"""Benchmark of the annotation tools (issue 29): one JSON line per figure.

    .venv/bin/python bench/bench_annotate.py [--pairs N]

Figures (a benchmark, not a timed test):
- snap_ms: Snap of one part from a drop within 2 cm and 20 degrees of the truth (point selection
  near the model, two passes of refine-X's search and ICP), median ms, against refine-gt's
  refinement of the same part from the same drop on its ground-truth-labelled points (the
  CadRefiner as ``refine-gt`` calls it), timed by turns; ratio = snap / refine. Goal <= 1.5.
- gt_info_ms_per_image: ``image_info`` of every pose of one 640x480 image (the rendering, the
  visibility test, the masks), median over the images.
On a Nema17 dataset generated here (640x480, noise on, 2 views per step).
- propagate_s: :func:`pvra_viz.annotation.propagate.propagate` of each scene's first image's
  poses (the truth) to its other images through the camera poses, on a Nema17 BOP set whose parts
  stay put while the camera moves (640x480, noise, ``--frames`` views in all), against
  ``evaluate`` of ``refine-gt`` on the same frames (one process, as ``pvra-viz evaluate``);
  ratio = propagation / evaluation. Goal < 1. Also how many images it flagged.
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=24, help="(sample, part) pairs timed")
    parser.add_argument("--frames", type=int, default=100, help="frames of the propagation figure (4 scenes)")
    parser.add_argument("--only", default=None, help="comma-separated: snap, gt_info, propagate (default all)")
    args = parser.parse_args()
    only = set(args.only.split(",")) if args.only else {"snap", "gt_info", "propagate"}
    if "propagate" in only:
        bench_propagate(args.frames)
    if not only & {"snap", "gt_info"}:
        return 0
    from pvra_viz.annotation.snap import Snapper
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.gt_info import ModelCaster, image_info
    from pvra_viz.datasets.synth import SynthConfig, generate
    from pvra_viz.kits.spec import load_spec
    from tests.annotation.test_snap import _dropped
    from tests.datasets.conftest import write_nema17_spec

    with tempfile.TemporaryDirectory() as tmp:
        kit = load_spec(write_nema17_spec(Path(tmp)))
        generate(kit, Path(tmp) / "data", SynthConfig(width=640, height=480, views_per_step=2, seed=31, format="bop",
                                                      noise=True, distractors=1), progress=False)
        ds = open_dataset(Path(tmp) / "data")
        samples = [ds.sample(*k) for k in ds.keys()]
        pairs = [(s, p) for s in samples for p in s.T_cam_part if s.mask(p).sum() >= 400]
        snapper = Snapper()
        rng = np.random.default_rng(0)
        snap_ms, refine_ms = [], []
        for k in range(args.pairs if "snap" in only else 0):
            sample, part = pairs[k % len(pairs)]
            T = _dropped(sample.T_cam_part[part], kit.parts[part], rng)
            cloud = sample.point_cloud(n_points=None, normals=False)
            labelled = cloud.xyz[sample.labels.reshape(-1)[cloud.pixel] == kit.order.index(part) + 1]
            snapper.snap(sample, part, T)  # models built, caches warm
            t = time.perf_counter()
            snapper.refiner.refine(sample, part, labelled, T)
            refine_ms.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            snapper.snap(sample, part, T)
            snap_ms.append((time.perf_counter() - t) * 1e3)
        snap, refine = float(np.median(snap_ms or [np.nan])), float(np.median(refine_ms or [np.nan]))
        "snap" in only and emit("snap_ms", snap, "ms", reference=round(refine, 2), ratio=round(snap / refine, 3), pairs=args.pairs,
             note="reference: refine-gt's CadRefiner.refine of the same part from the same drop")
        casters = {name: ModelCaster.of_mesh(part.mesh) for name, part in kit.parts.items()}
        times = []
        for s in samples if "gt_info" in only else ():
            names = list(s.T_cam_part)
            t = time.perf_counter()
            image_info([casters[n] for n in names], [s.T_cam_part[n] for n in names], s.K, s.depth_m)
            times.append((time.perf_counter() - t) * 1e3)
        if times:
            emit("gt_info_ms_per_image", float(np.median(times)), "ms", images=len(samples), poses=len(names))
    return 0


def bench_propagate(frames: int) -> None:
    from pvra_viz.annotation.frames import Recording
    from pvra_viz.annotation.propagate import propagate
    from pvra_viz.annotation.snap import Snapper
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.synth import SynthConfig, generate
    from pvra_viz.kits.spec import load_spec
    from pvra_viz.metrics.evaluate import evaluate
    from tests.datasets.conftest import write_nema17_spec

    with tempfile.TemporaryDirectory() as tmp:
        kit = load_spec(write_nema17_spec(Path(tmp)))
        data = Path(tmp) / "moving"
        t = time.perf_counter()
        generate(kit, data, SynthConfig(width=640, height=480, views_per_step=max(2, frames // 4), seed=41, format="bop",
                                        noise=True, layout="step"), progress=False)
        generate_s = time.perf_counter() - t
        ds = open_dataset(data)
        t = time.perf_counter()
        evaluate(ds, ["refine-gt"])
        evaluate_s = time.perf_counter() - t
        rec = Recording(data, kit=ds.kit)
        snapper = Snapper()
        flagged = reached = 0
        reasons = []
        t = time.perf_counter()
        for step in rec.steps:
            images = rec.images[step]
            truth = ds.sample(step, 0).T_cam_part  # the first image as annotated
            done = propagate(rec, snapper, step, images[0], truth, images[1:])
            flagged += len(done.flagged)
            reasons += [f"step {step} image {p.image} {p.part}: {p.flagged}" for ps in done.flagged.values() for p in ps]
            reached += len(done.poses)
        propagate_s = time.perf_counter() - t
    emit("propagate_s", propagate_s, "s", reference=f"evaluate refine-gt {evaluate_s:.1f} s",
         ratio=round(propagate_s / evaluate_s, 3), goal="ratio < 1", frames=len(ds), images_reached=reached,
         images_flagged=flagged, why=reasons[:4], generate_s=round(generate_s, 1))


if __name__ == "__main__":
    sys.exit(main())
