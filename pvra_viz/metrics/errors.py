"""Per-sample errors of one prediction: MSSD of the target's current and assembled poses, the
errors normalised by the target's diameter, and the role IoUs.

- ``e_target = MSSD(T_est_target, T_gt_target) / d``
- ``e_assembly = MSSD(T_est_assembled, T_gt_assembled) / d``, with the ground-truth assembled pose
  ``T_gt_assembled = T_cam_base @ kit.T_base_target(target)``
- ``e_step = (e_target + e_assembly) / 2``; the sample passes when ``e_step < 0.15``
- d = the target's diameter; both MSSDs use the target's mesh and declared symmetries.

A missing pose (or roles) leaves its errors None: that sample is "not evaluated" for those
metrics, and ``failure`` / ``roles_failure`` say why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD
from pvra_viz.metrics.mssd import mssd_m
from pvra_viz.metrics.segmentation import role_ious, ssa


@dataclass
class SampleScore:
    """One sample scored for one method (one row of samples.csv)."""

    sample_id: str
    method: str
    step: int
    target: str
    base: str
    diameter_mm: float | None = None
    mssd_target_mm: float | None = None
    mssd_assembly_mm: float | None = None
    e_target: float | None = None
    e_assembly: float | None = None
    e_step: float | None = None
    iou_target: float | None = None
    iou_base: float | None = None
    ssa: float | None = None
    time_s: float | None = None
    failure: str | None = None        # why a pose is missing (the method's reason)
    roles_failure: str | None = None  # why the roles could not be scored
    readable: bool = True             # False: the sample itself could not be read (not the method's fault)

    @property
    def passed(self) -> bool:
        """e_step below the headline threshold (0.15 d); False without a step error."""
        return self.e_step is not None and self.e_step < HEADLINE_THRESHOLD

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SampleScore":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def ground_truth_poses(sample) -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_target, T_cam_assembled) of a sample's ground truth; KeyError naming a missing pose."""
    target, base = sample.target, sample.base
    for part in (target, base):
        if part not in sample.T_cam_part:
            raise KeyError(f"{sample.source}: the ground truth has no pose of {part}")
    T_base = np.asarray(sample.T_cam_part[base], dtype=float)
    return np.asarray(sample.T_cam_part[target], dtype=float), T_base @ sample.kit.T_base_target(target)


def score_sample(sample, prediction) -> SampleScore:
    """Score one Prediction against its sample's ground truth (never reads anything else)."""
    part = sample.kit.parts[sample.target]
    d_m = part.diameter_m
    s = SampleScore(sample_id=sample.id, method=prediction.method, step=sample.step, target=sample.target,
                    base=sample.base, diameter_mm=d_m * 1000.0, time_s=prediction.time_s)
    if prediction.sample_id != sample.id:
        s.failure = f"the prediction is of sample {prediction.sample_id!r}, not {sample.id!r}"
        s.roles_failure = s.failure
        return s
    T_gt_target, T_gt_assembled = ground_truth_poses(sample)
    bad = [name for name, T in (("target", prediction.T_cam_target), ("assembled", prediction.T_cam_assembled))
           if T is not None and (np.shape(T) != (4, 4) or not np.all(np.isfinite(T)))]
    if bad:  # a method's NaN pose is its failure, not a crash or a NaN in the tables
        s.failure = f"the {' and '.join(bad)} pose is not a finite 4x4 matrix"
        s.iou_target, s.iou_base, s.roles_failure = _roles(sample, prediction)
        s.ssa = ssa(s.iou_target, s.iou_base)
        return s
    if prediction.T_cam_target is not None:
        s.mssd_target_mm = mssd_m(part, prediction.T_cam_target, T_gt_target) * 1000.0
        s.e_target = s.mssd_target_mm / 1000.0 / d_m
    if prediction.T_cam_assembled is not None:
        s.mssd_assembly_mm = mssd_m(part, prediction.T_cam_assembled, T_gt_assembled) * 1000.0
        s.e_assembly = s.mssd_assembly_mm / 1000.0 / d_m
    if s.e_target is not None and s.e_assembly is not None:
        s.e_step = (s.e_target + s.e_assembly) / 2.0
    else:
        missing = [name for name, e in (("target", s.e_target), ("assembled", s.e_assembly)) if e is None]
        s.failure = prediction.failure or f"no {' and no '.join(missing)} pose"
    s.iou_target, s.iou_base, s.roles_failure = _roles(sample, prediction)
    s.ssa = ssa(s.iou_target, s.iou_base)
    if s.ssa is None and s.roles_failure is None:
        s.roles_failure = "neither target nor base among the labelled points (ground truth and prediction)"
    return s


def _roles(sample, prediction) -> tuple[float | None, float | None, str | None]:
    if prediction.role is None or prediction.pixel is None:
        return None, None, prediction.failure or "no roles"
    pixel = np.asarray(prediction.pixel).reshape(-1)
    role = np.asarray(prediction.role).reshape(-1)
    if pixel.shape != role.shape:
        return None, None, f"{len(role)} roles for {len(pixel)} pixels"
    n_pixels = sample.width * sample.height
    if pixel.size and (pixel.min() < 0 or pixel.max() >= n_pixels):
        return None, None, f"pixel indices outside the {sample.width}x{sample.height} image"
    if pixel.size == 0:
        return None, None, "no labelled points"
    true_role = sample.roles().reshape(-1)[pixel]
    iou_t, iou_b = role_ious(role, true_role)
    return iou_t, iou_b, None
