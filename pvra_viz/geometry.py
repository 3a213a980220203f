"""SE(3) helpers, rigid fits and oriented boxes. Metres everywhere; imports nothing of the project.

Naming: ``T_a_b`` is a 4x4 homogeneous transform that maps coordinates in frame b to
frame a, ``p_a = T_a_b @ p_b``. Composition reads left to right: ``T_a_c = T_a_b @ T_b_c``.
"""

from __future__ import annotations

import numpy as np

# PVN3D's corner order: index = 4*bx + 2*by + bz (b = 0 for min, 1 for max).
BOX_CORNER_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)])
# The 12 edges of a box in that corner order: pairs of corners differing in one bit.
BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (same units as t)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (T_b_a), exact for rotations."""
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a."""
    p_b = np.asarray(p_b, dtype=float)
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rotation_error(R: np.ndarray) -> float:
    """How far R is from a proper rotation: max |R^T R - I| entry, or inf if det < 0."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    if not np.all(np.isfinite(R)) or np.linalg.det(R) <= 0:
        return float("inf")
    return float(np.abs(R.T @ R - np.eye(3)).max())


def is_rotation(R: np.ndarray, tol: float = 1e-4) -> bool:
    """True for an orthonormal matrix with determinant +1 (within tol)."""
    return rotation_error(R) <= tol


def T_from_bop(R_rowmajor: list | np.ndarray, t_mm: list | np.ndarray) -> np.ndarray:
    """BOP pose (9 floats row-major, translation in mm) to a 4x4 transform in metres."""
    return make_T(np.asarray(R_rowmajor, dtype=float).reshape(3, 3), np.asarray(t_mm, dtype=float) / 1000.0)


def T_to_bop(T: np.ndarray) -> tuple[list[float], list[float]]:
    """4x4 transform in metres to BOP's (9 floats row-major, translation in mm)."""
    return [float(x) for x in T[:3, :3].reshape(-1)], [float(x) for x in T[:3, 3] * 1000.0]


def perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit vector ``a``."""
    b = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    return b / np.linalg.norm(b)


def rotation_about_axis(axis: np.ndarray, angle_rad: float, offset: np.ndarray | None = None) -> np.ndarray:
    """4x4 rotation by angle about an axis through ``offset`` (both in the same frame)."""
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * angle_rad).as_matrix()
    c = np.zeros(3) if offset is None else np.asarray(offset, dtype=float)
    return make_T(R, c - R @ c)


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform T_dst_src with dst ~ T @ src (no scale, reflection fixed)."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    H = (src - mu_s).T @ (dst - mu_d)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_T(R, mu_d - R @ mu_s)


def box_corners(bbox_min: np.ndarray, bbox_max: np.ndarray) -> np.ndarray:
    """The 8 corners of an axis-aligned box, (8, 3), in PVN3D's order (4*bx + 2*by + bz)."""
    lo, hi = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    return np.where(BOX_CORNER_BITS == 1, hi, lo)


def box_edge_segments(corners: np.ndarray) -> np.ndarray:
    """(12, 2, 3) line segments of a box given its 8 corners in PVN3D order."""
    return np.asarray(corners)[BOX_EDGES]


def dash_segments(segments: np.ndarray, dash_fraction: float = 0.55, n_dashes: int = 6) -> np.ndarray:
    """Cut (N, 2, 3) segments into (N * n_dashes, 2, 3) dashes; the first dash starts at the
    segment's start and the last ends at its end, so corners stay drawn."""
    a, b = segments[:, 0], segments[:, 1]
    gap_over_dash = (1 - dash_fraction) / dash_fraction
    dash = 1.0 / (n_dashes + (n_dashes - 1) * gap_over_dash)
    starts = np.arange(n_dashes) * dash * (1 + gap_over_dash)
    ends = starts + dash
    p0 = a[:, None] + (b - a)[:, None] * starts[None, :, None]
    p1 = a[:, None] + (b - a)[:, None] * ends[None, :, None]
    return np.stack([p0, p1], axis=2).reshape(-1, 2, 3)


def project_points(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) optical-frame points to (N, 2) pixel coordinates (u, v)."""
    p = np.asarray(p_cam, dtype=float) @ np.asarray(K, dtype=float).T
    return p[:, :2] / p[:, 2:3]


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation matrix, as viser wants it."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)[:3, :3]).as_quat()
    return np.array([w, x, y, z])


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    """An open3d RaycastingScene of one triangle mesh (exact ray hits, distances, closest points)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    return scene
