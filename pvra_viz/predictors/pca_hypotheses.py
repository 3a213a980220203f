"""The starting poses of CAD-ICP-PCA: the mask's principal axes matched to the model's.

A part's mask gives its points' centroid and principal axes; the model gives its own axes. Each
pairing of the two bases (every sign and axis order that is a proper rotation) is one rotation
hypothesis ``R_cam_part``; a model with two similar principal extents (a round part) also gets
rotations about its distinct axis and copies tilted off it, because a partial view's PCA does not
fix them. Hypotheses that a declared symmetry of the part makes equal are dropped once per model
(:func:`rotation_factors`), so a registration only multiplies the observed basis by them
(:func:`hypotheses`). The translation comes from :func:`facing_centroids`: the camera sees one side
of a part, so the mask's centroid is that of the camera-facing surface, not the model's centre.

Units: metres, radians. Frames: ``T_a_b`` (and ``R_a_b``) maps coordinates in frame b into frame
a; rotations here are camera from part, model axes and points are in the part frame.
"""

from __future__ import annotations

import math
from itertools import permutations, product

import numpy as np

from pvra_viz.predictors.icp_types import IcpSettings, ModelSample


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid, axes as columns sorted by decreasing variance, variances) of (N, 3) points."""
    c = points.mean(0)
    cov = np.cov((points - c).T) if len(points) > 1 else np.zeros((3, 3))
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return c, V[:, order], w[order]


def _signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            Q = np.zeros((3, 3))
            Q[list(perm), range(3)] = signs  # model axis i -> observed axis perm[i], with a sign
            out.append(Q)
    return out


_SIGNED_PERMUTATIONS = _signed_permutations()


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def _angle_between_rotations(R1: np.ndarray, R2s: np.ndarray) -> np.ndarray:
    """Geodesic angles (rad) between R1 and each of R2s (S, 3, 3)."""
    tr = np.einsum("ij,sij->s", R1, R2s)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def hypotheses(axes_obs: np.ndarray, model: ModelSample, settings: IcpSettings | None = None) -> np.ndarray:
    """(H, 3, 3) rotations R (camera from part) mapping the model's principal axes onto the observed ones
    with every sign and order (proper rotations only); for a model with two similar extents also
    rotations about its distinct axis. See :func:`rotation_factors` for the ones left out."""
    A = np.array(axes_obs, float)
    if np.linalg.det(A) < 0:
        A[:, 2] = -A[:, 2]  # an eigenvector's sign is arbitrary; the factors try both anyway
    return A @ model.factors


def rotation_factors(model_axes: np.ndarray, distinct_axis: int | None, symmetries: np.ndarray,
                     continuous_axis: np.ndarray | None, yaw_steps: int) -> np.ndarray:
    """(F, 3, 3) right factors C of the hypotheses R = A @ C for a proper observed basis A.

    C = Q @ M^T (@ a yaw about the distinct axis), Q a signed permutation, det C = +1. Whether two
    hypotheses are alike does not depend on A (angle(A C1, A C2 S) = angle(C1, C2 S)), so the
    pruning happens once per model: a factor is dropped when a kept one equals it up to a declared
    symmetry (within 5 degrees), or within half a yaw step when yaws are tried.
    """
    cands = [Q @ model_axes.T for Q in _SIGNED_PERMUTATIONS]
    cands = [C for C in cands if np.linalg.det(C) > 0]
    threshold = math.radians(5.0)
    if distinct_axis is not None and yaw_steps > 1:
        u = model_axes[:, distinct_axis]
        yaws = [_rotation_about(u, 2 * math.pi * k / yaw_steps) for k in range(yaw_steps)]
        cands = [C @ Y for C in cands for Y in yaws]
        threshold = math.pi / yaw_steps * 0.999
    kept: list[np.ndarray] = []
    for C in cands:
        if continuous_axis is not None:
            a = continuous_axis
            images = np.einsum("sij,j->si", symmetries, a)  # where the symmetries send the axis
            dup = any(float(np.arccos(np.clip((images @ K.T) @ (C @ a), -1, 1)).min()) < threshold for K in kept)
        else:
            dup = any(float(_angle_between_rotations(C, K @ symmetries).min()) < threshold for K in kept)
        if not dup:
            kept.append(C)
    return np.stack(kept)


def tilted(factors: np.ndarray, model_axes: np.ndarray, distinct_axis: int, tilt_rad: float) -> np.ndarray:
    """Each factor tilted by +-tilt about the two model axes across the distinct one (4 per factor)."""
    out = []
    for C in factors:
        for k in range(3):
            if k != distinct_axis:
                for sign in (1.0, -1.0):
                    out.append(C @ _rotation_about(model_axes[:, k], sign * tilt_rad))
    return np.stack(out)


def facing_centroids(model: ModelSample, rotations: np.ndarray, centroid_cam: np.ndarray) -> np.ndarray:
    """(H, 3) centroids (part frame) of the model points whose normals face a camera looking along
    the mask centroid's ray, under each rotation (H, 3, 3): where the visible surface's centroid
    lies (all the points where none faces it)."""
    view = centroid_cam / max(np.linalg.norm(centroid_cam), 1e-9)
    view_model = np.einsum("hji,j->hi", rotations, view)  # R^T view, per hypothesis
    facing = (model.normals @ view_model.T < 0).astype(np.float64)  # (M, H)
    count = facing.sum(0)
    sums = facing.T @ model.points
    return np.where(count[:, None] > 0, sums / np.maximum(count, 1)[:, None], model.points.mean(0))


def initial_poses(points_cam: np.ndarray, model: ModelSample) -> np.ndarray:
    """(H, 4, 4) T_cam_part hypotheses for a part's observed points (N, 3, camera frame): every
    rotation of :func:`hypotheses`, each placed so that its camera-facing model surface is centred
    on the points' centroid."""
    centroid, axes_obs, _ = principal_axes(points_cam)
    rotations = hypotheses(axes_obs, model)
    T_cam_part = np.zeros((len(rotations), 4, 4))
    T_cam_part[:, :3, :3] = rotations
    facing = facing_centroids(model, rotations, centroid)
    T_cam_part[:, :3, 3] = centroid - np.einsum("hij,hj->hi", rotations, facing)
    T_cam_part[:, 3, 3] = 1.0
    return T_cam_part
