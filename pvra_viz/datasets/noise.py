"""Sensor noise for synthetic frames (domain randomisation).

Depth, as an active-stereo camera sees it: Gaussian noise with a standard deviation growing with
the distance squared (``sigma = k z^2``; k = 0.00625 /m gives 1 mm at 0.4 m), pixels dropped at
depth discontinuities (stereo matching fails along object outlines) and at grazing angles, and a
few random holes. Colour: a per-channel gain, a global exposure change and per-pixel noise.
All draws come from the generator passed in, so a seed reproduces the same bytes.
"""

from __future__ import annotations

import sys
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


def _normal_table() -> np.ndarray:
    from scipy.special import ndtri

    q = ndtri((np.arange(256) + 0.5) / 256)
    return (q / q.std()).astype(np.float32).reshape(256, 1)  # unit variance


_NORMAL_TABLE = _normal_table()


def normal_quantiles() -> np.ndarray:
    """(256,) float32: the unit-variance normal value that :func:`fast_normal` gives random byte b."""
    return _NORMAL_TABLE.reshape(-1)


def random_bytes(rng, n: int) -> np.ndarray:
    """(n,) uint8: ``rng.bytes(n)``, the same bytes and the same generator state after, at twice the
    speed where that can be shown: numpy's ``Generator.bytes`` draws 32-bit words, each 64-bit
    output of PCG64 giving its low then its high half, so when nothing is buffered and ``n`` is a
    multiple of 8 the raw outputs' little-endian bytes are those bytes (tests check it, so a numpy
    that draws them otherwise is caught). Anything else (another generator, an object with its own
    ``bytes``) is asked for ``bytes(n)``."""
    bg = getattr(rng, "bit_generator", None)
    if (type(rng) is np.random.Generator and type(bg) is np.random.PCG64 and n > 0 and n % 8 == 0
            and sys.byteorder == "little" and not bg.state["has_uint32"]):
        return bg.random_raw(n // 8).view(np.uint8)
    return np.frombuffer(rng.bytes(n), dtype=np.uint8)


def fast_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-mean unit-variance float32 noise: 8 random bits per value through the inverse normal CDF
    (256 levels, tails at 2.9 sigma) - several times faster than ``standard_normal`` for images,
    and as good for sensor noise."""
    n = int(np.prod(shape))
    bits = random_bytes(rng, n).reshape(n, 1)
    return cv2.LUT(bits, _NORMAL_TABLE).reshape(shape)


WINDOW_3X3 = np.ones((3, 3), np.uint8)  # a 3x3 window, as OpenCV's morphology takes it


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: pixels whose 3x3 neighbourhood spans more than ``jump + 2 % of z`` in depth, or
    mixes pixels with and without depth (a discontinuity and the pixels on both sides of it)."""
    z = np.ascontiguousarray(depth, dtype=np.float32)
    spread = cv2.dilate(z, WINDOW_3X3)
    lo = cv2.erode(z, WINDOW_3X3)
    # A window mixes pixels with depth (z > 0) and without where its largest depth is > 0 and its
    # smallest <= 0 (no separate morphology of a validity mask).
    edge = spread > 0
    edge &= lo <= 0
    np.subtract(spread, lo, out=spread)  # in place: a frame's temporaries cost page faults
    limit = np.multiply(z, np.float32(0.02), out=lo)
    limit += np.float32(jump)
    edge |= spread > limit
    return edge


def noisy_depth(depth: np.ndarray, cos_view: np.ndarray, rng: np.random.Generator, model: NoiseModel) -> np.ndarray:
    """A noisy copy of an exact depth image (metres, 0 = invalid)."""
    z = depth.astype(np.float32, copy=True)
    valid = z > 0
    edge = depth_edges(z, model.edge_jump)
    z += fast_normal(rng, z.shape) * (np.float32(model.depth_k) * z * z)
    u = rng.random(z.shape, dtype=np.float32)
    drop = (edge & (u < np.float32(model.edge_dropout))) | (u > np.float32(1.0 - model.holes))
    drop |= (cos_view < np.float32(model.grazing_cos)) & (u < np.float32(model.grazing_dropout))
    drop |= ~valid
    z *= ~drop
    return z


def noisy_rgb(planes: list[np.ndarray], rng: np.random.Generator, model: NoiseModel) -> np.ndarray:
    """Three (H, W) float 0..1 colour planes to (H, W, 3) uint8 with gain, exposure and noise."""
    gain = (1 + rng.uniform(-model.gain, model.gain, 3)) * (1 + rng.uniform(-model.exposure, model.exposure))
    sigma = np.float32(rng.uniform(*model.rgb_sigma))
    H, W = planes[0].shape
    # Luma noise per pixel, chroma noise at half resolution (as after demosaicing), 0.5 of luma.
    luma = fast_normal(rng, (H, W)) * sigma + np.float32(0.5)
    half = fast_normal(rng, (3, (H + 1) // 2, (W + 1) // 2)) * (sigma * np.float32(0.5))
    chroma = [cv2.resize(half[c], (W, H), interpolation=cv2.INTER_NEAREST) for c in range(3)]
    out = [np.clip(p * np.float32(gain[c] * 255.0) + luma + chroma[c], 0, 255).astype(np.uint8) for c, p in enumerate(planes)]
    return cv2.merge(out)


def clean_rgb(planes: list[np.ndarray]) -> np.ndarray:
    """Three (H, W) float 0..1 colour planes to (H, W, 3) uint8."""
    return cv2.merge([np.clip(p * np.float32(255.0) + np.float32(0.5), 0, 255).astype(np.uint8) for p in planes])
