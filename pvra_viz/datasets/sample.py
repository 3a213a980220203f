"""The sample model: one RGB-D frame of one assembly step, its role labels and its point cloud.

Frames: depth, intrinsics and every ``T_cam_part`` are in the camera's *optical* frame
(OpenCV: +X right, +Y down, +Z forward), metres. ``labels`` holds, per pixel, 0 for background
(table, distractors, anything not in the kit) or ``1 + index into kit.order`` of the part seen there.
PVRA's three classes follow from the step: the target, the base, and everything else.

This module also defines the :class:`Dataset` interface both readers implement.
"""

from __future__ import annotations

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
    normals: np.ndarray  # (N, 3) float32, unit, pointing towards the camera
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
        lut = np.full(max(256, len(self.kit.order) + 1), ROLE_BACKGROUND, np.uint8)
        lut[self.part_label(self.target)] = ROLE_TARGET
        lut[self.part_label(self.base)] = ROLE_BASE
        return lut

    def roles(self) -> np.ndarray:
        """(H, W) uint8 ROLE_* per pixel: the step's target, its base, or background."""
        return self._role_lut()[self.labels]

    def point_cloud(self, n_points: int | None = None, seed: int = 0) -> PointCloud:
        """Back-project the pixels with a depth: all of them (``n_points=None``) or ``n_points`` drawn
        at random (seeded; with replacement only when fewer valid pixels exist, as PVN3D pads).

        Normals come from the depth image (central differences, one-sided at depth edges) and
        point towards the camera. A frame with no valid depth gives an empty cloud.
        """
        H, W = self.depth_m.shape
        z_img = np.ascontiguousarray(self.depth_m, dtype=np.float32)
        z_flat = z_img.reshape(-1)
        idx = np.flatnonzero(z_flat > 0)  # NaN compares False: NaN and inf-free by construction of readers
        if n_points is not None:
            if n_points < 0:
                raise ValueError(f"n_points must be >= 0, got {n_points}")
            if idx.size == 0 or n_points == 0:
                return PointCloud.empty()
            rng = np.random.default_rng(seed)
            if idx.size >= n_points:
                pick = np.sort(rng.choice(idx.size, n_points, replace=False))
            else:
                pick = np.sort(rng.choice(idx.size, n_points, replace=True))
            idx = idx[pick]
        if idx.size == 0:
            return PointCloud.empty()
        v, u = np.divmod(idx, W)
        z = z_flat[idx]
        xyz = backproject(self.K, u, v, z)
        normals = depth_normals(z_img, self.K, u, v, z)
        labels = self.labels.reshape(-1)[idx]
        part = labels.astype(np.int16) - 1
        role = self._role_lut()[labels]
        rgb = self.rgb.reshape(-1, 3)[idx]
        return PointCloud(xyz, rgb, normals, role, part, idx.astype(np.int64))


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
    ``rel_jump * z`` of the centre (else the one-sided difference is used, or none).
    """
    H, W = depth.shape
    flat = depth.reshape(-1)
    i = v.astype(np.int64) * W + u
    thr = z * np.float32(rel_jump)

    def neighbour(offset: int, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zn = flat[np.where(ok, i + offset, i)]
        good = ok & (zn > 0) & (np.abs(zn - z) < thr)
        return zn, good

    zl, gl = neighbour(-1, u > 0)
    zr, gr = neighbour(1, u < W - 1)
    zu_, gu = neighbour(-W, v > 0)
    zd, gd = neighbour(W, v < H - 1)
    z_u = np.where(gl & gr, (zr - zl) * np.float32(0.5), np.where(gr, zr - z, np.where(gl, z - zl, 0))).astype(np.float32)
    z_v = np.where(gu & gd, (zd - zu_) * np.float32(0.5), np.where(gd, zd - z, np.where(gu, z - zu_, 0))).astype(np.float32)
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

    @abstractmethod
    def count(self, step: int) -> int:
        """Number of samples of a step (0 for a step the dataset does not have)."""

    @abstractmethod
    def sample(self, step: int, index: int) -> Sample:
        """Read one sample. Raises SampleError (and nothing else) for bad or missing files."""

    @abstractmethod
    def global_id(self, step: int, index: int) -> str:
        """The stable id of a sample (unchanged when other samples are added or removed)."""

    @abstractmethod
    def locate(self, global_id: str) -> tuple[int, int]:
        """(step, index) of a global id; KeyError with a clear message if unknown."""

    def __len__(self) -> int:
        return sum(self.count(s) for s in self.steps)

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
