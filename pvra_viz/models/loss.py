"""PVRA's loss: ``L = (2 L_seg + L_kpof + L_akpof + w L_twist) / 4``.

- SEG: focal loss (gamma = 2), each point weighted by its true role (``ModelConfig
  .seg_role_weights``): the target and base are a few hundred of the N points, the background
  the rest, and an unweighted mean lets the small parts' errors drown.
- KpOF / AKpOF: L1 of the normalised offsets ``(point - keypoint) / d``, averaged over the
  supervised points (KpOF: ground-truth target points; AKpOF: ground-truth base points) and the
  keypoints, taken per view against the *closest* of the view's correct keypoint sets (every
  symmetry-equivalent pose is correct: :func:`pvra_viz.models.targets.equivalent_keypoints`). The
  minimum is over whole sets, one per view, so all the points of a view agree on one equivalent
  and their votes meet; a prediction that picks another equivalent than the data's first is not
  punished. With one set per view (canonical targets) it is PVRA's plain L1.
- Twist (only with ``ModelConfig.twist_code``; w = ``twist_loss_weight``): L1 of the per-point
  ``(cos n phi, sin n phi)`` on the ground-truth target points of the views that have a twist
  target (``models/twist.py``). The code is the same for every equivalent pose, so it needs no
  minimum.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pvra_viz.roles import ROLE_BASE, ROLE_TARGET


def focal_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float = 2.0,
               class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over points of ``-w_y (1 - p_t)^gamma log p_t``, normalised by the weights' sum;
    logits (B, N, C), labels (B, N), class_weights (C,) or None (all 1)."""
    logp = F.log_softmax(logits, dim=-1).gather(-1, labels[..., None]).squeeze(-1)
    per_point = -(1.0 - logp.exp()) ** gamma * logp
    if class_weights is None:
        return per_point.mean()
    w = class_weights.to(per_point)[labels]
    return (per_point * w).sum() / w.sum().clamp_min(1e-12)


def offset_targets(xyz: torch.Tensor, keypoint_sets: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """(B, G, N, K, 3) normalised offsets ``(point - keypoint) / d`` of the points xyz (B, N, 3) to
    each keypoint set (B, G, K, 3), d (B,) metres."""
    return (xyz[:, None, :, None, :] - keypoint_sets[:, :, None, :, :]) / diameter[:, None, None, None, None]


def symmetric_offset_l1(pred: torch.Tensor, xyz: torch.Tensor, keypoint_sets: torch.Tensor, valid: torch.Tensor,
                        diameter: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per view, the minimum over its valid keypoint sets of the L1 (sum over xyz, mean over the
    keypoints and the masked points) of ``pred`` (B, N, K, 3); views weighted by their masked
    points, as one mean over all supervised points would; 0 if none."""
    per_point = (pred[:, None] - offset_targets(xyz, keypoint_sets, diameter)).abs().sum(-1).mean(-1)  # (B, G, N)
    m = mask.to(per_point.dtype)
    count = m.sum(-1)                                                                           # (B,)
    per_set = (per_point * m[:, None]).sum(-1) / count.clamp_min(1.0)[:, None]                  # (B, G)
    per_set = per_set.masked_fill(~valid, float("inf"))
    best = per_set.min(dim=1).values                                                            # (B,)
    best = torch.where(count > 0, best, torch.zeros_like(best))
    return (best * count).sum() / count.sum().clamp_min(1.0)


def twist_l1(pred: torch.Tensor, code: torch.Tensor, weight: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the masked points of views with weight > 0 of the L1 (sum over the two entries)
    of ``pred`` (B, N, 2) against each view's ``code`` (B, 2); 0 if there are none."""
    per_point = (pred - code[:, None, :]).abs().sum(-1)                  # (B, N)
    m = mask.to(per_point.dtype) * weight[:, None].to(per_point.dtype)
    return (per_point * m).sum() / m.sum().clamp_min(1.0)


def pvra_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
              seg_role_weights: tuple[float, float, float] | None = None,
              twist_weight: float = 1.0) -> dict[str, torch.Tensor]:
    role = batch["role"]
    weights = None if seg_role_weights is None else torch.tensor(seg_role_weights, dtype=torch.float32)
    seg = focal_loss(out["seg"], role, class_weights=weights)
    kp = symmetric_offset_l1(out["kpof"], batch["xyz"], batch["kp_target"], batch["kp_target_valid"],
                             batch["diameter"], role == ROLE_TARGET)
    akp = symmetric_offset_l1(out["akpof"], batch["xyz"], batch["kp_assembled"], batch["kp_assembled_valid"],
                              batch["diameter"], role == ROLE_BASE)
    if "twist" in out:
        twist = twist_l1(out["twist"], batch["twist"], batch["twist_weight"], role == ROLE_TARGET)
    else:
        twist = torch.zeros((), dtype=seg.dtype, device=seg.device)
    return {"loss": (2 * seg + kp + akp + twist_weight * twist) / 4, "seg": seg, "kpof": kp, "akpof": akp,
            "twist": twist}
