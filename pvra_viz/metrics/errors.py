"""Per-sample errors of one prediction: MSSD of the target's current and assembled poses, the
errors normalised by the target's diameter, and the role IoUs.

- ``e_target = MSSD(T_est_target, T_gt_target) / d``
- ``e_assembly = MSSD(T_est_assembled, T_gt_assembled) / d``, with the ground-truth assembled pose
  ``T_gt_assembled = T_cam_base @ kit.T_base_target(target)``
- ``e_step = (e_target + e_assembly) / 2``; the sample passes when ``e_step < 0.15``
- d = the target's diameter; both MSSDs use the target's mesh and declared symmetries.

Each pose error is also split along the target's insertion axis (:mod:`~pvra_viz.metrics.decompose`):
``target_depth_mm, target_lateral_mm, target_tilt_deg, target_twist_deg`` and the same with
``assembly_``; and the what-if errors ``e_step_without_<scope>_<component>`` are e_step with one
component (translation, tilt, twist) corrected to the ground truth's in the target pose, the
assembled pose, or both (scope ``target``, ``assembly``, ``both``). ``roles_<truth>_as_<pred>``
count the labelled points of each ground-truth role by the role the method gave them.

A missing pose (or roles) leaves its errors None: that sample is "not evaluated" for those
metrics, and ``failure`` / ``roles_failure`` say why.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD
from pvra_viz.metrics.decompose import COMPONENTS, decompose_and_correct, twist_observable
from pvra_viz.metrics.mssd import mssd_m, mssd_many_m
from pvra_viz.metrics.segmentation import role_ious, ssa
from pvra_viz.roles import ROLE_NAMES

POSES = ("target", "assembly")  # the two poses of a step; prefixes of the decomposition columns
DECOMPOSITION_FIELDS = tuple(f"{pose}_{name}" for pose in POSES
                             for name in ("depth_mm", "lateral_mm", "tilt_deg", "twist_deg"))
WHATIF_SCOPES = ("target", "assembly", "both")
WHATIF_FIELDS = tuple(f"e_step_without_{scope}_{c}" for scope in WHATIF_SCOPES for c in COMPONENTS)
ROLE_ORDER = ("target", "base", "background")
ROLE_FIELDS = tuple(f"roles_{t}_as_{p}" for t in ROLE_ORDER for p in ROLE_ORDER)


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
    # The pose errors split along the target's insertion axis (metrics.decompose), mm and degrees.
    target_depth_mm: float | None = None
    target_lateral_mm: float | None = None
    target_tilt_deg: float | None = None
    target_twist_deg: float | None = None      # None also for a continuous symmetry about the axis
    assembly_depth_mm: float | None = None
    assembly_lateral_mm: float | None = None
    assembly_tilt_deg: float | None = None
    assembly_twist_deg: float | None = None
    # What-if: e_step with one component corrected in the target pose, the assembled pose, or both.
    e_step_without_target_translation: float | None = None
    e_step_without_target_tilt: float | None = None
    e_step_without_target_twist: float | None = None
    e_step_without_assembly_translation: float | None = None
    e_step_without_assembly_tilt: float | None = None
    e_step_without_assembly_twist: float | None = None
    e_step_without_both_translation: float | None = None
    e_step_without_both_tilt: float | None = None
    e_step_without_both_twist: float | None = None
    # Role confusion: labelled points of ground-truth role <truth> given role <pred> (None: no roles).
    roles_target_as_target: int | None = None
    roles_target_as_base: int | None = None
    roles_target_as_background: int | None = None
    roles_base_as_target: int | None = None
    roles_base_as_base: int | None = None
    roles_base_as_background: int | None = None
    roles_background_as_target: int | None = None
    roles_background_as_base: int | None = None
    roles_background_as_background: int | None = None

    def __post_init__(self) -> None:
        # A method's time that is not a number of seconds (a plugin's NaN) is no time: one NaN would
        # make the report's JSON unwritable for every method.
        if self.time_s is not None:
            try:
                t = float(self.time_s)
            except (TypeError, ValueError):
                t = math.nan
            self.time_s = t if math.isfinite(t) and t >= 0 else None

    def role_confusion(self) -> np.ndarray | None:
        """(3, 3) counts, rows = ground truth, columns = prediction, in ROLE_ORDER; None without roles."""
        values = [getattr(self, f) for f in ROLE_FIELDS]
        if any(v is None for v in values):
            return None
        return np.asarray(values, dtype=np.int64).reshape(3, 3)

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


def score_sample(sample, prediction, decompose: bool = True) -> SampleScore:
    """Score one Prediction against its sample's ground truth (never reads anything else).
    ``decompose``: also the error split and the what-if errors (False: only for the benchmark's
    reference of what they cost)."""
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
        s.iou_target, s.iou_base, s.roles_failure = _roles(sample, prediction, s)
        s.ssa = ssa(s.iou_target, s.iou_base)
        return s
    without: dict[str, dict[str, float]] = {}  # pose -> component -> e with it corrected
    for pose, T_est, T_gt in (("target", prediction.T_cam_target, T_gt_target),
                              ("assembly", prediction.T_cam_assembled, T_gt_assembled)):
        if T_est is None:
            continue
        mssd = mssd_m(part, T_est, T_gt)
        setattr(s, f"mssd_{pose}_mm", mssd * 1000.0)
        setattr(s, f"e_{pose}", mssd / d_m)
        if not decompose:
            continue
        parts, corrected = decompose_and_correct(T_gt, T_est, part)
        for name in ("depth_mm", "lateral_mm", "tilt_deg", "twist_deg"):
            setattr(s, f"{pose}_{name}", getattr(parts, name))
        without[pose] = _without(part, T_gt, np.asarray(T_est, dtype=float), corrected, mssd / d_m)
    if s.e_target is not None and s.e_assembly is not None:
        s.e_step = (s.e_target + s.e_assembly) / 2.0
        for c in COMPONENTS if without else ():
            e_t, e_a = without["target"][c], without["assembly"][c]
            setattr(s, f"e_step_without_target_{c}", (e_t + s.e_assembly) / 2.0)
            setattr(s, f"e_step_without_assembly_{c}", (s.e_target + e_a) / 2.0)
            setattr(s, f"e_step_without_both_{c}", (e_t + e_a) / 2.0)
    else:
        missing = [name for name, e in (("target", s.e_target), ("assembled", s.e_assembly)) if e is None]
        s.failure = prediction.failure or f"no {' and no '.join(missing)} pose"
    s.iou_target, s.iou_base, s.roles_failure = _roles(sample, prediction, s)
    s.ssa = ssa(s.iou_target, s.iou_base)
    if s.ssa is None and s.roles_failure is None:
        s.roles_failure = "neither target nor base among the labelled points (ground truth and prediction)"
    return s


def _without(part, T_gt: np.ndarray, T_est: np.ndarray, corrected: dict[str, np.ndarray], e: float) -> dict[str, float]:
    """e (MSSD / d) of the estimate with each component corrected to the ground truth's."""
    d_m = part.diameter_m
    out, todo = {}, []
    for c in COMPONENTS:
        if c == "twist" and not twist_observable(part):
            out[c] = e  # a twist about a continuous symmetry's axis is a symmetry: MSSD cannot see it
        elif np.array_equal(corrected[c], T_est):
            out[c] = e  # that component was already exact (e.g. the gt oracle): nothing to recompute
        else:
            todo.append(c)
    if todo:
        for c, m in zip(todo, mssd_many_m(part, np.stack([corrected[c] for c in todo]), T_gt)):
            out[c] = float(m) / d_m
    return out


def _set_confusion(score: SampleScore, pred_role: np.ndarray, true_role: np.ndarray) -> None:
    by_name = {name: code for code, name in ROLE_NAMES.items()}
    for t in ROLE_ORDER:
        is_t = true_role == by_name[t]
        for p in ROLE_ORDER:
            setattr(score, f"roles_{t}_as_{p}", int(np.count_nonzero(is_t & (pred_role == by_name[p]))))


def _roles(sample, prediction, score: SampleScore | None = None) -> tuple[float | None, float | None, str | None]:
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
    if score is not None:
        _set_confusion(score, role, true_role)
    iou_t, iou_b = role_ious(role, true_role)
    return iou_t, iou_b, None
