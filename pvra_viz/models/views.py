"""A training view: what one sample becomes before any epoch draws from it (its candidates, their
roles, the keypoint targets), and which samples a run takes. Without torch: ``prepare`` and the
cache (:mod:`pvra_viz.models.prepared`) make views in processes that never train, and importing
torch costs them more than a second; :mod:`pvra_viz.models.data` turns views into tensors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pvra_viz.datasets.sample import SampleError, role_lut
from pvra_viz.models import preprocess
from pvra_viz.models.config import ModelConfig
from pvra_viz.models.targets import KitKeypoints, equivalent_keypoints, keypoint_targets
from pvra_viz.models.twist import twist_code


@dataclass
class View:
    cands: preprocess.Candidates
    role: np.ndarray        # (M,) uint8 ground-truth role of each candidate
    kp_target: np.ndarray   # (G, K, 3) the correct keypoint sets at the current pose, camera frame, m
    kp_assembled: np.ndarray  # (G', K, 3) at the assembled pose (G = 1 for canonical targets)
    diameter_m: float
    step: int
    sample_id: str
    twist: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))  # (cos n phi, sin n phi)
    twist_weight: float = 0.0   # 0: the view has no twist target (models/twist.py)


def make_view(sample, cfg: ModelConfig, keypoints: KitKeypoints, seed: int = 0) -> View:
    kit = sample.kit
    c = preprocess.candidates(sample.rgb, sample.depth_m, sample.K, cfg, seed=seed)
    if len(c) == 0:  # a frame with no depth at all (a dead sensor, a corruption): nothing to learn from
        raise SampleError(f"sample {sample.id}: no pixel of its depth image has a depth")
    role = role_lut(kit, sample.step)[sample.labels.reshape(-1)[c.pixel]]
    T_t = sample.T_cam_part[sample.target]
    T_b = sample.T_cam_part[sample.base]
    if cfg.offset_targets == "symmetric_min":
        kp_t, kp_a = equivalent_keypoints(kit, keypoints, sample.target, sample.base, T_t, T_b)
    elif cfg.offset_targets == "canonical":
        kp_t, kp_a = (k[None] for k in keypoint_targets(kit, keypoints, sample.target, T_t, T_b, sample.base))
    else:
        raise ValueError(f"model config offset_targets={cfg.offset_targets!r}: expected 'symmetric_min' or 'canonical'")
    code, weight = twist_code(kit.parts[sample.target], T_t)
    return View(c, role, kp_t, kp_a, kit.parts[sample.target].diameter_m, sample.step, sample.id, code, weight)


def drawn_positions(n_keys: int, limit: int | None, seed: int) -> list[int]:
    """The dataset positions a run takes: all, or ``limit`` of them drawn by ``seed`` (sorted); the
    same for ``train --limit N --seed S`` and ``prepare --limit N --seed S``."""
    if limit is None or limit >= n_keys:
        return list(range(n_keys))
    return sorted(int(i) for i in np.random.default_rng(seed).choice(n_keys, limit, replace=False))
