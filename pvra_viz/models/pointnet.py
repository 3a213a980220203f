"""PointNet++ in plain torch: farthest point sampling, kNN grouping, set abstraction and feature
propagation. PVN3D compiles CUDA kernels for these; each is a few tensor operations here, so the
network runs on any device torch supports. kNN replaces ball query: it needs no radius per
level and never returns an empty group on sparse parts.
"""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """(B, n) indices of ``n`` points of ``xyz`` (B, N, 3) chosen by farthest point sampling,
    starting from point 0 (the input order is already random, so this is a random start)."""
    B, N, _ = xyz.shape
    if n >= N:
        return torch.arange(N, device=xyz.device).expand(B, N)
    idx = torch.zeros(B, n, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    last = torch.zeros(B, dtype=torch.long, device=xyz.device)
    batch = torch.arange(B, device=xyz.device)
    for i in range(n):
        idx[:, i] = last
        d = ((xyz - xyz[batch, last][:, None, :]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        last = dist.argmax(dim=1)
    return idx


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B = points.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(squared distances, indices), each (B, S, k): the k nearest ``points`` (B, N, 3) of each
    ``query`` (B, S, 3)."""
    d = torch.cdist(query, points)
    dist, idx = d.topk(min(k, points.shape[1]), dim=-1, largest=False)
    return dist ** 2, idx


def mlp2d(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv2d(a, b, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def mlp1d(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv1d(a, b, 1, bias=False), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """Sample ``npoint`` centres by FPS, group each centre's ``k`` nearest points (coordinates
    relative to the centre, with their features), a shared MLP, max over the group."""

    def __init__(self, npoint: int, k: int, in_channels: int, widths: tuple[int, ...], sampling: str = "fps"):
        super().__init__()
        self.npoint, self.k, self.sampling = npoint, k, sampling
        self.mlp = mlp2d([in_channels + 3, *widths])

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), feats (B, C, N) -> centres (B, S, 3), features (B, C', S).

        ``sampling="random"`` takes the first ``npoint`` points as centres: the caller gives the
        points in random order, so they are a uniform sample, without FPS's sequential loop
        (hundreds of small operations per level, the most expensive part on a CPU)."""
        if self.sampling == "random":
            centres = xyz[:, : min(self.npoint, xyz.shape[1])]
        else:
            centres = gather(xyz, farthest_point_sample(xyz, self.npoint))
        _, nb = knn(centres, xyz, self.k)                       # (B, S, k)
        grouped = gather(xyz, nb) - centres[:, :, None, :]      # (B, S, k, 3)
        if feats is not None:
            grouped = torch.cat([grouped, gather(feats.transpose(1, 2), nb)], dim=-1)
        out = self.mlp(grouped.permute(0, 3, 1, 2))             # (B, C', S, k)
        return centres, out.max(dim=-1).values


class FeaturePropagation(nn.Module):
    """Interpolate coarse features to the fine points (inverse-distance weights of the 3 nearest
    coarse points), concatenate the fine level's own features, a shared MLP."""

    def __init__(self, in_channels: int, widths: tuple[int, ...]):
        super().__init__()
        self.mlp = mlp1d([in_channels, *widths])

    def forward(self, xyz_fine, xyz_coarse, feats_fine, feats_coarse):
        d2, idx = knn(xyz_fine, xyz_coarse, 3)                  # (B, N, 3)
        w = 1.0 / (d2 + 1e-8)
        w = w / w.sum(dim=-1, keepdim=True)
        interp = (gather(feats_coarse.transpose(1, 2), idx) * w[..., None]).sum(dim=2)  # (B, N, C)
        x = interp.transpose(1, 2)
        if feats_fine is not None:
            x = torch.cat([x, feats_fine], dim=1)
        return self.mlp(x)


class PointNet2(nn.Module):
    """The point stream: SA levels down, FP levels back to every input point."""

    def __init__(self, in_channels: int, npoints, neighbours, sa_mlps, fp_mlps, sampling=None):
        super().__init__()
        self.sa = nn.ModuleList()
        channels = [in_channels]
        c = in_channels
        sampling = sampling or ["fps"] * len(npoints)
        for npoint, k, widths, how in zip(npoints, neighbours, sa_mlps, sampling):
            self.sa.append(SetAbstraction(npoint, k, c, widths, how))
            c = widths[-1]
            channels.append(c)
        self.fp = nn.ModuleList()
        # fp_mlps[0] joins the deepest level with the one above it, ..., the last one the input.
        for j, widths in enumerate(fp_mlps):
            skip = channels[len(channels) - 2 - j]
            self.fp.append(FeaturePropagation(c + skip, widths))
            c = widths[-1]
        self.out_channels = c

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """xyz (B, N, 3), feats (B, C, N) -> (B, C_out, N)."""
        levels = [(xyz, feats)]
        for sa in self.sa:
            levels.append(sa(*levels[-1]))
        x_c, f_c = levels[-1]
        for j, fp in enumerate(self.fp):
            x_f, f_f = levels[len(levels) - 2 - j]
            f_c = fp(x_f, x_c, f_f, f_c)
            x_c = x_f
        return f_c
