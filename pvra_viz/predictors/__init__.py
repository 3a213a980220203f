"""The contract between methods and everything that consumes them (the nerfview idea: the viewer
and ``evaluate`` know a method only through this).

A :class:`Predictor` turns one :class:`pvra_viz.datasets.Sample` into a :class:`Prediction`. It
chooses its own points (the PVRA network samples N points after removing the table plane; a
baseline may use every pixel of a mask) and reports them by their flat pixel index, so metrics
compare predicted roles with the ground-truth labels at exactly those pixels. Implementations
(the PVRA network in ``pvra_viz.models``, CAD-ICP-PCA, the ground-truth oracle) must not import
the viewer. Prediction records (``records.py``) and the BOP CSV (``bop_csv.py``) store the same
object on disk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Prediction:
    """What a method says about one sample, in the sample's optical camera frame, metres.

    ``None`` for a pose means the method gave none (voting failed, too few points of a role):
    a failure is a result, not an exception, and ``failure`` says why.
    """

    sample_id: str
    method: str
    T_cam_target: np.ndarray | None               # 4x4: the target's current pose
    T_cam_assembled: np.ndarray | None            # 4x4: the target's assembled pose
    T_cam_base: np.ndarray | None = None          # 4x4: the base's pose, where the method estimates it
    pixel: np.ndarray | None = None               # (N,) int64 flat pixel index v * W + u of each labelled point
    role: np.ndarray | None = None                # (N,) uint8 ROLE_* per labelled point; None = no roles
    role_prob: np.ndarray | None = None           # (N, 3) float32 class probabilities (background, target, base)
    xyz: np.ndarray | None = None                 # (N, 3) float32 the labelled points, camera frame
    keypoints_target_cam: np.ndarray | None = None     # (K, 3) voted keypoints (KpOF)
    keypoints_assembled_cam: np.ndarray | None = None  # (K, 3) voted keypoints (AKpOF)
    votes_target_cam: np.ndarray | None = None    # (M, K, 3) votes of the target-labelled points
    votes_assembled_cam: np.ndarray | None = None  # (M', K, 3) votes of the base-labelled points
    voters_target: np.ndarray | None = None       # (M,) indices into the N points that cast votes_target_cam
    voters_assembled: np.ndarray | None = None    # (M',) indices into the N points that cast votes_assembled_cam
    inliers_target: np.ndarray | None = None      # (K, M) bool: votes inside each keypoint's mean-shift mode
    inliers_assembled: np.ndarray | None = None   # (K, M') bool
    time_s: float | None = None                   # wall time of predict(), preprocessing included
    failure: str | None = None                    # why a pose (or the roles) is missing
    info: dict = field(default_factory=dict)      # timings split by stage, method specifics (plain types)

    @property
    def has_pose(self) -> bool:
        return self.T_cam_target is not None and self.T_cam_assembled is not None


@runtime_checkable
class Predictor(Protocol):
    """Anything with a ``name`` and ``predict(sample) -> Prediction``.

    ``predict`` must not raise for a sample it cannot handle: it returns a Prediction with
    poses ``None`` and ``failure`` set. Plugins (``--model package.module:factory``) implement
    exactly this.
    """

    name: str

    def predict(self, sample) -> Prediction:
        """``sample``: a :class:`pvra_viz.datasets.Sample` (RGB, depth, K, labels are there; a
        method must not read the ground-truth poses or labels, except an oracle or a ``-GT``
        baseline that says so)."""
        ...


def failed(sample, method: str, reason: str, **fields) -> Prediction:
    """A Prediction with no pose, saying why."""
    return Prediction(sample_id=sample.id, method=method, T_cam_target=None, T_cam_assembled=None,
                      failure=reason, **fields)
