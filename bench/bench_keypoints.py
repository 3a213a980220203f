"""Keypoint benchmarks: one JSON line per figure (name, value, unit, and a reference where one fits).

    .venv/bin/python bench/bench_keypoints.py [--repeats 50]

Figures (goal from issue 4: FPS of K = 8 on 30k points in at most 5 ms):
- fps_k8_30k: pvra_viz FPS, K = 8 on 30,000 surface samples of the real Nema17 housing (the demo
  housing when ../shared is missing); median ms. References on the same points: the textbook
  vectorised loop ``((pts - p) ** 2).sum(1)`` and open3d's PointCloud.farthest_point_down_sample;
  ``ratio`` = ours / reference (< 1: ours is faster), as in every bench script.
- fps_keypoints_k8_part: what the app does on "FPS: all keypoints" (30k surface samples + FPS +
  surface locations), median ms.
- ray_hit_click: the exact ray-mesh hit behind one click on the mesh, median ms.
- closest_k8: exact nearest surface points of 8 keypoints (a gizmo release, the checks), median ms.
- export_part: writing one part's six files atomically (fsync each), median ms.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import emit, median_ms  # noqa: E402
from pvra_viz.keypoints import files  # noqa: E402
from pvra_viz.keypoints.annotation import initial_annotation  # noqa: E402
from pvra_viz.keypoints.fps import FPSSettings, fps_indices, fps_indices_reference, sample_keypoints, sample_surface  # noqa: E402
from pvra_viz.keypoints.surface import MeshSurface  # noqa: E402

NEMA17 = Path(os.environ.get("PVRA_NEMA17_DIR", ROOT.parent / "shared" / "cad" / "nema17"))




def housing():
    """(label, Part): the real Nema17 housing if available, else the demo kit's."""
    if (NEMA17 / "housing.ply").is_file():
        from pvra_viz.kits.spec import Part, load_mesh

        path = NEMA17 / "housing.ply"
        return "nema17/housing.ply", Part("housing", load_mesh(path, 1.0, str(path)), mesh_path=path)
    from pvra_viz.kits.demo import demo_kit

    return "demo/housing", demo_kit().parts["housing"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    import open3d as o3d

    label, part = housing()
    pts = sample_surface(part.mesh, 30_000, seed=0).points
    ours = median_ms(lambda: fps_indices(pts, 8, seed=0), args.repeats)
    textbook = median_ms(lambda: fps_indices_reference(pts, 8, seed=0), args.repeats)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d_ms = median_ms(lambda: pcd.farthest_point_down_sample(8), args.repeats)
    emit("fps_k8_30k", ours, "ms", mesh=label, goal_ms=5.0, reference="textbook numpy loop",
         reference_ms=round(textbook, 4), ratio=round(ours / textbook, 3))
    emit("fps_k8_30k_vs_open3d", ours, "ms", mesh=label, reference="open3d farthest_point_down_sample",
         reference_ms=round(o3d_ms, 4), ratio=round(ours / o3d_ms, 3))

    settings = FPSSettings()
    emit("fps_keypoints_k8_part", median_ms(lambda: sample_keypoints(part.mesh, 8, settings), max(5, args.repeats // 5)),
         "ms", mesh=label, what="30k surface samples + FPS + face/barycentrics")

    surface = MeshSurface(part.mesh)
    surface.closest(pts[:1])  # build the KD-trees once, as the app does on first use
    centre = (part.bbox_min + part.bbox_max) / 2
    origin = centre + np.array([0.09, -0.11, 0.09])
    emit("ray_hit_click", median_ms(lambda: surface.cast_ray(origin, centre - origin), args.repeats), "ms",
         mesh=label, faces=int(len(part.mesh.faces)))
    kp = sample_keypoints(part.mesh, 8, settings).points + 0.0005
    emit("closest_k8", median_ms(lambda: surface.closest(kp), args.repeats), "ms", mesh=label)

    state = initial_annotation("bench", part).state
    with tempfile.TemporaryDirectory() as tmp:
        emit("export_part", median_ms(lambda: files.write_export(tmp, "bench", part, state, "m", surface),
                                      max(5, args.repeats // 5)), "ms", files=6)


if __name__ == "__main__":
    main()
