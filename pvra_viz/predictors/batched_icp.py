"""Vectorised point-to-plane ICP: many starting poses of one part refined at once in numpy.

CAD-ICP-PCA ranks tens of pose hypotheses and ``refine-X`` searches a symmetry period; one
open3d call per pose would cost more in call overhead than in arithmetic. :func:`batched_icp`
runs the Gauss-Newton steps of every pose together, with a Tukey kernel (as open3d's
estimation in the final refinement) and a voxel lookup for the nearest model point
(:class:`NearestGrid`) in place of KD-tree queries.

Units: metres. Frames: ``T_a_b`` maps coordinates in frame b into frame a. ICP moves the observed
points (camera frame) onto the model (part frame), so it works on ``T_model_cam``;
:func:`invert_batch` turns a batch of ``T_cam_model`` into those and back.
"""

from __future__ import annotations

import numpy as np

from pvra_viz.predictors.icp_types import ModelSample


def invert_batch(T: np.ndarray) -> np.ndarray:
    """Inverses of (H, 4, 4) rigid transforms."""
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("hij,hj->hi", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


class NearestGrid:
    """Nearest model point by voxel: every voxel of the model's box (plus a margin) stores the
    model point nearest its centre and that distance, so a query is an index computation and two
    lookups. The point found is within half a voxel diagonal of the nearest one, and so is the
    distance: enough to rank hypotheses, which would otherwise spend most of their time in
    KD-tree queries. A border of empty voxels (infinite distance) catches every point outside."""

    def __init__(self, points: np.ndarray, voxel_m: float, margin_m: float):
        from scipy.spatial import cKDTree

        self.points = points
        self.voxel = float(voxel_m)
        self.origin = points.min(0) - margin_m - self.voxel  # one border voxel below
        inner = np.maximum(np.ceil((points.max(0) + margin_m - points.min(0) + margin_m) / self.voxel), 1)
        self.shape = inner.astype(np.int64) + 2  # and one above
        axes = [self.origin[i] + (np.arange(self.shape[i]) + 0.5) * self.voxel for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        dist, index = cKDTree(points).query(centres)
        border = np.ones(tuple(self.shape), bool)
        border[1:-1, 1:-1, 1:-1] = False
        dist = dist.reshape(tuple(self.shape))
        dist[border] = np.inf
        self.dist = dist.reshape(-1).astype(np.float32)
        self.index = index.astype(np.int32)
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], np.int64)
        self.points32 = points.astype(np.float32)
        self.normals32: np.ndarray | None = None  # set by icp_pca.build_model_sample

    def query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of a near model point per query point (N, 3); inf outside the grid."""
        cell = np.floor((q - self.origin) * (1.0 / self.voxel)).astype(np.int64)
        np.clip(cell, 0, self.shape - 1, out=cell)
        flat = cell @ self.strides
        return self.dist[flat], self.index[flat]


def batched_icp(observed: np.ndarray, model: ModelSample, T_model_cam: np.ndarray, max_distance_m: float,
                iterations: int) -> np.ndarray:
    """Point-to-plane ICP of the observed points (camera frame) onto the model for H initial
    transforms at once, (H, 4, 4) -> (H, 4, 4); Tukey weights with k = max_distance_m, as the
    refinement's open3d estimation. Each step linearises the rotation (Gauss-Newton)."""
    from scipy.spatial.transform import Rotation

    T = np.array(T_model_cam, dtype=float)
    H, n = len(T), len(observed)
    k = np.float32(max_distance_m)
    obs = np.asarray(observed, np.float32)
    points, normals = model.grid.points32, model.grid.normals32
    J = np.empty((H, n, 6), np.float32)
    for _ in range(iterations):
        Rt = np.transpose(T[:, :3, :3], (0, 2, 1)).astype(np.float32)
        Q = obs @ Rt + T[:, None, :3, 3].astype(np.float32)  # (H, n, 3) in the model frame
        dist, idx = model.grid.query(Q.reshape(-1, 3))
        dist, idx = dist.reshape(H, n), idx.reshape(H, n)
        normal = normals[idx]
        r = ((Q - points[idx]) * normal).sum(-1)
        w = np.where((dist < k) & (np.abs(r) < k), np.square(1.0 - np.square(r / k)), np.float32(0))
        # d r / d (omega, v) for Q' = Q + omega x Q + v: (Q x normal, normal)
        J[..., 0] = Q[..., 1] * normal[..., 2] - Q[..., 2] * normal[..., 1]
        J[..., 1] = Q[..., 2] * normal[..., 0] - Q[..., 0] * normal[..., 2]
        J[..., 2] = Q[..., 0] * normal[..., 1] - Q[..., 1] * normal[..., 0]
        J[..., 3:] = normal
        Jw = J * w[..., None]
        A = (np.transpose(Jw, (0, 2, 1)) @ J).astype(np.float64)
        b = -(np.transpose(Jw, (0, 2, 1)) @ r[..., None])[..., 0].astype(np.float64)
        ok = ((w > 0).sum(1) >= 6) & (np.abs(np.linalg.det(A)) > 1e-30)
        if not ok.any():
            break
        x = np.zeros((H, 6))
        x[ok] = np.linalg.solve(A[ok] + 1e-12 * np.eye(6), b[ok][..., None])[..., 0]
        dR = Rotation.from_rotvec(x[:, :3]).as_matrix()
        T[:, :3, :3] = dR @ T[:, :3, :3]
        T[:, :3, 3] = np.einsum("hij,hj->hi", dR, T[:, :3, 3]) + x[:, 3:]
    return T
