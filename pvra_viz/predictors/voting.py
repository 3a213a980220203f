"""From per-point keypoint votes to a pose: mean-shift per keypoint, then a least-squares rigid fit.

PVN3D's voting: every point of a role casts one vote per keypoint (``point - offset``); the
keypoint is the mode of its votes found by mean-shift with a Gaussian kernel; the pose is the
rigid transform (no scale, reflection fixed) that best maps the model's keypoints onto the voted
ones. Here it runs on numpy, batched over keypoints, so the viewer can refit at once with some
keypoints disabled. Metres throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvra_viz.geometry import kabsch

# PVN3D uses 0.08 m on YCB objects (10-25 cm); FFB6D 0.04 m. Our parts are 2-8 cm, so the
# default kernel is narrower; a predictor scales it with the part (see PvraPredictor).
DEFAULT_BANDWIDTH_M = 0.04


@dataclass
class VoteResult:
    keypoints: np.ndarray  # (K, 3) the modes
    inliers: np.ndarray    # (K, M) bool: votes within the bandwidth of their keypoint's mode
    converged: np.ndarray  # (K,) bool
    iterations: int


SETTLED_FRACTION = 0.02  # x bandwidth: a last step this small counts as converged once max_iter is reached


def mean_shift(votes: np.ndarray, bandwidth_m: float = DEFAULT_BANDWIDTH_M, max_iter: int = 30,
               tol_m: float = 1e-6) -> VoteResult:
    """Modes of ``votes`` (M, K, 3), one per keypoint, by mean-shift with a Gaussian kernel.

    Starts from the coordinate-wise median of each keypoint's votes (robust to the outliers a
    mean would follow) and iterates ``x <- sum w_i v_i / sum w_i`` with
    ``w_i = exp(-|v_i - x|^2 / (2 h^2))``. Far outliers get weight ~0 and do not move the mode.
    """
    votes = np.asarray(votes, np.float64)
    if votes.ndim != 3 or votes.shape[2] != 3:
        raise ValueError(f"votes must be (M, K, 3), got {votes.shape}")
    M, K, _ = votes.shape
    if M == 0:
        return VoteResult(np.full((K, 3), np.nan), np.zeros((K, 0), bool), np.zeros(K, bool), 0)
    v = votes.transpose(1, 0, 2)  # (K, M, 3)
    x = np.median(v, axis=1)      # (K, 3)
    inv_two_h2 = 1.0 / (2.0 * bandwidth_m ** 2)
    converged = np.zeros(K, bool)
    it = 0
    for it in range(1, max_iter + 1):
        d2 = np.sum((v - x[:, None, :]) ** 2, axis=2)     # (K, M)
        w = np.exp(-d2 * inv_two_h2)
        wsum = w.sum(axis=1)
        ok = wsum > 1e-12
        x_new = np.where(ok[:, None], np.einsum("km,kmc->kc", w, v) / np.maximum(wsum, 1e-12)[:, None], x)
        step = np.linalg.norm(x_new - x, axis=1)
        x = x_new
        converged = ok & (step < tol_m)
        if converged.all():
            break
    # A mode still creeping when the iterations ran out (votes spread over a few bandwidths, where
    # mean-shift converges slowly) is already within a small fraction of h of where it would end:
    # it is a keypoint, not a voting failure. (Where every mode met tol_m, nothing changes.)
    converged = ok & (step < max(tol_m, SETTLED_FRACTION * bandwidth_m))
    d2 = np.sum((v - x[:, None, :]) ** 2, axis=2)
    inliers = d2 <= bandwidth_m ** 2
    # A mode with no vote near it is not a keypoint (every vote was an outlier to every other).
    converged &= inliers.any(axis=1)
    return VoteResult(x, inliers, converged, it)


def fit_pose(model_keypoints: np.ndarray, voted_keypoints: np.ndarray,
             use: np.ndarray | None = None) -> np.ndarray | None:
    """T_cam_model (4x4) mapping ``model_keypoints`` (K, 3, model frame) onto ``voted_keypoints``
    (K, 3, camera frame) in the least-squares sense; ``use`` (K,) bool selects the keypoints
    that count. None when fewer than 3 usable, non-collinear keypoints remain."""
    model_keypoints = np.asarray(model_keypoints, np.float64)
    voted_keypoints = np.asarray(voted_keypoints, np.float64)
    keep = np.isfinite(voted_keypoints).all(axis=1)
    if use is not None:
        keep &= np.asarray(use, bool)
    if keep.sum() < 3:
        return None
    src, dst = model_keypoints[keep], voted_keypoints[keep]
    # Collinear keypoints leave a rotation about their line undetermined.
    centred = src - src.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-9 * max(sv[0], 1e-12):
        return None
    return kabsch(src, dst)


def pose_from_votes(model_keypoints: np.ndarray, votes: np.ndarray, bandwidth_m: float = DEFAULT_BANDWIDTH_M,
                    use: np.ndarray | None = None) -> tuple[np.ndarray | None, VoteResult]:
    """Mean-shift the votes (M, K, 3), then fit the pose over the converged (and ``use``d) keypoints."""
    result = mean_shift(votes, bandwidth_m)
    keep = result.converged if use is None else result.converged & np.asarray(use, bool)
    return fit_pose(model_keypoints, result.keypoints, keep), result
