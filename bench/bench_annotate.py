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
    args = parser.parse_args()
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
        for k in range(args.pairs):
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
        snap, refine = float(np.median(snap_ms)), float(np.median(refine_ms))
        emit("snap_ms", snap, "ms", reference=round(refine, 2), ratio=round(snap / refine, 3), pairs=args.pairs,
             note="reference: refine-gt's CadRefiner.refine of the same part from the same drop")
        casters = {name: ModelCaster.of_mesh(part.mesh) for name, part in kit.parts.items()}
        times = []
        for s in samples:
            names = list(s.T_cam_part)
            t = time.perf_counter()
            image_info([casters[n] for n in names], [s.T_cam_part[n] for n in names], s.K, s.depth_m)
            times.append((time.perf_counter() - t) * 1e3)
        emit("gt_info_ms_per_image", float(np.median(times)), "ms", images=len(samples), poses=len(names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
