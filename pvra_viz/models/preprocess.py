"""One RGB-D view -> what the network sees. The same functions run at training and inference.

At N = 2048 points sampled uniformly from a table-top view, the target keeps only a handful of
points (the table fills most of the image). So the dominant plane is found first (RANSAC,
on a few thousand pixels), and the N points are drawn from the pixels
off that plane; only when there are fewer than N of those is the rest filled with table pixels.
The plane's RANSAC is numpy's (:func:`find_table_plane`): the network's data path needs numpy,
OpenCV and torch alone, so it trains and predicts on a machine without open3d (a GPU image, where
its 400 MB wheel cannot be carried), and gives the same bits on any number of threads.

Two stages, so training can cache the first: :func:`candidates` (deterministic per view: plane,
off-plane pixels with their xyz, normals and colours, the resized image) and :func:`draw` (which
N of them this time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvra_viz.datasets.sample import _ray_images, backproject, depth_normals
from pvra_viz.models.config import ModelConfig


@dataclass
class Candidates:
    """The pixels a view offers the network; the first ``n_off`` are off the table plane."""

    pixel: np.ndarray    # (M,) int64 flat pixel index v * W + u
    xyz: np.ndarray      # (M, 3) float32, metres, optical camera frame
    normals: np.ndarray  # (M, 3) float32, unit, towards the camera
    rgb: np.ndarray      # (M, 3) uint8
    n_off: int
    image: np.ndarray    # (h, w, 3) uint8, the RGB image resized by cfg.image_scale
    width: int           # of the full image
    height: int
    plane: np.ndarray | None  # (4,) n, d with n . p + d = 0 and d > 0 (camera on the positive side)

    def __len__(self) -> int:
        return int(self.pixel.size)


def find_table_plane(xyz: np.ndarray, distance_m: float, seed: int = 0, iterations: int = 200) -> np.ndarray | None:
    """The dominant plane of ``xyz`` (RANSAC), oriented towards the camera; None if it holds
    fewer than 15 % of the points (no table in view).

    ``iterations`` planes through 3 points drawn with ``seed``; the one whose points' distances,
    capped at ``distance_m``, sum the least wins (MSAC), and is fitted again by least squares to the
    points within ``distance_m`` of it (as open3d's ``segment_plane`` refits its inliers). All in
    numpy: the same bits on any thread count. 4,000 points x 200 planes: about 2 ms (open3d's: 1.3 ms)."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if len(xyz) < 50:
        return None
    rng = np.random.default_rng(seed)
    # Three distinct points per hypothesis: a second draw from the n - 1 others, a third from the n - 2.
    n = len(xyz)
    a = rng.integers(0, n, iterations)
    b = (a + 1 + rng.integers(0, n - 1, iterations)) % n
    c = rng.integers(0, n - 2, iterations)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c = c + (c >= lo)
    c = c + (c >= hi)
    normal = np.cross(xyz[b] - xyz[a], xyz[c] - xyz[a])
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12  # three points on a line span no plane
    if not ok.any():
        return None
    normal = normal[ok] / length[ok, None]
    offset = -np.einsum("ij,ij->i", normal, xyz[a[ok]])
    # Each plane's cost: its points' distances capped at distance_m (MSAC: the most points within
    # it, then the closest), as (hypotheses, points) in float32 (a tenth of a micrometre at a
    # metre); homogeneous points, so one product gives n . p + d. In numpy's own loops (einsum,
    # not matmul; not OpenCV): OpenBLAS and OpenCV run work of this size on every core, and beside
    # the thread that decodes the next view they spin (prepare --jobs 1: 9 s of system time in 15).
    planes = np.hstack([normal, offset[:, None]]).astype(np.float32)
    points = np.ascontiguousarray(np.vstack([xyz.T, np.ones((1, n))]), dtype=np.float32)
    dist = np.einsum("hc,cp->hp", planes, points)
    np.abs(dist, out=dist)
    np.minimum(dist, np.full(n, distance_m, np.float32), out=dist)  # a row, not a scalar: 3x faster here
    best = int(np.argmin(dist.sum(axis=1)))  # ties: the first drawn
    inliers = xyz[np.abs(np.einsum("pc,c->p", xyz, normal[best]) + offset[best]) < distance_m]
    if len(inliers) < 0.15 * len(xyz):
        return None
    centre = inliers.mean(axis=0)
    spread = inliers - centre
    # Least squares: the direction of least spread, the eigenvector of the 3 x 3 scatter's smallest eigenvalue.
    normal_ls = np.linalg.eigh(np.einsum("pi,pj->ij", spread, spread))[1][:, 0]
    plane = np.append(normal_ls, -normal_ls @ centre)
    return -plane if plane[3] < 0 else plane


def candidates(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, cfg: ModelConfig, seed: int = 0) -> Candidates:
    """The pixels with a depth, off-plane ones first (at most ``cfg.max_candidates``, drawn at
    random), then up to ``cfg.n_points`` table pixels for padding; seeded, so deterministic."""
    import cv2

    H, W = depth_m.shape
    rng = np.random.default_rng(seed)
    z_flat = np.ascontiguousarray(depth_m, np.float32).reshape(-1)
    valid = np.flatnonzero(z_flat > 0)
    small = cv2.resize(rgb, (max(1, round(W * cfg.image_scale)), max(1, round(H * cfg.image_scale))),
                       interpolation=cv2.INTER_AREA)
    plane = None
    if valid.size:
        probe = valid[rng.choice(valid.size, min(cfg.plane_samples, valid.size), replace=False)]
        v, u = np.divmod(probe, W)
        plane = find_table_plane(backproject(K, u, v, z_flat[probe]), cfg.plane_distance_m, seed)
    if plane is None:
        off, table = valid, valid[:0]
    else:
        xn, yn = _ray_images(K, W, H)
        z = z_flat[valid]
        height = z * (plane[0] * xn[valid] + plane[1] * yn[valid] + plane[2]) + plane[3]
        above = height > cfg.plane_distance_m
        off, table = valid[above], valid[~above]
    if off.size > cfg.max_candidates:
        off = np.sort(off[rng.choice(off.size, cfg.max_candidates, replace=False)])
    if table.size > cfg.n_points:
        table = table[rng.choice(table.size, cfg.n_points, replace=False)]
    pixel = np.concatenate([off, table]).astype(np.int64)
    v, u = np.divmod(pixel, W)
    z = z_flat[pixel]
    depth32 = z_flat.reshape(H, W)
    return Candidates(pixel=pixel, xyz=backproject(K, u, v, z), normals=depth_normals(depth32, K, u, v, z),
                      rgb=np.take(rgb.reshape(-1, 3), pixel, axis=0), n_off=int(off.size), image=small,
                      width=W, height=H, plane=plane)


def draw(c: Candidates, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices into ``c`` of the N points the network sees, in random order: off-plane pixels
    without repetition, padded with table pixels (then repeats, as PVN3D pads) when there are
    too few."""
    if len(c) == 0:
        return np.zeros(0, np.int64)
    if c.n_off >= n_points:
        return rng.choice(c.n_off, n_points, replace=False)
    rest = len(c) - c.n_off
    if c.n_off + rest >= n_points:
        pad = c.n_off + rng.choice(rest, n_points - c.n_off, replace=False)
    else:
        pad = rng.choice(len(c), n_points - c.n_off, replace=True)
    # In random order: the network's first level takes the first points as a uniform sample.
    return rng.permutation(np.concatenate([np.arange(c.n_off), pad]))


@dataclass
class NetInput:
    """One view as numpy arrays, batched later by stacking."""

    xyz: np.ndarray       # (N, 3) float32, metres, camera frame (not centred)
    features: np.ndarray  # (N, 6) float32: rgb in [0, 1] minus 0.5, normal
    uv: np.ndarray        # (N, 2) float32: pixel coordinates in the resized image
    image: np.ndarray     # (3, h, w) float32 in [0, 1] minus 0.5
    step: int
    pixel: np.ndarray     # (N,) int64 in the full image


def net_input(c: Candidates, idx: np.ndarray, step: int, image_scale: float,
              rgb_points: np.ndarray | None = None, image: np.ndarray | None = None,
              xyz: np.ndarray | None = None) -> NetInput:
    """The arrays for points ``idx`` of ``c``; training passes jittered colours and points."""
    pixel = c.pixel[idx]
    v, u = np.divmod(pixel, c.width)
    rgb = c.rgb[idx] if rgb_points is None else rgb_points
    feats = np.concatenate([rgb.astype(np.float32) / 255.0 - 0.5, c.normals[idx]], axis=1)
    img = c.image if image is None else image
    uv = np.stack([(u + 0.5) * image_scale - 0.5, (v + 0.5) * image_scale - 0.5], axis=1).astype(np.float32)
    return NetInput(xyz=(c.xyz[idx] if xyz is None else xyz).astype(np.float32), features=feats.astype(np.float32),
                    uv=uv, image=np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0 - 0.5,
                    step=int(step), pixel=pixel)
