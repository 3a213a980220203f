"""How well a part pose explains the depth image: the score CAD-ICP-PCA and ``refine-X`` minimise.

Two terms, lower is better. The truncated distance of the observed points to the model: a robust
fit that mask bleed and flying pixels cannot dominate. And the fraction of the model's
camera-facing points that the depth image sees *through* (:class:`FreeSpace`): the camera
measured a surface behind them, so the space where the pose puts them is empty. Model points
behind the measured surface (occluded) cost nothing, so occlusion by other parts does not count
against the right pose.

Units: metres. Frames: ``T_a_b`` maps coordinates in frame b into frame a; poses are
``T_cam_model`` (the part frame into the camera's optical frame), observed points are in the
camera frame, the depth image is metres along the optical axis with intrinsics ``K``.
"""

from __future__ import annotations

import numpy as np

from pvra_viz.predictors.batched_icp import invert_batch
from pvra_viz.predictors.icp_types import IcpSettings, ModelSample


class FreeSpace:
    """Checks model points against the measured depth: a point in front of the measured surface
    by more than ``tolerance_m`` is one the camera would have seen, so the depth contradicts it."""

    def __init__(self, depth_m: np.ndarray, K: np.ndarray, tolerance_m: float):
        self.depth = depth_m
        self.K = np.asarray(K, float)
        self.tol = tolerance_m

    def see_through(self, T_cam_model: np.ndarray, model: ModelSample, n_points: int) -> np.ndarray:
        """(H,) for (H, 4, 4) poses: the fraction of the model's camera-facing points (of about
        ``n_points``) that lie in front of a measured depth; 1 where none faces the camera inside
        the image (implausible), 0 where none of them has a measured depth."""
        step = max(1, len(model.points) // n_points)
        R, t = T_cam_model[:, :3, :3], T_cam_model[:, None, :3, 3]
        Rt = np.transpose(R, (0, 2, 1))
        p = model.points[::step] @ Rt + t
        nrm = model.normals[::step] @ Rt
        facing = ((nrm * p).sum(-1) < 0) & (p[..., 2] > 1e-3)  # normal towards the camera
        H, W = self.depth.shape
        z = np.where(facing, p[..., 2], 1.0)
        u = np.rint(self.K[0, 0] * p[..., 0] / z + self.K[0, 2])
        v = np.rint(self.K[1, 1] * p[..., 1] / z + self.K[1, 2])
        inside = facing & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ui = np.where(inside, u, 0).astype(np.int64)
        vi = np.where(inside, v, 0).astype(np.int64)
        z_obs = self.depth[vi, ui]
        known = inside & (z_obs > 0)
        through = known & (z_obs > p[..., 2] + self.tol)
        n_known = known.sum(1)
        out = np.where(n_known > 0, through.sum(1) / np.maximum(n_known, 1), 0.0)
        return np.where(inside.any(1), out, 1.0)


def batched_scores(T_cam_model: np.ndarray, observed: np.ndarray, model: ModelSample, free_space: FreeSpace,
                   settings: IcpSettings, exact: bool = True) -> np.ndarray:
    """(H,) scores of H poses, lower is better: the mean squared truncated distance of the
    observed points to the model (/ tau^2, so in 0..1) + weight x the fraction of the model's
    camera-facing points that the depth image sees through (:class:`FreeSpace`). ``exact``:
    nearest model points from the KD-tree; else from the voxel grid (the ranking's, faster)."""
    tau = max(settings.score_distance * model.diameter_m, settings.min_distance_m)
    T_model_cam = invert_batch(T_cam_model)
    local = observed @ np.transpose(T_model_cam[:, :3, :3], (0, 2, 1)) + T_model_cam[:, None, :3, 3]
    if exact:
        dist = model.tree.query(local.reshape(-1, 3), distance_upper_bound=tau)[0]
    else:
        dist = model.grid.query(local.reshape(-1, 3))[0]
    dist = dist.reshape(len(T_cam_model), -1)
    fit = np.mean(np.minimum(dist, tau) ** 2, axis=1) / (tau * tau)
    return fit + settings.free_space_weight * free_space.see_through(T_cam_model, model, settings.free_space_points)
