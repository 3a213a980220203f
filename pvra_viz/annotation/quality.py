"""How well a part's pose agrees with the observed depth: the Annotate view's quality meter and
check-labels' ranking.

The model is rendered at the pose (:mod:`pvra_viz.datasets.gt_info`, BOP's definitions) and
compared pixel by pixel with the observed depth, as distances from the camera centre:

- **agreeing**: observed within ``tolerance_mm`` of the model (either side);
- **occluded**: observed more than the tolerance *in front of* the model (something covers it:
  BOP's not-visible; no evidence against the pose);
- **contradicting**: observed more than the tolerance *behind* the model: the sensor sees through
  where the pose puts the part, so the pose is wrong there;
- no depth: neither.

``agreement`` = agreeing / (agreeing + contradicting): 1 for a pose the depth fully supports,
whatever covers it; the mean residual is over the agreeing pixels; ``visib_fract`` is BOP's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvra_viz.datasets.gt_info import DELTA_MM, ModelCaster, distance_image, image_rays, pose_info

TOLERANCE_MM = 10.0


@dataclass
class DepthAgreement:
    agreement: float | None   # agreeing / (agreeing + contradicting); None when no pixel decides
    residual_mm: float | None  # mean |observed - model| over the agreeing pixels
    visib_fract: float        # BOP's visible fraction (bop19, delta 15 mm)
    rendered: int             # the model's pixels in the image
    agreeing: np.ndarray      # (H, W) bool
    contradicting: np.ndarray  # (H, W) bool: the pixels to draw in a contrasting colour
    n_agreeing: int = 0       # agreeing.sum() and contradicting.sum(), counted once
    n_contradicting: int = 0
    tolerance_mm: float = TOLERANCE_MM

    @property
    def cost_mm(self) -> float | None:
        """The mean distance between the depth and the pose over the pixels the depth decides, a
        contradicting pixel counted at the tolerance: lower is a better fit (it weighs the agreement
        and the residual in one number, to choose between two poses of one part)."""
        return _cost_mm(self.residual_mm, self.n_agreeing, self.n_contradicting, self.tolerance_mm)

    def summary(self) -> str:
        if self.agreement is None:
            return f"no pixel of the model has depth to compare (visible {self.visib_fract:.0%})"
        return (f"depth agrees on {self.agreement:.0%} of the model's pixels (mean residual "
                f"{self.residual_mm:.1f} mm), visible {self.visib_fract:.0%}")


def depth_agreement(caster: ModelCaster, T_cam_part: np.ndarray, K: np.ndarray, depth_m: np.ndarray,
                    tolerance_mm: float = TOLERANCE_MM, dist_observed_mm: np.ndarray | None = None) -> DepthAgreement:
    """The agreement of the pose ``T_cam_part`` (metres) with ``depth_m`` (metres, 0 = none)."""
    if dist_observed_mm is None:
        dist_observed_mm = distance_image(depth_m.astype(np.float64) * 1000.0, K)
    info = pose_info(caster, T_cam_part, K, depth_m, DELTA_MM, dist_observed_mm)  # one render, BOP's and ours
    box = info.box  # the rendered pixels' box: off it nothing is rendered, agrees or contradicts
    dist_model, dist_observed = info.distance_mm[box], dist_observed_mm[box]
    rendered = dist_model > 0
    observed = rendered & (dist_observed > 0)
    diff = np.where(observed, dist_observed - dist_model, 0.0)  # > 0: the sensor sees behind the model
    agreeing_box, contradicting_box = observed & (np.abs(diff) <= tolerance_mm), observed & (diff > tolerance_mm)
    agreeing, contradicting = np.zeros(depth_m.shape, bool), np.zeros(depth_m.shape, bool)
    agreeing[box], contradicting[box] = agreeing_box, contradicting_box
    diff_agreeing = diff[agreeing_box]
    n_agree, n_contra = int(np.count_nonzero(agreeing_box)), int(np.count_nonzero(contradicting_box))
    decided = n_agree + n_contra
    return DepthAgreement(agreement=n_agree / decided if decided else None,
                          residual_mm=float(np.abs(diff_agreeing).mean()) if n_agree else None,
                          visib_fract=float(info.entry["visib_fract"]), rendered=int(rendered.sum()),
                          agreeing=agreeing, contradicting=contradicting, n_agreeing=n_agree,
                          n_contradicting=n_contra, tolerance_mm=tolerance_mm)


def depth_cost_mm(caster: ModelCaster, T_cam_part: np.ndarray, K: np.ndarray, dist_observed_mm: np.ndarray,
                  tolerance_mm: float = TOLERANCE_MM, stride: int = 1) -> float | None:
    """:attr:`DepthAgreement.cost_mm` of the pose, and only that: the same number from the model's
    rendered pixels alone, without the images and BOP's counts (Snap compares about a hundred poses).
    ``stride`` > 1: on every stride-th pixel of each row and column only (an estimate)."""
    height, width = dist_observed_mm.shape
    u, v, depth_m = caster.render_depth(K, width, height, T_cam_part, pad=False, stride=stride)
    if not len(u):
        return None
    dist_model = depth_m.astype(np.float64) * 1000.0 * image_rays(K, width, height).norms[v, u]
    dist_observed = dist_observed_mm[v, u]
    observed = dist_observed > 0
    diff = dist_observed[observed] - dist_model[observed]  # > 0: the sensor sees behind the model
    agreeing = np.abs(diff) <= tolerance_mm
    n_agree, n_contra = int(np.count_nonzero(agreeing)), int(np.count_nonzero(diff > tolerance_mm))
    residual = float(np.abs(diff[agreeing]).mean()) if n_agree else None
    return _cost_mm(residual, n_agree, n_contra, tolerance_mm)


def _cost_mm(residual_mm: float | None, n_agree: int, n_contra: int, tolerance_mm: float) -> float | None:
    """The mean distance over the pixels the depth decides, a contradicting one counted at the tolerance."""
    if not n_agree + n_contra:
        return None
    return ((residual_mm or 0.0) * n_agree + tolerance_mm * n_contra) / (n_agree + n_contra)
