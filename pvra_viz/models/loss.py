"""PVRA's loss: ``L = (2 L_seg + L_kpof + L_akpof) / 4``; focal loss (gamma = 2) on SEG, L1 on the
offsets averaged over the supervised points (KpOF: ground-truth target points; AKpOF: ground-truth
base points)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pvra_viz.roles import ROLE_BASE, ROLE_TARGET


def focal_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Mean over points of ``-(1 - p_t)^gamma log p_t``; logits (B, N, C), labels (B, N)."""
    logp = F.log_softmax(logits, dim=-1).gather(-1, labels[..., None]).squeeze(-1)
    return (-(1.0 - logp.exp()) ** gamma * logp).mean()


def offset_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum over xyz of |pred - target|, mean over keypoints and the masked points; 0 if none."""
    per_point = (pred - target).abs().sum(-1).mean(-1)  # (B, N)
    m = mask.to(per_point.dtype)
    return (per_point * m).sum() / m.sum().clamp_min(1.0)


def pvra_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    role = batch["role"]
    seg = focal_loss(out["seg"], role)
    kp = offset_l1(out["kpof"], batch["kpof"], role == ROLE_TARGET)
    akp = offset_l1(out["akpof"], batch["akpof"], role == ROLE_BASE)
    return {"loss": (2 * seg + kp + akp) / 4, "seg": seg, "kpof": kp, "akpof": akp}
