"""Benchmark of the datasets package: one JSON line per figure.

    .venv/bin/python bench/bench_datasets.py [--repeats N]

Figures (goals from issue 3; a benchmark, not a timed test):
- load_backproject_640x480: read one 640x480 6DAPose sample (RGB, depth, labels, poses) and
  back-project it with normals and role labels; median ms, against open3d's own path on the same
  frame (o3d.io.read_image x2 + RGBDImage + PointCloud.create_from_rgbd_image, no normals).
  Goal: <= 15 ms and not slower than open3d (ratio <= 1).
- load_backproject_640x480_12288: the same, sampled to PVN3D's 12288 points (seeded).
- synth_frame_640x480: generate one frame in memory (layout, ray casting, shading, shadows,
  sensor noise, the demo dataset's settings); median ms. Goal: <= 30 ms on 2 cores.
- synth_frame_640x480_written: the same plus writing it (PNG, npy, JSON lines); median ms.
- index_8620: open (index) a 6DAPose dataset of 8,620 samples (the paper's size; JSON files only,
  no images); median s. Goal: < 1 s. Also for the BOP layout.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit, median_ms  # noqa: E402
from pvra_viz.datasets import open_dataset  # noqa: E402
from pvra_viz.datasets.bop import BopWriter  # noqa: E402
from pvra_viz.datasets.sixdapose import SixDAPoseWriter  # noqa: E402
from pvra_viz.datasets.synth import SceneSampler, SynthConfig, generate_into  # noqa: E402
from pvra_viz.kits.demo import demo_kit  # noqa: E402




def bench_load(tmp: Path, repeats: int) -> None:
    import open3d as o3d

    kit = demo_kit()
    cfg = SynthConfig(views_per_step=2, width=640, height=480, noise=True, distractors=2, seed=0)
    root = tmp / "load"
    generate_into(kit, root, cfg, progress=False)
    ds = open_dataset(root)
    step, index = 2, 1
    sample = ds.sample(step, index)

    def ours():
        return ds.sample_with_cloud(step, index)[1]

    def ours_sampled():
        return ds.sample_with_cloud(step, index, 12288, seed=0)[1]

    name = ds.name(step, index)
    rgb_path = str(root / f"stage_{step}" / "rgb" / f"{name}.png")
    depth_path = str(root / f"stage_{step}" / "depth" / f"{name}.png")
    K = sample.K
    intr = o3d.camera.PinholeCameraIntrinsic(sample.width, sample.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def open3d_path():
        color = o3d.io.read_image(rgb_path)
        depth = o3d.io.read_image(depth_path)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(color, depth, depth_scale=1000.0, depth_trunc=1e6,
                                                                  convert_rgb_to_intensity=False)
        return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr)

    n_ours = len(ours())
    n_o3d = len(open3d_path().points)
    # Interleave the two so load on a shared machine hits both alike.
    a, b = [], []
    for _ in range(3):
        a.append(median_ms(ours, max(repeats // 3, 3)))
        b.append(median_ms(open3d_path, max(repeats // 3, 3)))
    ours_ms, ref_ms = float(np.median(a)), float(np.median(b))
    emit("load_backproject_640x480", ours_ms, "ms", ref="open3d create_from_rgbd_image (no normals)", ref_value=round(ref_ms, 3),
         ratio=round(ours_ms / ref_ms, 3), goal="<= 15 ms, ratio <= 1", points=n_ours, ref_points=n_o3d,
         includes="RGB + depth + labels + JSON lines, xyz + rgb + normals + role + part + pixel")
    sampled_ms = median_ms(ours_sampled, repeats)
    emit("load_backproject_640x480_12288", sampled_ms, "ms", ref_value=round(ref_ms, 3),
         ratio=round(sampled_ms / ref_ms, 3), points=12288)


def bench_synth(tmp: Path, repeats: int) -> None:
    from pvra_viz.datasets.demo_data import DEMO_CONFIG

    kit = demo_kit()
    sampler = SceneSampler(kit, DEMO_CONFIG)
    counter = iter(range(10 ** 6))

    def frame():
        i = next(counter)
        sampler.view(1 + i % kit.n_steps, i)

    emit("synth_frame_640x480", median_ms(frame, repeats), "ms", goal="<= 30 ms on 2 cores",
         config="demo dataset's: noise, metal colours, random lighting, shadows, new layout per view, up to 2 distractors")
    from pvra_viz.datasets import files

    writer = SixDAPoseWriter(tmp / "write", kit, pointcloud_points=0)

    def frame_written():
        i = next(counter)
        writer.add(1 + i % kit.n_steps, sampler.view(1 + i % kit.n_steps, i))

    with files.staged_writes():  # as `synth` writes: into a folder moved into place when complete
        ms = median_ms(frame_written, repeats)
    emit("synth_frame_640x480_written", ms, "ms", includes="render + RGB/depth/mask PNG + seg npy writes")


def _fake_poses(n_per_step: int, kit, rng):
    K = SynthConfig().K()
    for step in range(1, kit.n_steps + 1):
        for _ in range(n_per_step):
            from scipy.spatial.transform import Rotation

            Tb = np.eye(4)
            Tb[:3, :3] = Rotation.random(random_state=rng).as_matrix()
            Tb[:3, 3] = rng.uniform(-0.5, 0.5, 3)
            Tc = Tb.copy()
            parts = {}
            for name in kit.order:
                T = np.eye(4)
                T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
                T[:3, 3] = rng.uniform(-0.1, 0.1, 3)
                parts[name] = T
            yield step, K, Tb, Tc, parts


def bench_index(tmp: Path, repeats: int, n_total: int = 8620) -> None:
    kit = demo_kit()
    per_step = n_total // kit.n_steps
    rng = np.random.default_rng(0)
    root6 = tmp / "index6d"
    w = SixDAPoseWriter(root6, kit, pointcloud_points=0)
    rootb = tmp / "indexbop"
    wb = BopWriter(rootb, kit)
    for step, K, Tb, Tc, parts in _fake_poses(per_step, kit, rng):
        w.add_poses(step, K, None, Tb, Tc, parts)
        wb.add_poses(step, K, Tc, parts)
    w.close()
    wb.close()
    n = len(open_dataset(root6))
    t6 = median_ms(lambda: open_dataset(root6), max(repeats // 4, 3), warmup=1) / 1000.0
    emit("index_8620_6dapose", t6, "s", goal="< 1 s", samples=n)
    nb = len(open_dataset(rootb))
    tb = median_ms(lambda: open_dataset(rootb), max(repeats // 4, 3), warmup=1) / 1000.0
    emit("index_8620_bop", tb, "s", goal="< 1 s", samples=nb)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="pvra-bench-datasets-"))
    try:
        bench_load(tmp, args.repeats)
        bench_synth(tmp, args.repeats)
        bench_index(tmp, args.repeats)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
