"""The ground-truth oracle (``--pred gt``): a Predictor that answers with the dataset's own poses
and roles, so every error is 0 and every accuracy 1. It tests the pipeline (files, frames, the
metrics) on a user's own data before any method is trusted with it.

It reads the ground truth on purpose (the one method allowed to). Its points are drawn as the
network draws them: ``n_points`` pixels with a depth, at random (seeded), with replacement only
when fewer exist.
"""

from __future__ import annotations

import time
import zlib

import numpy as np

from pvra_viz.predictors import Prediction, failed

DEFAULT_POINTS = 12288  # PVN3D / PVRA's sample size


class GroundTruthPredictor:
    """``predict(sample)``: the ground-truth target, base and assembled poses, and the true role
    of ``n_points`` sampled pixels (one-hot probabilities)."""

    def __init__(self, name: str = "gt", n_points: int | None = DEFAULT_POINTS, seed: int = 0):
        self.name = name
        self.n_points = n_points
        self.seed = seed

    def predict(self, sample) -> Prediction:
        t0 = time.perf_counter()
        target, base = sample.target, sample.base
        missing = [p for p in (target, base) if p not in sample.T_cam_part]
        if missing:
            return failed(sample, self.name, f"the ground truth has no pose of {', '.join(missing)}")
        T_cam_target = np.array(sample.T_cam_part[target], dtype=float)
        T_cam_base = np.array(sample.T_cam_part[base], dtype=float)
        T_cam_assembled = T_cam_base @ sample.kit.T_base_target(target)
        pixel = self._pixels(sample)
        role = sample.roles().reshape(-1)[pixel]
        role_prob = np.zeros((len(pixel), 3), np.float32)
        role_prob[np.arange(len(pixel)), role] = 1.0
        return Prediction(sample_id=sample.id, method=self.name, T_cam_target=T_cam_target,
                          T_cam_assembled=T_cam_assembled, T_cam_base=T_cam_base, pixel=pixel, role=role,
                          role_prob=role_prob, time_s=time.perf_counter() - t0, info={"oracle": True})

    def _pixels(self, sample) -> np.ndarray:
        valid = np.flatnonzero(sample.depth_m.reshape(-1) > 0)
        if self.n_points is None or valid.size == 0:
            return valid.astype(np.int64)
        # Seeded per sample id: the same sample gets the same points in every run and process.
        rng = np.random.default_rng([self.seed, zlib.crc32(sample.id.encode())])
        pick = rng.choice(valid.size, self.n_points, replace=valid.size < self.n_points)
        return valid[np.sort(pick)].astype(np.int64)
