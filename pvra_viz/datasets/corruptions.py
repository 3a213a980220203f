"""Corruptions: what a worse sensor, a wrong calibration, shiny parts, other light or an occluder do
to an RGB-D sample, at five severities each stated in physical units.

A corruption changes only what a method sees (the colour and depth images, the intrinsics it is
given, and, for an occluder, the per-pixel labels where it covers the parts); the ground-truth
poses stay the truth. Severity 0 is the clean sample itself; severities 1..5 are the levels of
:data:`CORRUPTIONS` (each level's value in ``levels``, its meaning in ``describe``). A corrupted
sample is deterministic per (sample id, corruption, severity, seed).

The levels follow real sensors (``../shared/notes/formats.md`` section 7): a D435-class stereo
camera has about 1 mm of axial noise at 0.5 m and depth steps growing with z^2; shiny metal
loses depth where it reflects the light straight back; a field of view one degree off moves the
points by centimetres at a metre. :mod:`pvra_viz.datasets.corrupted` reads a dataset through
one of these.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import zlib
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from pvra_viz.datasets.noise import WINDOW_3X3, depth_edges, fast_normal, normal_quantiles, random_bytes
from pvra_viz.datasets.sample import Sample, facing_at

SEVERITIES = (1, 2, 3, 4, 5)
REFERENCE_DEPTH_M = 0.5  # depth noise is stated at this distance (it grows with z^2)
STEREO_BASELINE_M = 0.05  # a D435's
EDGE_JUMP_M = 0.01  # a neighbour this much (+ 2 % of z) nearer or farther marks a depth discontinuity


class CorruptionError(ValueError):
    """An unknown corruption or severity, or one a dataset cannot take; the message says which."""


Paint = Callable[[np.ndarray], np.ndarray]  # the colour a depth corruption paints, into an image the caller owns


@dataclass(frozen=True)
class Corruption:
    """One corruption at level ``levels[s - 1]``, in one of two forms, so that a reader can apply it
    where it costs least (:class:`pvra_viz.datasets.corrupted.ReadThrough`):

    - ``measure(sample, level, rng) -> (sample, paint)``: a new depth, K and labels from the
      sample's depth, K and labels (its ``rgb`` may be None: a reader runs this before the colour
      image has decoded), and ``paint`` (or None): what it does to the colour image, given one the
      caller owns (painted in place, e.g. highlights or an occluder's texture).
    - ``colour(rgb, level, rng) -> rgb``: a new colour image from the colour alone (the input is
      not changed), run by a reader on the thread that decodes the image.
    """

    name: str
    family: str
    levels: tuple
    unit: str  # the unit of a level, as printed
    describe: str  # what a level means, with "{level}" for its value
    measure: Callable[[Sample, object, np.random.Generator], tuple[Sample, Paint | None]] | None = None
    colour: Callable[[np.ndarray, object, np.random.Generator], np.ndarray] | None = None
    needs: tuple[str, ...] = ()  # what a sample must have: "colour" (a colour image), "target" (visible target pixels)
    # A colour corruption whose first draw is ``rng.bytes(H x W x 3)``: a reader draws it on its own
    # thread while the colour image decodes (the same bytes, off the decoding thread's path).
    draws_bytes_first: bool = False

    def __post_init__(self):
        if (self.measure is None) == (self.colour is None):
            raise ValueError(f"corruption {self.name}: give exactly one of measure and colour")

    def level(self, severity: int):
        return self.levels[severity - 1]

    def apply(self, sample: Sample, level, rng: np.random.Generator) -> Sample:
        """The corrupted sample (``sample`` itself unchanged)."""
        if self.colour is not None:
            return with_changes(sample, rgb=self.colour(sample.rgb, level, rng))
        out, paint = self.measure(sample, level, rng)
        return out if paint is None else with_changes(out, rgb=paint(sample.rgb.copy()))


def _depth_only(fn: Callable[[Sample, object, np.random.Generator], Sample]):
    """A corruption of the depth or the intrinsics alone, as a ``measure`` (it paints nothing)."""
    def measure(sample: Sample, level, rng) -> tuple[Sample, None]:
        return fn(sample, level, rng), None

    measure.__name__ = measure.__qualname__ = fn.__name__
    return measure


# -- helpers ----------------------------------------------------------------------------------------

def sample_rng(sample_id: str, name: str, severity: int, seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(str(sample_id).encode()), zlib.crc32(name.encode()), severity])


def with_changes(sample: Sample, **changes) -> Sample:
    return dataclasses.replace(sample, **changes)


def _blobs(shape: tuple[int, int], fraction: float, rng: np.random.Generator, size_px: float = 20.0,
           within: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool blobs of about ``size_px`` covering ``fraction`` of the image (of ``within``):
    a smooth random field (noise on a coarse grid, upsampled) cut at its quantile."""
    H, W = shape
    gh, gw = max(2, int(round(H / size_px)) + 1), max(2, int(round(W / size_px)) + 1)
    field = cv2.resize(rng.random((gh, gw), dtype=np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    pool = field[within] if within is not None else field[::3, ::3]  # every 9th pixel: the quantile to 0.1 %
    if pool.size == 0 or fraction <= 0:
        return np.zeros(shape, bool)
    cut = _quantile(pool, 1.0 - fraction)
    out = field > cut
    return out & within if within is not None else out


def _quantile(values: np.ndarray, q: float) -> float:
    """The q-quantile of ``values`` (the lower one), in linear time (a sort of 300k pixels is not)."""
    k = min(max(int(q * (values.size - 1)), 0), values.size - 1)
    return float(np.partition(values.reshape(-1), k)[k])


def _lut(table: np.ndarray) -> np.ndarray:
    """A (256,) or (256, 3) table of output values as cv2.LUT takes it for a colour image."""
    t = np.clip(np.rint(table), 0, 255).astype(np.uint8)
    return (t[:, None].repeat(3, 1) if t.ndim == 1 else t).reshape(1, 256, 3)


_LEVELS = np.arange(256, dtype=np.float64)
_LINEAR = (_LEVELS / 255.0) ** 2.2  # sRGB level -> linear light (a 2.2 gamma)


def _band(edges: np.ndarray, width_px: int) -> np.ndarray:
    if width_px <= 1:
        return edges
    k = np.ones((2 * width_px - 1, 2 * width_px - 1), np.uint8)
    return cv2.dilate(edges.view(np.uint8), k).view(bool)  # 0 / 1 bytes: a bool image as it is


# -- depth sensor -----------------------------------------------------------------------------------

def _depth_noise(s: Sample, sigma_mm: float, rng) -> Sample:
    z = np.ascontiguousarray(s.depth_m, dtype=np.float32)
    noise = fast_normal(rng, z.shape)
    noise *= z
    noise *= z
    noise *= np.float32(sigma_mm / 1000.0 / REFERENCE_DEPTH_M ** 2)  # sigma = k z^2
    noise += z
    np.maximum(noise, np.float32(1e-4), out=noise)
    noise[z <= 0] = 0  # no measurement stays none
    return with_changes(s, depth_m=noise)


def _edge_dropout(s: Sample, width_px: int, rng) -> Sample:
    band = _band(depth_edges(s.depth_m, EDGE_JUMP_M), width_px)
    return with_changes(s, depth_m=np.where(band, np.float32(0), s.depth_m).astype(np.float32))


def _flying_pixels(s: Sample, fraction: float, rng) -> Sample:
    """On the 2-px band of each depth jump (a 3x3 window whose measured depths span more than
    EDGE_JUMP_M + 2 % of z: two surfaces), ``fraction`` of the pixels take a depth between the
    near and the far side (a time-of-flight or stereo sensor averaging both). A hole is no jump:
    beside a pixel without depth there is one surface, and nothing to average."""
    z = np.ascontiguousarray(s.depth_m, dtype=np.float32)
    far3 = cv2.dilate(z, WINDOW_3X3)  # each 3x3 window's farthest depth (0: none measured)
    measured = cv2.max(z, cv2.threshold(z, 0, 1e9, cv2.THRESH_BINARY_INV)[1])  # no depth -> 1e9
    near3 = cv2.erode(measured, WINDOW_3X3)  # ... and its nearest measured one (1e9: none)
    limit = np.multiply(z, np.float32(0.02))
    limit += np.float32(EDGE_JUMP_M)
    jump = np.subtract(far3, near3) > limit  # (a window with nothing measured: 0 - 1e9)
    band = _band(jump, 2)
    band &= z > 0
    idx = np.flatnonzero(band)  # draws for the band's pixels only, not for the frame
    idx = idx[rng.random(idx.size, dtype=np.float32) < np.float32(fraction)]
    a = rng.random(idx.size, dtype=np.float32)
    out = z.copy()
    if not idx.size:
        return with_changes(s, depth_m=out)
    # The far and near side: the 5x5 window's farthest and nearest measured depth, as the 3x3 of
    # the 3x3 windows', on the chosen pixels' box (1 px wider: every window lies inside it).
    H, W = z.shape
    r, c = np.divmod(idx, W)
    rows = slice(max(int(r.min()) - 1, 0), min(int(r.max()) + 2, H))
    cols = slice(max(int(c.min()) - 1, 0), min(int(c.max()) + 2, W))
    at = (r - rows.start) * (cols.stop - cols.start) + (c - cols.start)
    far = cv2.dilate(np.ascontiguousarray(far3[rows, cols]), WINDOW_3X3).reshape(-1)[at]
    near = cv2.erode(np.ascontiguousarray(near3[rows, cols]), WINDOW_3X3).reshape(-1)[at]  # <= z: the pixel is measured
    out.reshape(-1)[idx] = near + a * (far - near)
    return with_changes(s, depth_m=out)


def _holes_random(s: Sample, fraction: float, rng) -> Sample:
    drop = rng.random(s.depth_m.shape, dtype=np.float32) < np.float32(fraction)
    return with_changes(s, depth_m=np.where(drop, np.float32(0), s.depth_m).astype(np.float32))


def _holes_blobs(s: Sample, fraction: float, rng) -> Sample:
    drop = _blobs(s.depth_m.shape, fraction, rng, size_px=24.0)
    return with_changes(s, depth_m=np.where(drop, np.float32(0), s.depth_m).astype(np.float32))


def _disparity_steps(s: Sample, step_px: float, rng) -> Sample:
    """Depth from a stereo disparity d = f B / z rounded to ``step_px``: steps that grow with z^2."""
    z = np.ascontiguousarray(s.depth_m, dtype=np.float32)
    valid = z > 0
    fb_steps = np.float32(float(s.K[0, 0]) * STEREO_BASELINE_M / step_px)  # f B in units of the step
    with np.errstate(divide="ignore"):
        steps = np.maximum(np.rint(fb_steps / z), np.float32(1))  # the disparity, in whole steps
    out = fb_steps / steps
    out[~valid] = 0
    return with_changes(s, depth_m=out.astype(np.float32, copy=False))


def _depth_scale(s: Sample, percent: float, rng) -> Sample:
    return with_changes(s, depth_m=(s.depth_m * np.float32(1 + percent / 100.0)).astype(np.float32))


# -- reflections ------------------------------------------------------------------------------------

def _first_stable(values: np.ndarray, n: int) -> np.ndarray:
    """``np.argsort(values, kind="stable")[:n]`` without sorting all of them (ties in index order)."""
    if n >= values.size:
        return np.argsort(values, kind="stable")
    if n <= 0:
        return np.zeros(0, np.intp)
    cut = np.partition(values, n - 1)[n - 1]
    below, ties = np.flatnonzero(values < cut), np.flatnonzero(values == cut)
    chosen = np.concatenate([below, ties[: n - below.size]])
    return chosen[np.argsort(values[chosen], kind="stable")]


def _box(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """The rows and columns of (non-empty) ``mask``'s bounding box, ``margin`` pixels wider (clipped)."""
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))  # no column reduction in numpy
    H, W = mask.shape
    return (slice(max(y - margin, 0), min(y + h + margin, H)), slice(max(x - margin, 0), min(x + w + margin, W)))


def _inside(inner: tuple[slice, slice], outer: tuple[slice, slice]) -> tuple[slice, slice]:
    """Box ``inner`` (of the same image as ``outer``) in the coordinates of box ``outer``."""
    return tuple(slice(i.start - o.start, i.stop - o.start) for i, o in zip(inner, outer))


GLOW_SIGMA_PX = 1.5  # a highlight's glow: a Gaussian of this sigma ...
GLOW_REACH_PX = 6  # ... whose kernel reaches this far (OpenCV's own size for the sigma, 13 x 13)


def _specular(s: Sample, fraction: float, rng) -> tuple[Sample, Paint | None]:
    """Highlights on the kit's parts where the surface faces the camera (the light sits beside
    it): on ``fraction`` of the parts' pixels, in patches, the core (most facing) loses its depth,
    the rim reads 1-3 cm too far (the mirrored light), and the colour saturates. Computed on the
    parts' bounding box only (they cover a small share of a frame), the facing only at the
    patches' pixels."""
    parts_all = (s.labels > 0) & (s.depth_m > 0)
    if not parts_all.any():
        return s, None
    rows, cols = _box(parts_all, 4)
    z = np.ascontiguousarray(s.depth_m[rows, cols])
    parts = parts_all[rows, cols]
    K = s.K.copy()
    K[0, 2] -= cols.start
    K[1, 2] -= rows.start
    H, W = z.shape
    patches = _blobs(z.shape, 0.5, rng, size_px=10.0, within=parts)  # highlights come in patches
    candidates = np.flatnonzero(parts & patches)
    if not candidates.size:
        return s, None
    n_hit = int(round(fraction * parts.sum()))
    flat = candidates[_first_stable(-facing_at(z, K, candidates), n_hit)]
    hit = np.zeros(H * W, bool)
    hit[flat] = True
    hit = hit.reshape(H, W)
    n_core = int(round(0.6 * len(flat)))  # the most facing 60 %: no depth at all
    full_width = s.depth_m.shape[1]

    def in_frame(i: np.ndarray) -> np.ndarray:  # flat index in the box -> in the frame
        r, c = np.divmod(i, W)
        return (r + rows.start) * full_width + (c + cols.start)

    depth = s.depth_m.copy()
    flat_depth = depth.reshape(-1)
    flat_depth[in_frame(flat[:n_core])] = 0
    rim = in_frame(np.sort(flat[n_core:]))  # the rest, in image order (the draws' order)
    flat_depth[rim] += rng.uniform(0.01, 0.03, size=rim.size).astype(np.float32)

    def paint(rgb: np.ndarray) -> np.ndarray:
        if not flat.size:
            return rgb
        # The glow is 0 beyond GLOW_REACH_PX of a highlight, where the blend leaves the pixel as it
        # is: blend the highlights' box that much wider, blurred on a box twice as wide (so its
        # values are those of the blur of the whole parts' box: no window reaches its border).
        near, wide = _box(hit, GLOW_REACH_PX), _box(hit, 2 * GLOW_REACH_PX)
        lit = hit[wide].view(np.uint8) * np.uint8(255)
        glow = cv2.max(lit, cv2.GaussianBlur(lit, (2 * GLOW_REACH_PX + 1,) * 2, GLOW_SIGMA_PX))[_inside(near, wide)]
        # x (1 - g) + 255 g = x + g (255 - x), in 8 bits: the glow g as a weight of 255.
        alpha = cv2.merge([glow, glow, glow])
        pixels = rgb[rows.start + near[0].start: rows.start + near[0].stop,
                     cols.start + near[1].start: cols.start + near[1].stop]  # a view: painted in place
        pixels[...] = cv2.add(pixels, cv2.multiply(cv2.bitwise_not(pixels), alpha, scale=1 / 255.0))
        return rgb

    return with_changes(s, depth_m=depth.astype(np.float32, copy=False)), paint


# -- calibration ------------------------------------------------------------------------------------

def _focal(s: Sample, percent: float, rng) -> Sample:
    K = s.K.copy()
    K[0, 0] *= 1 + percent / 100.0
    K[1, 1] *= 1 + percent / 100.0
    return with_changes(s, K=K)


def _principal_point(s: Sample, shift_px: float, rng) -> Sample:
    angle = rng.uniform(0, 2 * np.pi)
    K = s.K.copy()
    K[0, 2] += shift_px * np.cos(angle)
    K[1, 2] += shift_px * np.sin(angle)
    return with_changes(s, K=K)


def _colour_shift(rgb: np.ndarray, shift_px: float, rng) -> np.ndarray:
    angle = rng.uniform(0, 2 * np.pi)
    M = np.float32([[1, 0, shift_px * np.cos(angle)], [0, 1, shift_px * np.sin(angle)]])
    H, W = rgb.shape[:2]
    return cv2.warpAffine(rgb, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# -- lighting and colour ----------------------------------------------------------------------------

def _exposure(rgb: np.ndarray, stops: float, rng) -> np.ndarray:
    table = 255.0 * np.clip(_LINEAR * 2.0 ** stops, 0, 1) ** (1 / 2.2)
    return cv2.LUT(np.ascontiguousarray(rgb), _lut(table))


def _kelvin_rgb(kelvin: float) -> np.ndarray:
    """The colour of a black body at ``kelvin`` (Tanner Helland's fit of the CIE data), 0..1."""
    t = kelvin / 100.0
    r = 1.0 if t <= 66 else min(1.0, 1.292936186 * (t - 60) ** -0.1332047592)
    g = (0.3900815788 * np.log(t) - 0.6318414438) if t <= 66 else 1.129890861 * (t - 60) ** -0.0755148492
    b = 1.0 if t >= 66 else (0.0 if t <= 19 else 0.5432067891 * np.log(t - 10) - 1.1962540891)
    return np.clip(np.array([r, g, b], float), 1e-3, 1.0)


def _white_balance(rgb: np.ndarray, kelvin: float, rng) -> np.ndarray:
    """The scene lit at ``kelvin`` with the camera balanced for daylight (6,500 K)."""
    gains = _kelvin_rgb(kelvin) / _kelvin_rgb(6500.0)
    gains = gains / gains[1]
    table = 255.0 * np.clip(_LINEAR[:, None] * gains[None, :], 0, 1) ** (1 / 2.2)
    return cv2.LUT(np.ascontiguousarray(rgb), _lut(table))


FULL_WELL_E = 4000.0  # electrons at full scale, a small-pixel RGB sensor's
READ_NOISE_E = 3.0


def _low_light(rgb: np.ndarray, stops: float, rng) -> np.ndarray:
    """``stops`` less light, amplified back by the camera's gain: the same brightness with the
    shot noise (Poisson, as a normal) and read noise of 2^-stops fewer photons."""
    # One random byte per value picks the noise's quantile (as fast_normal does); the output for
    # every (level, byte) pair is a table of 256 x 256, so the image costs one draw and one lookup.
    bits = random_bytes(rng, rgb.size).reshape(rgb.shape)
    index = np.ascontiguousarray(rgb).astype(np.uint16)
    index <<= 8
    index |= bits
    return np.take(_low_light_table(float(stops)), index)


@functools.lru_cache(maxsize=8)
def _low_light_table(stops: float) -> np.ndarray:
    """(65536,) uint8: the noisy level of sRGB level L with noise byte b at index 256 L + b."""
    # Per level: the noise's sigma in linear light, carried to sRGB levels by the gamma's slope.
    photons = FULL_WELL_E * 2.0 ** -stops
    sigma_linear = np.sqrt(_LINEAR * photons + READ_NOISE_E ** 2) / photons
    slope = 255.0 / 2.2 * np.maximum(_LINEAR, 1e-4) ** (1 / 2.2 - 1)  # d(sRGB level) / d(linear)
    sigma_level = np.minimum(sigma_linear * slope, 255.0).astype(np.float32)
    noisy = sigma_level[:, None] * normal_quantiles()[None, :] + np.arange(256, dtype=np.float32)[:, None]
    return np.clip(noisy, 0, 255).astype(np.uint8).reshape(-1)


def _motion_blur(rgb: np.ndarray, length_px: int, rng) -> np.ndarray:
    """The colour camera moving ``length_px`` during its exposure (the depth camera's global
    shutter is taken as sharp)."""
    return cv2.filter2D(rgb, -1, line_kernel(length_px, rng.uniform(0, 180)), borderType=cv2.BORDER_REPLICATE)


def line_kernel(length_px: int, angle_deg: float, samples_per_px: int = 8) -> np.ndarray:
    """The point spread of a camera moving ``length_px`` pixels along ``angle_deg`` (from the image's
    x axis, counter-clockwise as seen) during the exposure: a line of that length through the
    centre, each pixel weighted by the share of the line in it (the line sampled
    ``samples_per_px`` times a pixel), cropped to the pixels it touches. Cropped, its box is at
    most half the square of its length, so OpenCV's ``filter2D`` convolves it directly, over the
    line's pixels alone, up to 13 px at any angle (it moves to a DFT at about 11 x 11
    coefficients): 1.0 ms at 9 px on a 640x480 image, against 2.2-2.5 ms for the rotated,
    bilinear kernel this replaced."""
    n = int(length_px) * samples_per_px
    along = (np.arange(n) + 0.5) / n * length_px - length_px / 2  # px from the centre, symmetric
    theta = np.radians(angle_deg)
    dx, dy = np.round(along * np.cos(theta)).astype(int), np.round(-along * np.sin(theta)).astype(int)
    rx, ry = int(np.abs(dx).max()), int(np.abs(dy).max())
    kernel = np.zeros((2 * ry + 1, 2 * rx + 1), np.float32)
    np.add.at(kernel, (dy + ry, dx + rx), 1.0)
    return kernel / kernel.sum()


# -- occlusion --------------------------------------------------------------------------------------

OCCLUDER_GAP_M = 0.02  # the occluder's plate is this far in front of the nearest surface it covers


def _occlusion(s: Sample, fraction: float, rng) -> tuple[Sample, Paint | None]:
    """A flat plate entering from a random side covers ``fraction`` of the target's visible pixels
    (those with a depth): its pixels take the plate's depth (in front of everything it covers), a
    grey texture, and the background label. Computed on the target's box (a margin around it)."""
    target_all = (s.labels == s.part_label(s.target)) & (s.depth_m > 0)
    if not target_all.any():
        return s, None
    vs, us = np.nonzero(target_all)
    angle = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(angle), np.sin(angle)])
    cut = np.quantile(us * d[0] + vs * d[1], fraction)
    n_wanted = int(round(fraction * len(us)))
    H, W = s.depth_m.shape
    margin = 0.25 * max(us.max() - us.min(), vs.max() - vs.min()) + 4
    rows = slice(max(int(vs.min() - margin), 0), min(int(vs.max() + margin) + 1, H))
    cols = slice(max(int(us.min() - margin), 0), min(int(us.max() + margin) + 1, W))
    target = target_all[rows, cols]
    proj = np.arange(cols.start, cols.stop)[None, :] * d[0] + np.arange(rows.start, rows.stop)[:, None] * d[1]
    # The half-plane's edge at the target's ``fraction`` quantile; ties on that line decide by order.
    region = proj < cut
    need = n_wanted - int((region & target).sum())
    if need > 0:
        region.reshape(-1)[np.flatnonzero(((proj == cut) & target).reshape(-1))[:need]] = True
    box_depth = s.depth_m[rows, cols]
    covered = box_depth[region]
    plate = float(covered[covered > 0].min()) - OCCLUDER_GAP_M if (covered > 0).any() else float(box_depth[target].min())
    depth = s.depth_m.copy()
    depth[rows, cols][region] = np.float32(max(plate, 0.05))
    labels = s.labels.copy()
    labels[rows, cols][region] = 0

    def paint(rgb: np.ndarray) -> np.ndarray:
        grey = np.clip(120 + 12 * fast_normal(rng, (int(region.sum()),)), 0, 255).astype(np.uint8)
        rgb[rows, cols][region] = grey[:, None]
        return rgb

    return with_changes(s, depth_m=depth, labels=labels), paint


# -- the registry -----------------------------------------------------------------------------------

CORRUPTIONS: dict[str, Corruption] = {c.name: c for c in (
    Corruption("depth_noise", "depth sensor", (0.5, 1.0, 2.0, 3.0, 6.0), "mm",
               "axial Gaussian noise of sigma {level} mm at 0.5 m, growing with z^2 (a D435 has about 1 mm)",
               measure=_depth_only(_depth_noise)),
    Corruption("edge_dropout", "depth sensor", (1, 2, 3, 4, 6), "px",
               "no depth within {level} px of a depth discontinuity (a jump > 1 cm + 2 % of z)", measure=_depth_only(_edge_dropout)),
    Corruption("flying_pixels", "depth sensor", (0.2, 0.4, 0.6, 0.8, 1.0), "",
               "{level:.0%} of the pixels within 2 px of a depth jump (> 1 cm + 2 % of z) take a depth between its near "
               "and far side (not beside a hole: one surface there)",
               measure=_depth_only(_flying_pixels)),
    Corruption("holes_random", "depth sensor", (0.02, 0.05, 0.10, 0.20, 0.35), "",
               "{level:.0%} of the pixels lose their depth at random", measure=_depth_only(_holes_random)),
    Corruption("holes_blobs", "depth sensor", (0.02, 0.05, 0.10, 0.15, 0.25), "",
               "blobs of missing depth about 24 px across cover {level:.0%} of the image", measure=_depth_only(_holes_blobs)),
    Corruption("disparity_steps", "depth sensor", (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0), "px",
               "stereo disparity (50 mm baseline) rounded to {level:g} px: depth steps of "
               "z^2 x {level:g} / (f x 0.05 m), e.g. {level_mm_500:.1f} mm at 0.5 m for f = 500 px", measure=_depth_only(_disparity_steps)),
    Corruption("depth_scale", "depth sensor", (0.5, 1.0, 2.0, 3.0, 5.0), "%",
               "every depth {level:g} % too far (a scale error)", measure=_depth_only(_depth_scale)),
    Corruption("specular", "reflections", (0.03, 0.06, 0.10, 0.15, 0.22), "",
               "highlights on {level:.0%} of the parts' pixels where they face the camera: no depth in their core, "
               "1-3 cm too far at their rim, saturated colour", measure=_specular, needs=("colour",)),
    Corruption("focal_length", "calibration", (1.0, 2.0, 3.0, 5.0, 8.0), "%",
               "the method is given fx and fy {level:g} % too large (the images are unchanged)", measure=_depth_only(_focal)),
    Corruption("principal_point", "calibration", (2.0, 4.0, 8.0, 12.0, 20.0), "px",
               "the method is given a principal point {level:g} px off, in a random direction", measure=_depth_only(_principal_point)),
    Corruption("colour_registration", "calibration", (1.0, 2.0, 4.0, 6.0, 10.0), "px",
               "the colour image {level:g} px out of registration with the depth, in a random direction",
               colour=_colour_shift, needs=("colour",)),
    Corruption("darker", "lighting and colour", (-0.5, -1.0, -1.5, -2.0, -2.5), "EV",
               "exposure {level:+g} EV (clipped)", colour=_exposure, needs=("colour",)),
    Corruption("brighter", "lighting and colour", (0.5, 1.0, 1.5, 2.0, 2.5), "EV",
               "exposure {level:+g} EV (highlights clip at white)", colour=_exposure, needs=("colour",)),
    Corruption("white_balance", "lighting and colour", (4500.0, 3800.0, 3200.0, 2700.0, 2200.0), "K",
               "light of {level:.0f} K with the camera balanced for 6,500 K daylight", colour=_white_balance, needs=("colour",)),
    Corruption("low_light", "lighting and colour", (1.0, 2.0, 3.0, 4.0, 5.0), "stops",
               "{level:g} stops less light, gained back: shot and read noise of a 4,000 e- sensor", colour=_low_light,
               needs=("colour",), draws_bytes_first=True),
    Corruption("motion_blur", "lighting and colour", (3, 5, 9, 13, 19), "px",
               "the colour image blurred along a random direction over {level} px (camera motion)", colour=_motion_blur,
               needs=("colour",)),
    Corruption("occlusion", "occlusion", (0.10, 0.20, 0.30, 0.45, 0.60), "",
               "a flat plate 2 cm in front covers {level:.0%} of the target's visible pixels (labelled background there)",
               measure=_occlusion, needs=("target",)),
)}
FAMILIES = tuple(dict.fromkeys(c.family for c in CORRUPTIONS.values()))


def describe_level(c: Corruption, severity: int) -> str:
    """What severity ``severity`` of ``c`` means, in its units."""
    level = c.level(severity)
    extra = {"level_mm_500": REFERENCE_DEPTH_M ** 2 * level / (500 * STEREO_BASELINE_M) * 1000} \
        if c.name == "disparity_steps" else {}
    return c.describe.format(level=level, unit=c.unit, **extra)


def level_label(c: Corruption, severity: int) -> str:
    """The level of ``severity`` alone, with its unit: '0.5 mm', '20%', '1/16 px', '-1.5 EV'."""
    level = c.level(severity)
    if c.name == "disparity_steps":
        step_mm = REFERENCE_DEPTH_M ** 2 * level / (500 * STEREO_BASELINE_M) * 1000
        text = f"1/{round(1 / level)} px" if level < 1 else f"{level:g} px"
        return f"{text} ({step_mm:.1f} mm steps at 0.5 m, f = 500 px)"
    if c.unit == "":
        return f"{level:.0%}"
    if c.unit == "EV":
        return f"{level:+g} EV"
    if c.unit == "K":
        return f"{level:,.0f} K"
    return f"{level:g} {c.unit}"


def summary_line(c: Corruption) -> str:
    """What the corruption does with X for its level, then every severity's level."""
    what = re.sub(r"\{level[^}]*\}", "X", c.describe.split(", e.g.")[0])
    return f"{what}; X = " + ", ".join(f"{s}: {level_label(c, s)}" for s in SEVERITIES)


def get_corruption(name: str) -> Corruption:
    try:
        return CORRUPTIONS[name]
    except KeyError:
        raise CorruptionError(f"unknown corruption {name!r}; choose from {', '.join(CORRUPTIONS)} "
                              "(pvra-viz robustness --list says what each does)") from None


def check_severity(severity: int) -> int:
    if isinstance(severity, bool) or not isinstance(severity, (int, np.integer)) or not 0 <= int(severity) <= 5:
        raise CorruptionError(f"severity {severity!r}: choose 0 (clean) or 1 .. 5")
    return int(severity)


def missing_input(c: Corruption, sample: Sample) -> str | None:
    """What ``sample`` lacks that ``c`` needs (None: nothing)."""
    if "colour" in c.needs and not has_colour(sample.rgb):
        return f"{c.name} needs a colour image, and {sample.source} has none (a constant image)"
    return None  # "target": an occluder over a target that is not visible changes nothing (the sample stays clean)


def has_colour(rgb: np.ndarray | None) -> bool:
    """An (H, W, 3) image that is not one constant value (a depth camera's placeholder)."""
    if rgb is None or rgb.ndim != 3:
        return False
    flat = rgb.reshape(-1)
    sparse = flat[::101]  # almost always settles it without a pass over the image
    return bool(sparse.min() != sparse.max() or flat.min() != flat.max())


def corrupt(sample: Sample, name: str, severity: int, seed: int = 0) -> Sample:
    """``sample`` read through corruption ``name`` at ``severity`` (0: the sample itself)."""
    c = get_corruption(name)
    severity = check_severity(severity)
    if severity == 0:
        return sample
    missing = missing_input(c, sample)
    if missing is not None:
        raise CorruptionError(missing)
    out = c.apply(sample, c.level(severity), sample_rng(sample.id, name, severity, seed))
    out.extras = {**sample.extras, "corruption": {"name": name, "severity": severity, "seed": seed}}
    return out
