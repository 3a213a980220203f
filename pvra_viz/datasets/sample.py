"""The sample model: one RGB-D frame of one assembly step, its role labels and its point cloud.

Frames: depth, intrinsics and every ``T_cam_part`` are in the camera's *optical* frame
(OpenCV: +X right, +Y down, +Z forward), metres. ``labels`` holds, per pixel, 0 for background
(table, distractors, anything not in the kit) or ``1 + index into kit.order`` of the part seen there.
PVRA's three classes follow from the step: the target, the base, and everything else.

This module also defines the :class:`Dataset` interface both readers implement.
"""

from __future__ import annotations

import re

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from pvra_viz.kits.spec import Kit, Step
from pvra_viz.roles import ROLE_BACKGROUND, ROLE_BASE, ROLE_TARGET


class SampleError(Exception):
    """One sample cannot be read; the message names the file (and field or line) at fault."""


class DatasetError(Exception):
    """A folder that is not a dataset of the expected layout; the message says what was expected."""


@dataclass
class PointCloud:
    """Back-projected pixels. All arrays have the same length N."""

    xyz: np.ndarray  # (N, 3) float32, metres, optical camera frame
    rgb: np.ndarray  # (N, 3) uint8
    normals: np.ndarray | None  # (N, 3) float32, unit, pointing towards the camera; None if not asked for
    role: np.ndarray  # (N,) uint8 ROLE_*
    part: np.ndarray  # (N,) int16 index into kit.order, -1 = background / table / distractor
    pixel: np.ndarray  # (N,) int64 flat pixel index v * W + u

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @staticmethod
    def empty() -> "PointCloud":
        return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32),
                          np.zeros(0, np.uint8), np.zeros(0, np.int16), np.zeros(0, np.int64))


@dataclass(eq=False)
class Sample:
    id: str  # stable global id: "stage_2/17" (6DAPose) or "000002/000017" (BOP)
    step: int  # 1 .. kit.n_steps
    index: int  # index within its step
    kit: Kit
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = no measurement
    K: np.ndarray  # (3, 3) float64
    T_cam_part: dict[str, np.ndarray]  # 4x4, metres, optical frame, every kit part present in the scene
    labels: np.ndarray  # (H, W) uint8: 0 = background, 1 + index into kit.order
    source: str  # where it was read from, for messages
    T_world_cam: np.ndarray | None = None  # the optical frame in the dataset's world frame, where the layout has it
    extras: dict = field(default_factory=dict)  # layout-specific values (e.g. the 6DAPose body-frame camera pose)

    @property
    def step_info(self) -> Step:
        return self.kit.step(self.step)

    @property
    def target(self) -> str:
        return self.kit.step(self.step).target

    @property
    def base(self) -> str:
        return self.kit.step(self.step).base

    @property
    def height(self) -> int:
        return int(self.depth_m.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth_m.shape[1])

    def part_label(self, part: str) -> int:
        """The value ``labels`` takes on the pixels of ``part``."""
        return self.kit.order.index(part) + 1

    def mask(self, part: str) -> np.ndarray:
        """(H, W) bool: the pixels labelled as ``part`` (whether or not they have a depth)."""
        return self.labels == self.part_label(part)

    def _role_lut(self) -> np.ndarray:
        return role_lut(self.kit, self.step)

    def roles(self) -> np.ndarray:
        """(H, W) uint8 ROLE_* per pixel: the step's target, its base, or background."""
        return self._role_lut()[self.labels]

    def point_cloud(self, n_points: int | None = None, seed: int = 0, normals: bool = True,
                    background_grid_points: int | None = None) -> PointCloud:
        """Back-project the pixels with a depth: all of them (``n_points=None``) or ``n_points`` drawn
        at random (seeded; with replacement only when fewer valid pixels exist, as PVN3D pads).

        ``background_grid_points``: a display's thinning. The background (pixels neither target nor
        base) keeps only the pixels of every s-th row and column, s the smallest stride whose grid
        of the whole image has at most that many pixels (:func:`grid_stride`); the target's and the
        base's pixels all stay. Even over the image, where a random draw leaves holes and clumps.

        Normals come from the depth image (central differences, one-sided at depth edges) and
        point towards the camera (``normals=False``: None, for a display). A frame with no valid
        depth gives an empty cloud.
        """
        return cloud_geometry(self.depth_m, self.K, self.labels, self._role_lut(), n_points, seed,
                              normals, background_grid_points).finish(self.rgb)


def role_lut(kit, step: int) -> np.ndarray:
    """ROLE_* indexed by label value (0 = background, 1 + index into kit.order) at a step."""
    st = kit.step(step)
    lut = np.full(max(256, len(kit.order) + 1), ROLE_BACKGROUND, np.uint8)
    lut[kit.order.index(st.target) + 1] = ROLE_TARGET
    lut[kit.order.index(st.base) + 1] = ROLE_BASE
    return lut


@dataclass
class CloudGeometry:
    """A point cloud without its colours: what depth, K and labels give (readers compute it while
    the RGB image is still being decoded, then :meth:`finish` it)."""

    idx: np.ndarray
    xyz: np.ndarray
    normals: np.ndarray | None
    role: np.ndarray
    part: np.ndarray

    def finish(self, rgb: np.ndarray) -> PointCloud:
        if self.idx.size == 0:
            e = PointCloud.empty()
            return e if self.normals is not None else PointCloud(e.xyz, e.rgb, None, e.role, e.part, e.pixel)
        colours = np.take(rgb.reshape(-1, 3), self.idx, axis=0)
        return PointCloud(self.xyz, colours, self.normals, self.role, self.part, self.idx)


def parts_band(labels: np.ndarray, lut: np.ndarray, margin_px: int) -> np.ndarray:
    """(H, W) bool: the pixels of the step's target and base (``lut``, role_lut's) and those within
    ``margin_px`` of them."""
    import cv2

    parts = (lut[labels] != ROLE_BACKGROUND).astype(np.uint8)
    if margin_px <= 0:
        return parts.astype(bool)
    return cv2.dilate(parts, np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)).astype(bool)


def grid_stride(height: int, width: int, max_points: int) -> int:
    """The smallest stride s >= 1 such that every s-th row and column of a height x width image
    (the pixels (v, u) with v % s == 0 and u % s == 0) are at most ``max_points`` pixels."""
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    s = 1
    while -(-height // s) * -(-width // s) > max_points:
        s += 1
    return s


def cloud_geometry(depth: np.ndarray, K: np.ndarray, labels: np.ndarray, lut: np.ndarray,
                   n_points: int | None = None, seed: int = 0, normals: bool = True,
                   background_grid_points: int | None = None) -> CloudGeometry:
    """Everything of :meth:`Sample.point_cloud` but the colours. ``normals=False`` skips them
    (``normals`` is then None): a display needs none, and they are a third of the work."""
    H, W = depth.shape
    z_img = np.ascontiguousarray(depth, dtype=np.float32)
    z_flat = z_img.reshape(-1)
    if background_grid_points is not None and (s := grid_stride(H, W, background_grid_points)) > 1:
        # The step's target and base and a band of s pixels around them: every pixel (a display
        # draws the grid's points s times larger; next to a part they would cover its edge).
        keep = parts_band(labels, lut, s)
        keep[::s, ::s] = True
        idx = np.flatnonzero((z_img > 0) & keep)
    else:
        idx = np.flatnonzero(z_flat > 0)  # readers never give NaN or inf
    if n_points is not None:
        if n_points < 0:
            raise ValueError(f"n_points must be >= 0, got {n_points}")
        if n_points == 0 or idx.size == 0:
            idx = idx[:0]
        else:
            rng = np.random.default_rng(seed)
            pick = rng.choice(idx.size, n_points, replace=idx.size < n_points)
            idx = idx[np.sort(pick)]
    if idx.size == 0:
        e = PointCloud.empty()
        return CloudGeometry(e.pixel, e.xyz, e.normals if normals else None, e.role, e.part)
    n = None
    if idx.size > (H * W) // 8 and float(K[0, 1]) == 0.0:
        if normals:
            xyz, n = _dense_cloud(z_img, K, idx)
        else:
            xyz = _dense_xyz(z_img, K, idx)
    else:
        v, u = np.divmod(idx, W)
        z = z_flat[idx]
        xyz = backproject(K, u, v, z)
        if normals:
            n = depth_normals(z_img, K, u, v, z)
    lab = np.take(labels.reshape(-1), idx)
    return CloudGeometry(idx.astype(np.int64, copy=False), xyz, n, np.take(lut, lab), lab.astype(np.int16) - 1)


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _separable_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """((u - cx) / fx per column, (v - cy) / fy per row), float32, cached."""
    key = (np.asarray(K, float).tobytes(), width, height)
    hit = _RAY_CACHE.get(key)
    if hit is None:
        xn = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
        yn = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        hit = _RAY_CACHE[key] = (xn, yn)
    return hit


def _ray_images(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat (H*W,) float32 images of (u - cx) / fx and (v - cy) / fy, cached."""
    key = ("img", np.asarray(K, float).tobytes(), width, height)
    hit = _RAY_CACHE.get(key)
    if hit is None:
        xn, yn = _separable_rays(K, width, height)
        hit = (np.ascontiguousarray(np.broadcast_to(xn[None, :], (height, width))).reshape(-1),
               np.ascontiguousarray(np.broadcast_to(yn[:, None], (height, width))).reshape(-1))
        _RAY_CACHE[key] = hit
    return hit


_ONE_OVER_COUNT = np.array([0.0, 1.0, 0.5], np.float32)  # weight of a difference by how many neighbours count
_ONE_OVER_COUNT_LUT = np.zeros((256, 1), np.float32)
_ONE_OVER_COUNT_LUT[:3, 0] = _ONE_OVER_COUNT


class _Scratch(threading.local):
    """Per-thread reusable image buffers: allocating a dozen fresh multi-MB temporaries per frame
    costs more in page faults than the arithmetic itself."""

    def __init__(self):
        self.shape = None
        self.bufs: dict[str, np.ndarray] = {}

    def get(self, shape: tuple[int, ...], names: str, dtype=np.float32) -> list[np.ndarray]:
        out = []
        for name in names.split():
            key = f"{name}:{np.dtype(dtype).str}:{shape}"
            buf = self.bufs.get(key)
            if buf is None:
                if len(self.bufs) > 64:
                    self.bufs.clear()
                buf = self.bufs[key] = np.empty(shape, dtype)
            out.append(buf)
        return out


_SCRATCH = _Scratch()


def _depth_derivatives(z: np.ndarray, rel_jump: float, scratch: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(dz/du, dz/dv) images, central where both neighbours count, one-sided where one does, 0 else.

    A neighbour counts if its depth is within ``rel_jump * z``; one without depth (0) differs by z,
    so it never counts (nor does anything around a pixel without depth: thr = 0). With ``scratch``
    the results live in per-thread buffers, overwritten by the next call."""
    import cv2

    H, W = z.shape
    if scratch:
        (zp,) = _SCRATCH.get((H + 2, W + 2), "zp")
        thr, da, db, tmp, w, d_u, d_v = _SCRATCH.get((H, W), "thr da db tmp w du dv")
        fa, fb = _SCRATCH.get((H, W), "fa fb", np.bool_)
        (cnt,) = _SCRATCH.get((H, W), "cnt", np.uint8)
        cv2.copyMakeBorder(z, 1, 1, 1, 1, cv2.BORDER_CONSTANT, dst=zp, value=0)
    else:
        zp = cv2.copyMakeBorder(z, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)  # outside the image = no depth
        thr, da, db, tmp, w, d_u, d_v = (np.empty((H, W), np.float32) for _ in range(7))
        fa, fb = np.empty((H, W), np.bool_), np.empty((H, W), np.bool_)
        cnt = np.empty((H, W), np.uint8)
    np.multiply(z, np.float32(rel_jump), out=thr)

    def derivative(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
        np.subtract(z, a, out=da)
        np.subtract(b, z, out=db)
        np.less(np.abs(da, out=tmp), thr, out=fa)
        np.less(np.abs(db, out=tmp), thr, out=fb)
        np.add(fa.view(np.uint8), fb.view(np.uint8), out=cnt)
        cv2.LUT(cnt, _ONE_OVER_COUNT_LUT, dst=w)
        np.multiply(da, fa, out=da)
        np.multiply(db, fb, out=db)
        np.add(da, db, out=out)
        return np.multiply(out, w, out=out)

    return derivative(zp[1:-1, :-2], zp[1:-1, 2:], d_u), derivative(zp[:-2, 1:-1], zp[2:, 1:-1], d_v)


def _dense_cloud(z: np.ndarray, K: np.ndarray, idx: np.ndarray, rel_jump: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
    """xyz and normals (N, 3) at flat pixel indices idx covering much of the image (no skew):
    whole-image arithmetic into per-thread buffers, then one row gather per output."""
    import cv2

    H, W = z.shape
    xi, yi = _ray_images(K, W, H)
    xi, yi = xi.reshape(H, W), yi.reshape(H, W)
    x, y, nx, ny, nz, t = _SCRATCH.get((H, W), "x y nx ny nz t")
    xyz_img, n_img = _SCRATCH.get((H, W, 3), "xyz n")
    cv2.merge([np.multiply(xi, z, out=x), np.multiply(yi, z, out=y), z], dst=xyz_img)
    d_u, d_v = _depth_derivatives(z, rel_jump, scratch=True)
    # (fx z_u, fy z_v, -(z + (u - cx) z_u + (v - cy) z_v)), with u - cx = fx xn and v - cy = fy yn.
    np.multiply(d_u, np.float32(K[0, 0]), out=nx)
    np.multiply(d_v, np.float32(K[1, 1]), out=ny)
    np.multiply(xi, nx, out=nz)
    np.add(nz, np.multiply(yi, ny, out=t), out=nz)
    np.add(nz, z, out=nz)
    np.negative(nz, out=nz)
    np.multiply(nx, nx, out=t)
    np.add(t, np.multiply(ny, ny, out=x), out=t)
    np.add(t, np.multiply(nz, nz, out=x), out=t)
    np.sqrt(t, out=t)
    np.maximum(t, np.float32(1e-30), out=t)
    np.divide(np.float32(1), t, out=t)
    cv2.merge([np.multiply(nx, t, out=nx), np.multiply(ny, t, out=ny), np.multiply(nz, t, out=nz)], dst=n_img)
    return (np.take(xyz_img.reshape(-1, 3), idx, axis=0), np.take(n_img.reshape(-1, 3), idx, axis=0))


def _dense_xyz(z: np.ndarray, K: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The xyz of :func:`_dense_cloud` alone (the same float32 products, so the same values)."""
    import cv2

    H, W = z.shape
    xi, yi = _ray_images(K, W, H)
    x, y = _SCRATCH.get((H, W), "x y")
    (xyz_img,) = _SCRATCH.get((H, W, 3), "xyz")
    cv2.merge([np.multiply(xi.reshape(H, W), z, out=x), np.multiply(yi.reshape(H, W), z, out=y), z], dst=xyz_img)
    return np.take(xyz_img.reshape(-1, 3), idx, axis=0)


def xyz_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 optical-frame point of every pixel (camera without skew)."""
    import cv2

    H, W = depth.shape
    xn, yn = _separable_rays(K, W, H)
    return cv2.merge([depth * xn[None, :], depth * yn[:, None], depth])


def normal_image(depth: np.ndarray, K: np.ndarray, rel_jump: float = 0.025) -> np.ndarray:
    """(H, W, 3) float32 unit normals of a depth image, facing the camera (see :func:`depth_normals`
    for the formula and the neighbour rule); (0, 0, -1) where a pixel has no usable neighbour."""
    import cv2

    H, W = depth.shape
    z = np.ascontiguousarray(depth, dtype=np.float32)
    z_u, z_v = _depth_derivatives(z, rel_jump)
    fx, fy, cx, cy = (np.float32(K[0, 0]), np.float32(K[1, 1]), np.float32(K[0, 2]), np.float32(K[1, 2]))
    uu = (np.arange(W, dtype=np.float32) - cx)[None, :]
    vv = (np.arange(H, dtype=np.float32) - cy)[:, None]
    nx = fx * z_u
    ny = fy * z_v
    nz = -(z + uu * z_u + vv * z_v)
    inv = np.float32(1) / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), np.float32(1e-12))
    return cv2.merge([nx * inv, ny * inv, nz * inv])


def facing_at(z: np.ndarray, K: np.ndarray, idx: np.ndarray, rel_jump: float = 0.025) -> np.ndarray:
    """How much the surface faces the camera at flat pixel indices ``idx`` of depth image ``z``: the
    cosine between the normal of :func:`normal_image` and the pixel's ray (1: straight at the
    camera). The same float32 arithmetic on the pixels asked for alone, so the same values at a
    fraction of the cost of the whole image's normals."""
    import cv2

    H, W = z.shape
    padded = cv2.copyMakeBorder(z, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)  # outside = no depth
    flat = padded.reshape(-1)
    r, c = np.divmod(idx, W)
    p = (r + 1) * (W + 2) + (c + 1)
    zc = flat[p]
    thr = zc * np.float32(rel_jump)

    def derivative(before: np.ndarray, after: np.ndarray) -> np.ndarray:
        # normal_image's rule: central where both neighbours are within rel_jump * z, one-sided
        # where one is, 0 where none is.
        da, db = zc - before, after - zc
        fa, fb = np.abs(da) < thr, np.abs(db) < thr
        return (da * fa + db * fb) * _ONE_OVER_COUNT[fa.view(np.uint8) + fb.view(np.uint8)]

    z_u = derivative(flat[p - 1], flat[p + 1])
    z_v = derivative(flat[p - (W + 2)], flat[p + (W + 2)])
    fx, fy, cx, cy = (np.float32(K[0, 0]), np.float32(K[1, 1]), np.float32(K[0, 2]), np.float32(K[1, 2]))
    uu, vv = c.astype(np.float32) - cx, r.astype(np.float32) - cy
    nx, ny = fx * z_u, fy * z_v
    nz = -(zc + uu * z_u + vv * z_v)
    inv = np.float32(1) / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), np.float32(1e-12))
    u, v = uu / fx, vv / fy
    norm = np.sqrt(u ** 2 + v ** 2 + 1)
    return -((nx * inv) * u + (ny * inv) * v + nz * inv) / norm


def backproject(K: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) float32 optical-frame points of pixels (u, v) (pixel centres at integers) at depth z."""
    fx, fy, cx, cy, s = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(K[0, 1])
    out = np.empty((z.size, 3), np.float32)
    yn = (v.astype(np.float32) - np.float32(cy)) * np.float32(1.0 / fy)
    xn = (u.astype(np.float32) - np.float32(cx)) * np.float32(1.0 / fx)
    if s != 0.0:
        xn -= yn * np.float32(s / fx)
    np.multiply(xn, z, out=out[:, 0])
    np.multiply(yn, z, out=out[:, 1])
    out[:, 2] = z
    return out


def depth_normals(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                  rel_jump: float = 0.025) -> np.ndarray:
    """Unit normals (N, 3) float32 at pixels (u, v) of a depth image, pointing towards the camera.

    With P(u, v) = z(u, v) K^-1 [u, v, 1], the cross product dP/du x dP/dv is proportional to
    ``(fx z_u, fy z_v, -(z + (u - cx) z_u + (v - cy) z_v))`` (no skew), whose dot product with P is
    ``-z^2 < 0``: it always faces the camera. A neighbour counts only if it has a depth within
    ``rel_jump * z`` of the centre: central differences where both count, one-sided where one
    does, none (a fronto-parallel normal) where neither does.
    """
    H, W = depth.shape
    flat = depth.reshape(-1)
    i = v.astype(np.int64) * W + u
    thr = z * np.float32(rel_jump)

    def diff(offset: int, inside: np.ndarray, sign: float) -> tuple[np.ndarray, np.ndarray]:
        zn = flat[np.where(inside, i + offset, i)]
        d = (zn - z) * np.float32(sign)
        good = inside & (np.abs(d) < thr)
        return d, good

    dl, gl = diff(-1, u > 0, -1.0)
    dr, gr = diff(1, u < W - 1, 1.0)
    du, gu = diff(-W, v > 0, -1.0)
    dd, gd = diff(W, v < H - 1, 1.0)
    z_u = (dr * gr + dl * gl) * _ONE_OVER_COUNT[gl.view(np.uint8) + gr.view(np.uint8)]
    z_v = (dd * gd + du * gu) * _ONE_OVER_COUNT[gu.view(np.uint8) + gd.view(np.uint8)]
    fx, fy, cx, cy = (np.float32(K[0, 0]), np.float32(K[1, 1]), np.float32(K[0, 2]), np.float32(K[1, 2]))
    n = np.empty((z.size, 3), np.float32)
    n[:, 0] = fx * z_u
    n[:, 1] = fy * z_v
    n[:, 2] = -(z + (u.astype(np.float32) - cx) * z_u + (v.astype(np.float32) - cy) * z_v)
    norm = np.sqrt(np.einsum("ij,ij->i", n, n))
    n /= np.maximum(norm, np.float32(1e-12))[:, None]
    return n


class Dataset(ABC):
    """A dataset of samples indexed by (step, index within the step). Indexing reads no images."""

    kit: Kit
    root: Path
    layout: str  # "6dapose" | "bop"
    steps: list[int]

    # A reader fills ``_groups`` (step -> an object with ``names``, the file numbers in order, and
    # ``position``, number -> index) and says how its ids look; ids and lookups are shared here.
    _groups: dict
    ID_FORMAT: str  # e.g. "stage_{step}/{name}"
    ID_RE: "re.Pattern[str]"  # two groups: step, name
    ID_EXAMPLE: str  # the expected form, for the error message
    LAYOUT_NAME: str  # "6DAPose" | "BOP"

    @property
    def location(self) -> Path:
        """The folder the samples are in (for messages)."""
        return self.root

    def count(self, step: int) -> int:
        """Number of samples of a step (0 for a step the dataset does not have)."""
        group = self._groups.get(step)
        return len(group.names) if group else 0

    def name(self, step: int, index: int) -> int:
        """The number of a sample in its file names."""
        self._check_index(step, index)
        return self._groups[step].names[index]

    def global_id(self, step: int, index: int) -> str:
        """The stable id of a sample (unchanged when other samples are added or removed)."""
        return self.ID_FORMAT.format(step=step, name=self.name(step, index))

    def locate(self, global_id: str) -> tuple[int, int]:
        """(step, index) of a global id; KeyError with a clear message if unknown."""
        m = self.ID_RE.match(str(global_id))
        if m is None:
            raise KeyError(f"{global_id!r} is not a {self.LAYOUT_NAME} sample id (expected {self.ID_EXAMPLE})")
        step, name = int(m.group(1)), int(m.group(2))
        group = self._groups.get(step)
        if group is None or name not in group.position:
            raise KeyError(f"no sample {global_id!r} in {self.location}")
        return step, group.position[name]

    def sample(self, step: int, index: int) -> Sample:
        """Read one sample. Raises SampleError (and nothing else) for bad or missing files."""
        return self._sample(step, index, None)[0]

    @abstractmethod
    def _sample(self, step: int, index: int,
                cloud: tuple[int | None, int, bool, int | None] | None,
                measured=None) -> tuple[Sample, PointCloud | None]:
        """Read one sample and, if ``cloud`` = (n_points, seed, normals, background_grid_points), its point
        cloud too (``cloud_geometry(depth, K, labels, lut, *cloud)``). ``measured(depth, K, labels) ->
        (depth, K, labels)``: applied to what was read before the back-projection and the sample are
        made (a corruption of the depth sensor or the calibration, still overlapping the RGB decode);
        its attribute ``colour`` (``rgb -> rgb`` or None), if it has one, is applied to the colour
        image on the thread that decodes it (a corruption of the colour alone)."""

    def __len__(self) -> int:
        return sum(self.count(s) for s in self.steps)

    def sample_with_cloud(self, step: int, index: int, n_points: int | None = None,
                          seed: int = 0, normals: bool = True,
                          background_grid_points: int | None = None) -> tuple[Sample, PointCloud]:
        """``sample(step, index)`` and its ``point_cloud(n_points, seed, normals, background_grid_points)``
        in one call; readers overlap the back-projection with the decoding of the RGB image (the
        same result, faster). ``normals=False``: the cloud's ``normals`` is None (a display path;
        the points are the same)."""
        return self._sample(step, index, (n_points, seed, normals, background_grid_points))

    def keys(self) -> Iterator[tuple[int, int]]:
        """Every (step, index), step by step."""
        for s in self.steps:
            for i in range(self.count(s)):
                yield s, i

    def _check_index(self, step: int, index: int) -> None:
        if step not in self.steps:
            raise IndexError(f"{self.root}: no step {step} (the dataset has steps {self.steps})")
        n = self.count(step)
        if not 0 <= index < n:
            raise IndexError(f"{self.root}: step {step} has {n} samples, index {index} is out of range")

    def __repr__(self) -> str:
        counts = ", ".join(f"{s}: {self.count(s)}" for s in self.steps)
        return f"<{type(self).__name__} {self.layout} {self.root} kit={self.kit.name!r} samples {{{counts}}}>"
