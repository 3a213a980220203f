"""The qualitative figure (pvra-viz figure): the PNG exists, its box pixels lie where the poses
project with the sample's intrinsics (solid where a method put them, dashed for the ground
truth), and its captions are the metrics module's scores."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvra_viz import figures, geometry, roles
from pvra_viz.datasets import open_dataset
from pvra_viz.datasets.synth import SynthConfig, generate
from pvra_viz.kits.demo import demo_kit
from pvra_viz.metrics.errors import score_sample
from pvra_viz.predictors import Prediction

ROOT = Path(__file__).resolve().parents[1]
SHIFT_M = np.array([0.018, -0.010, 0.0])  # the perturbed method's error on the target (camera frame)
TILE_W = 640  # the 320x240 images drawn at twice their size: box edges long enough to see dashes


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fig") / "demo"
    generate(demo_kit(), out, SynthConfig(views_per_step=2, width=320, height=240, seed=4), progress=False)
    return out


class Shifted:
    """The ground truth with the target's current pose moved by SHIFT_M (assembled pose exact)."""

    name = "shifted"

    def predict(self, sample) -> Prediction:
        T = sample.T_cam_part[sample.target].copy()
        T[:3, 3] += SHIFT_M
        T_asm = sample.T_cam_part[sample.base] @ sample.kit.T_base_target(sample.target)
        return Prediction(sample.id, self.name, T, T_asm)


class NoPose:
    name = "broken"

    def predict(self, sample) -> Prediction:
        return Prediction(sample.id, self.name, None, None, failure="voting failed: 3 inliers")


def _edge_points(K, corners, scale, n=40, min_len_px=0.0):
    """Pixel points along the projected edges (those at least min_len_px long), each edge's ends
    left out (corners are shared)."""
    seg = figures.box_edges_px(K, corners, scale)
    seg = seg[np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1) >= min_len_px]
    t = np.linspace(0.1, 0.9, n)
    return (seg[:, None, 0] + (seg[:, None, 1] - seg[:, None, 0]) * t[None, :, None]).reshape(-1, 2)


def _near(mask, pts, r=1):
    """For each point: any mask pixel within r pixels."""
    h, w = mask.shape
    dil = cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return dil[v[ok], u[ok]]


def _edges_mask(shape, K, corners, scale, width=5):
    m = np.zeros(shape, np.uint8)
    for a, b in figures.box_edges_px(K, corners, scale):
        cv2.line(m, tuple(int(round(x)) for x in a), tuple(int(round(x)) for x in b), 1, width)
    return m > 0


def _exact(img, rgb):
    return np.all(img == np.array(rgb, np.uint8), axis=2)


def test_box_pixels_lie_where_the_poses_project(small, tmp_path):
    ds = open_dataset(small)
    sample = ds.sample(*ds.locate("stage_3/1"))
    image, tiles = figures.qualitative_figure([sample], [Shifted(), NoPose()], score_sample, tile_width=TILE_W)
    out = figures.write_png(tmp_path / "fig.png", image)
    png = cv2.imread(str(out))[..., ::-1]
    assert png.shape == image.shape and np.array_equal(png, image)

    scale = TILE_W / sample.width
    tile_h = round(sample.height * scale)
    y0, x0 = figures.HEADER_H, figures.LABEL_W
    tile = png[y0:y0 + tile_h, x0:x0 + TILE_W]
    gt_target, gt_assembly = figures.ground_truth_corners(sample)
    T_pred = Shifted().predict(sample).T_cam_target
    pred_target = geometry.transform_points(T_pred, sample.kit.parts[sample.target].bbox_corners)

    green = _exact(tile, roles.TARGET_BOX_RGB)
    red = _exact(tile, roles.ASSEMBLY_BOX_RGB)
    assert green.sum() > 100 and red.sum() > 100
    # Every green pixel is on the projected target box, predicted or ground truth; every red one on
    # the assembly box (which the method got exactly).
    allowed_green = (_edges_mask(green.shape, sample.K, pred_target, scale)
                     | _edges_mask(green.shape, sample.K, gt_target, scale))
    assert green[~allowed_green].sum() == 0
    assert red[~_edges_mask(red.shape, sample.K, gt_assembly, scale)].sum() == 0
    # Along the predicted box, away from the ground-truth box: solid (nearly every point is green).
    pts = _edge_points(sample.K, pred_target, scale)
    far = ~_edges_mask(green.shape, sample.K, gt_target, scale, width=9)
    keep = far[np.clip(np.round(pts[:, 1]).astype(int), 0, tile_h - 1), np.clip(np.round(pts[:, 0]).astype(int), 0, TILE_W - 1)]
    on = _near(green, pts[keep])
    assert len(on) > 50 and on.mean() > 0.9, on.mean()
    # Along the ground-truth box's longer edges, away from the prediction: dashed (green on part
    # of it only; an edge shorter than a dash and its gap is one dash).
    pts = _edge_points(sample.K, gt_target, scale, min_len_px=2 * (figures.DASH_PX + figures.DASH_GAP_PX))
    far = ~_edges_mask(green.shape, sample.K, pred_target, scale, width=9)
    keep = far[np.clip(np.round(pts[:, 1]).astype(int), 0, tile_h - 1), np.clip(np.round(pts[:, 0]).astype(int), 0, TILE_W - 1)]
    on = _near(green, pts[keep], r=0)
    assert len(on) > 30 and 0.3 < on.mean() < 0.8, on.mean()

    # The second row (no pose): only the dashed ground truth, and the failure reason as caption.
    y1 = y0 + tile_h + figures.CAPTION_H + figures.GAP
    tile2 = png[y1:y1 + tile_h, x0:x0 + TILE_W]
    green2 = _exact(tile2, roles.TARGET_BOX_RGB)
    assert green2[~_edges_mask(green2.shape, sample.K, gt_target, scale)].sum() == 0
    assert tiles[1][0].caption == "no pose: voting failed: 3 inliers" and tiles[1][0].passed is False

    # The caption is the metrics module's score of that prediction.
    s = score_sample(sample, Shifted().predict(sample))
    verdict = "pass" if s.passed else "fail"
    assert tiles[0][0].caption == (f"T/A: {s.mssd_target_mm:.1f}/{s.mssd_assembly_mm:.1f} mm, "
                                   f"e_step = {s.e_step:.3f}, {verdict}")
    assert s.mssd_target_mm == pytest.approx(np.linalg.norm(SHIFT_M) * 1000, rel=1e-6)
    assert s.mssd_assembly_mm == pytest.approx(0.0, abs=1e-6)


def test_figure_command_with_the_oracle_and_a_bop_csv(small, tmp_path):
    from pvra_viz.predictors.bop_csv import write_bop_csv

    ds = open_dataset(small)
    ids = ["stage_2/0", "stage_4/1"]
    preds = [Shifted().predict(ds.sample(*ds.locate(i))) for i in ids]
    csv_path = write_bop_csv(tmp_path / "shifted.csv", preds, ds)
    out = tmp_path / "figs" / "fig.png"
    r = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "figure", str(small), "--pred", "gt",
                        "--pred", f"shifted={csv_path}", "--samples", ",".join(ids), "--out", str(out),
                        "--tile-width", "320"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    tile_h = round(240 * 320 / 320)
    assert img.shape[:2] == (figures.HEADER_H + 2 * (tile_h + figures.CAPTION_H + figures.GAP),
                             figures.LABEL_W + 2 * (320 + figures.GAP))
    assert "T/A: 0.0/0.0 mm, e_step = 0.000, pass" in r.stdout  # the oracle's row
    # Missing sample ids and bad methods are refused, naming them, and write nothing.
    bad = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "figure", str(small), "--pred", "gt",
                          "--samples", "stage_9/0", "--out", str(tmp_path / "x.png")], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "stage_9/0" in bad.stderr and not (tmp_path / "x.png").exists()
    bad = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "figure", str(small), "--pred", "nope",
                          "--samples", "stage_2/0", "--out", str(tmp_path / "x.png")], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown method 'nope'" in bad.stderr and not (tmp_path / "x.png").exists()
    for checkpoint, said in ((tmp_path / "weights.bin", "expected a checkpoint file"),
                             (tmp_path / "missing.pth.tar", "missing.pth.tar")):
        bad = subprocess.run([sys.executable, "-m", "pvra_viz.cli", "figure", str(small), "--checkpoint", str(checkpoint),
                              "--samples", "stage_2/0", "--out", str(tmp_path / "x.png")], cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and said in bad.stderr and not (tmp_path / "x.png").exists()
