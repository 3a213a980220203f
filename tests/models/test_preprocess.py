"""The table plane (numpy's MSAC, :func:`find_table_plane`) and the network's data path on a
machine where open3d cannot be imported (a GPU image: its 400 MB wheel cannot travel there)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

from pvra_viz.datasets.sample import _ray_images, backproject
from pvra_viz.models.preprocess import find_table_plane
from tests.models.conftest import ANNOTATIONS, tiny_set_args

ROOT = Path(__file__).resolve().parents[2]


def _table_top(rng, n_table=2800, n_parts=1000, n_outliers=200):
    """Points of a tilted table 0.6 m away (1 mm noise), parts 1-8 cm above it, outliers; and the
    table's plane (n, d), n towards the camera."""
    n = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    centre = np.array([0.0, 0.05, 0.6])
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    on = centre + rng.uniform(-0.3, 0.3, (n_table, 1)) * e1 + rng.uniform(-0.3, 0.3, (n_table, 1)) * e2
    on += rng.normal(0, 0.001, (n_table, 1)) * n
    above = centre + rng.uniform(-0.05, 0.05, (n_parts, 1)) * e1 + rng.uniform(-0.05, 0.05, (n_parts, 1)) * e2 \
        + rng.uniform(0.01, 0.08, (n_parts, 1)) * n
    stray = centre + rng.uniform(-0.3, 0.3, (n_outliers, 3))
    return np.concatenate([on, above, stray]), np.append(n, -n @ centre)


def test_the_table_plane_is_found_within_its_noise_the_same_for_a_seed():
    xyz, truth = _table_top(np.random.default_rng(0))
    plane = find_table_plane(xyz, 0.005)
    assert plane[3] > 0 and np.isclose(np.linalg.norm(plane[:3]), 1.0)  # the camera (origin) on its positive side
    assert np.degrees(np.arccos(plane[:3] @ truth[:3])) < 0.2
    on_table = xyz[:2800]
    assert np.abs(on_table @ plane[:3] + plane[3]).mean() < 0.001  # the least-squares refit: within the noise
    assert np.array_equal(find_table_plane(xyz, 0.005), plane)  # a seed gives the same bits
    other = find_table_plane(xyz, 0.005, seed=1)
    assert np.degrees(np.arccos(other[:3] @ plane[:3])) < 0.2 and abs(other[3] - plane[3]) < 5e-4


def test_no_plane_without_a_dominant_one():
    rng = np.random.default_rng(1)
    assert find_table_plane(rng.uniform(-0.3, 0.3, (4000, 3)) + [0, 0, 1], 0.005) is None  # a cloud, no table
    assert find_table_plane(np.zeros((40, 3)), 0.005) is None  # too few points
    line = np.outer(np.linspace(0, 1, 500), [0.1, 0.2, 1.0])
    assert find_table_plane(line, 0.005) is None  # collinear: no three points span a plane


def test_it_finds_the_plane_open3d_finds_on_the_generated_views(demo_small_dataset):
    """The same table, to a fraction of a millimetre, as open3d's ``segment_plane`` (what the
    candidates came from before): almost no pixel changes side of the 5 mm line."""
    import open3d as o3d

    from pvra_viz.open3d_threads import single_threaded

    for key in demo_small_dataset.keys():
        s = demo_small_dataset.sample(*key)
        h, w = s.depth_m.shape
        z = s.depth_m.reshape(-1)
        valid = np.flatnonzero(z > 0)
        v, u = np.divmod(valid, w)
        xyz = backproject(s.K, u, v, z[valid])
        ours = find_table_plane(xyz, 0.005)
        o3d.utility.random.seed(0)
        with single_threaded():
            theirs, _ = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).segment_plane(0.005, 3, 200)
        theirs = np.asarray(theirs) / np.linalg.norm(theirs[:3])
        theirs = -theirs if theirs[3] < 0 else theirs
        xn, yn = _ray_images(s.K, w, h)
        height = [z[valid] * (p[0] * xn[valid] + p[1] * yn[valid] + p[2]) + p[3] for p in (ours, theirs)]
        assert np.degrees(np.arccos(min(1.0, ours[:3] @ theirs[:3]))) < 0.3, key
        assert np.median(np.abs(height[0] - height[1])) < 3e-4, key
        assert ((height[0] > 0.005) != (height[1] > 0.005)).mean() < 0.005, key


BLOCK_OPEN3D = """
import importlib.abc, sys
class NoOpen3d(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split('.')[0] in ('open3d', 'viser'):
            raise ImportError('No module named ' + repr(name) + ' (blocked by the test)')
sys.meta_path.insert(0, NoOpen3d())
from pvra_viz.cli import main
for argv in ARGVS:
    assert main(argv) == 0, argv
assert 'open3d' not in sys.modules
"""


def test_the_network_trains_and_predicts_where_open3d_cannot_be_imported(demo_small, tmp_path):
    """A training machine's image without open3d and viser (the GPU image has neither, and open3d
    cannot be carried there): prepare, train and evaluate the network run, and score every view.
    The same run with the old plane (open3d's ``segment_plane``) failed each view with an ImportError."""
    run, evaluation = tmp_path / "run", tmp_path / "eval"
    argvs = [
        ["prepare", str(demo_small), "--annotations", str(ANNOTATIONS), "--cache", str(tmp_path / "cache"), "--quiet",
         *tiny_set_args()],
        ["train", "--data", str(demo_small), "--annotations", str(ANNOTATIONS), "--epochs", "1", "--batch", "4",
         "--limit", "4", "--out", str(run), "--cache", str(tmp_path / "cache"), "--quiet", *tiny_set_args()],
        ["evaluate", str(demo_small), "--pred", f"tiny={run / 'last.pth.tar'}", "--limit", "4", "--out", str(evaluation),
         "--quiet"],
    ]
    r = subprocess.run([sys.executable, "-c", f"ARGVS = {argvs!r}\n" + BLOCK_OPEN3D], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.DictReader((evaluation / "samples.csv").open()))
    # Every view went through the network: its roles scored; what failed is the one-epoch network's
    # voting ("too few target points"), never an error (an import error would be named there).
    assert len(rows) == 4 and all(row["ssa"] != "" and "Error" not in row["failure"] for row in rows), rows
