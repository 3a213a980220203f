"""The contract between models and the viewer (the nerfview idea: the viewer knows a model only
through this). A predictor turns a sample's point cloud into a Prediction; the viewer draws a
Prediction beside the ground truth with the same layer code (solid where ground truth is
dashed). Implementations (the PVRA network, CAD-ICP-PCA) come later and live in this package;
they must not import the viewer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass
class Prediction:
    """What a model says about one sample, in the sample's optical camera frame (metres).

    ``None`` for a pose means the model gave none (voting failed, too few points): a failure
    is a result, not an exception.
    """

    role: np.ndarray                              # (N,) uint8 ROLE_* per input point
    T_cam_target: np.ndarray | None               # the target's current pose
    T_cam_assembled: np.ndarray | None            # the target's assembled pose
    keypoints_target_cam: np.ndarray | None = None     # (K, 3) voted keypoints (KpOF)
    keypoints_assembled_cam: np.ndarray | None = None  # (K, 3) voted keypoints (AKpOF)
    votes_target_cam: np.ndarray | None = None    # (M, K, 3) per-point votes, for display
    votes_assembled_cam: np.ndarray | None = None
    info: dict = field(default_factory=dict)      # timings, failure reasons


class Predictor(Protocol):
    name: str

    def predict(self, sample, cloud) -> Prediction:
        """``sample``: datasets.Sample; ``cloud``: the PointCloud the model sees (sampled)."""
        ...
