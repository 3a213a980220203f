"""PVRA: an RGB stream and a point stream fused densely per point (PVN3D's design), three heads.

- RGB stream: a ResNet laid out as torchvision's (``conv1``, ``bn1``, ``layer1`` ...; the ``paper``
  preset is exactly ResNet-34's, so ImageNet weights load into it). Each point gathers the
  features of every stage at its pixel (bilinear), a 1x1 layer mixes them.
- Point stream: PointNet++ (``pointnet.py``) over xyz with RGB and normals as features.
- Dense fusion: both embeddings and the step (one-hot: the assembly plan says which step the
  robot is at, and the step decides which part is the target) per point, plus a global feature
  max-pooled over the points.
- Heads: SEG (logits over background / target / base), KpOF and AKpOF (per point, K offsets
  ``(point - keypoint) / d``, d = the target's diameter, to the target's keypoints at its current
  and its assembled pose), and optionally the twist code (``models/twist.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pvra_viz.models.config import ModelConfig
from pvra_viz.models.pointnet import PointNet2, mlp1d


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


# conv1's input channels for each way the image enters it (ModelConfig.cnn_stem_input).
STEM_INPUT_CHANNELS = {"resize": 3, "space_to_depth": 12}


def fold_stem_weights(conv1_weight: torch.Tensor) -> torch.Tensor:
    """conv1's weights for a resized (half-size) image, (C, 3, k, k), turned into weights for the
    full image folded 2x2 into channels, (C, 12, k, k), that compute the same features.

    The half-size image (INTER_AREA) is the mean of each 2x2 block, and pixel_unshuffle puts the
    block's 4 pixels of colour c at channels 4c..4c+3: each weight spread over them, divided by 4.
    A network trained on the half-size image starts from exactly what it computed, and can then
    learn to use the detail inside each block."""
    return conv1_weight.repeat_interleave(4, dim=1) / 4


class ResNetStream(nn.Module):
    """conv1 (stride 2) / bn1 / maxpool (stride 2) / layer1 (stride 1) / layer2.. (stride 2)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c0 = cfg.cnn_channels[0]
        if cfg.cnn_stem_input not in STEM_INPUT_CHANNELS:
            raise ValueError(f"cnn_stem_input must be one of {', '.join(STEM_INPUT_CHANNELS)}, got {cfg.cnn_stem_input!r}")
        self.space_to_depth = cfg.cnn_stem_input == "space_to_depth"
        self.conv1 = nn.Conv2d(STEM_INPUT_CHANNELS[cfg.cnn_stem_input], c0, cfg.cnn_stem_kernel, 2,
                               cfg.cnn_stem_kernel // 2, bias=False)
        self.bn1 = nn.BatchNorm2d(c0)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = c0
        for i, (c, n) in enumerate(zip(cfg.cnn_channels, cfg.cnn_blocks)):
            blocks = [BasicBlock(cin, c, 1 if i == 0 else 2)] + [BasicBlock(c, c, 1) for _ in range(n - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            cin = c
        self.n_layers = len(cfg.cnn_channels)
        self.project = mlp1d([sum(cfg.cnn_channels), cfg.image_features])

    def forward(self, image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """image (B, 3, h, w), uv (B, N, 2) pixel coordinates in it -> (B, C, N)."""
        h, w = image.shape[-2:]
        # grid_sample's coordinates with align_corners=False: -1 and 1 are the image's outer edges,
        # the same for every stage's resolution.
        grid = torch.stack([(uv[..., 0] + 0.5) / w * 2 - 1, (uv[..., 1] + 0.5) / h * 2 - 1], dim=-1)[:, None]
        if self.space_to_depth:
            # Fold each 2x2 block into channels (pad an odd edge by repeating it); the grid above
            # is in fractions of the image, so it holds for the folded one.
            image = F.pad(image, (0, w % 2, 0, h % 2), mode="replicate") if (h % 2 or w % 2) else image
            image = F.pixel_unshuffle(image, 2)
        x = self.maxpool(self.relu(self.bn1(self.conv1(image))))
        gathered = []
        for i in range(self.n_layers):
            x = getattr(self, f"layer{i + 1}")(x)
            gathered.append(F.grid_sample(x, grid, mode="bilinear", align_corners=False)[:, :, 0])
        return self.project(torch.cat(gathered, dim=1))


class PvraNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.rgb = ResNetStream(cfg)
        self.points = PointNet2(6, cfg.sa_npoints, cfg.sa_neighbours, cfg.sa_mlps, cfg.fp_mlps, cfg.sa_sampling)
        fused_in = self.points.out_channels + cfg.image_features + cfg.n_steps
        self.local = mlp1d([fused_in, cfg.fusion_width, cfg.fusion_width])
        self.global_ = mlp1d([cfg.fusion_width, cfg.global_width])
        width = cfg.fusion_width + cfg.global_width
        K = cfg.k_keypoints

        def head(out: int) -> nn.Sequential:
            return nn.Sequential(mlp1d([width, *cfg.head_widths]), nn.Conv1d(cfg.head_widths[-1], out, 1))

        self.seg = head(3)
        self.kpof = head(K * 3)
        self.akpof = head(K * 3)
        # Made last, so that a seed gives the other heads the same initial weights with or without it.
        self.twist = head(2) if cfg.twist_code else None

    def forward(self, xyz, features, uv, image, step) -> dict[str, torch.Tensor]:
        """xyz (B, N, 3) m, features (B, N, 6), uv (B, N, 2), image (B, 3, h, w), step (B,) 1-based.

        Returns ``seg`` (B, N, 3) logits, ``kpof`` and ``akpof`` (B, N, K, 3) normalised offsets,
        and with ``cfg.twist_code`` ``twist`` (B, N, 2), the target's (cos n phi, sin n phi).
        """
        B, N, _ = xyz.shape
        # Centre the cloud: offsets are translation invariant, absolute position is not a cue.
        centred = (xyz - xyz.mean(dim=1, keepdim=True)) / self.cfg.xyz_unit_m
        p = self.points(centred, features.transpose(1, 2))
        r = self.rgb(image, uv)
        onehot = F.one_hot((step - 1).clamp(0, self.cfg.n_steps - 1), self.cfg.n_steps).to(xyz.dtype)
        local = self.local(torch.cat([p, r, onehot[:, :, None].expand(-1, -1, N)], dim=1))
        g = self.global_(local).max(dim=2, keepdim=True).values.expand(-1, -1, N)
        x = torch.cat([local, g], dim=1)
        K = self.cfg.k_keypoints
        out = {
            "seg": self.seg(x).transpose(1, 2),
            "kpof": self.kpof(x).transpose(1, 2).reshape(B, N, K, 3),
            "akpof": self.akpof(x).transpose(1, 2).reshape(B, N, K, 3),
        }
        if self.twist is not None:
            out["twist"] = self.twist(x).transpose(1, 2)
        return out


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
