"""Sensor noise for synthetic frames (domain randomisation).

Depth, as an active-stereo camera sees it: Gaussian noise with a standard deviation growing with
the distance squared (``sigma = k z^2``; k = 0.00625 /m gives 1 mm at 0.4 m), pixels dropped at
depth discontinuities (stereo matching fails along object outlines) and at grazing angles, and a
few random holes. Colour: a per-channel gain, a global exposure change and per-pixel noise.
All draws come from the generator passed in, so a seed reproduces the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class NoiseModel:
    depth_k: float = 0.00625  # sigma(z) = depth_k * z^2 (metres); 1 mm at 0.4 m
    edge_dropout: float = 0.5  # probability to drop a pixel on (or next to) a depth discontinuity
    edge_jump: float = 0.01  # a neighbour differing by more than this (m) + 2 % of z marks an edge
    grazing_cos: float = 0.12  # |n . v| below this: dropped with probability grazing_dropout
    grazing_dropout: float = 0.6
    holes: float = 0.002  # fraction of pixels dropped at random
    gain: float = 0.08  # per-channel gain drawn in 1 +- gain
    exposure: float = 0.15  # global brightness drawn in 1 +- exposure
    rgb_sigma: tuple[float, float] = (1.5, 5.0)  # per-pixel noise std, drawn in this range (0..255 units)


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: pixels with a 4-neighbour whose depth differs by more than jump + 2 % of z,
    or whose validity (depth > 0) differs."""
    z = depth
    thr = np.float32(jump) + np.float32(0.02) * z
    edge = np.zeros(z.shape, bool)
    dx = np.abs(z[:, 1:] - z[:, :-1])
    vx = (z[:, 1:] > 0) != (z[:, :-1] > 0)
    ex = (dx > np.minimum(thr[:, 1:], thr[:, :-1])) | vx
    edge[:, 1:] |= ex
    edge[:, :-1] |= ex
    dy = np.abs(z[1:] - z[:-1])
    vy = (z[1:] > 0) != (z[:-1] > 0)
    ey = (dy > np.minimum(thr[1:], thr[:-1])) | vy
    edge[1:] |= ey
    edge[:-1] |= ey
    return edge


def noisy_depth(depth: np.ndarray, cos_view: np.ndarray, rng: np.random.Generator, model: NoiseModel) -> np.ndarray:
    """A noisy copy of an exact depth image (metres, 0 = invalid)."""
    z = depth.astype(np.float32, copy=True)
    valid = z > 0
    edge = depth_edges(z, model.edge_jump)
    edge = cv2.dilate(edge.view(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    noise = rng.standard_normal(z.shape, dtype=np.float32)
    z += noise * np.float32(model.depth_k) * z * z
    u = rng.random(z.shape, dtype=np.float32)
    drop = (edge & (u < model.edge_dropout)) | (u > 1.0 - model.holes)
    drop |= (cos_view < model.grazing_cos) & (u < model.grazing_dropout)
    z[drop | ~valid] = 0
    return z


def noisy_rgb(rgb: np.ndarray, rng: np.random.Generator, model: NoiseModel) -> np.ndarray:
    """(H, W, 3) float 0..1 to uint8 with gain, exposure and per-pixel noise."""
    gain = (1 + rng.uniform(-model.gain, model.gain, 3)) * (1 + rng.uniform(-model.exposure, model.exposure))
    sigma = rng.uniform(*model.rgb_sigma)
    img = rgb * (gain.astype(np.float32) * np.float32(255.0))
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def clean_rgb(rgb: np.ndarray) -> np.ndarray:
    return np.clip(rgb * np.float32(255.0) + np.float32(0.5), 0, 255).astype(np.uint8)
