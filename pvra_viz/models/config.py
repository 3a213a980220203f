"""The network's configuration: one architecture, named presets of its sizes.

A preset is a starting point; every field can be overridden (``ModelConfig.from_preset("small",
n_points=4096)``). The config travels inside each checkpoint as plain types, so a checkpoint
rebuilds its own network.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass
class ModelConfig:
    preset: str = "small"
    # --- input
    n_points: int = 2048            # points sampled per view (PVN3D: 12288)
    k_keypoints: int = 8            # keypoints per part (farthest_<K>.txt)
    n_steps: int = 4                # the kit's assembly steps; the step is an input (one-hot, see network)
    image_scale: float = 0.5        # the RGB stream sees the image resized by this factor
    xyz_unit_m: float = 0.1         # point coordinates are fed in units of this many metres
    # --- RGB stream (a ResNet: conv1 / maxpool / layer1..n, torchvision's names and layout)
    cnn_stem_kernel: int = 5
    # How the image enters conv1: "resize" (the image at image_scale, as above), or
    # "space_to_depth" (each 2x2 block of the image at image_scale folded into 12 channels, so
    # conv1 and everything after it run at half that resolution: with image_scale=1.0, every
    # pixel of the full image reaches the network at about the cost of the half-size image).
    cnn_stem_input: str = "resize"
    cnn_channels: tuple[int, ...] = (32, 64, 128)
    cnn_blocks: tuple[int, ...] = (1, 1, 1)
    image_features: int = 64        # per-point RGB embedding gathered at each point's pixel
    # --- point stream (PointNet++, kNN grouping)
    sa_npoints: tuple[int, ...] = (512, 128, 32)
    # How each level picks its centres: "fps", or "random" (the first points of the randomly
    # ordered input: uniform, and on 2 CPU cores several times cheaper than a 512-step FPS loop).
    sa_sampling: tuple[str, ...] = ("random", "fps", "fps")
    sa_neighbours: tuple[int, ...] = (32, 32, 16)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256))
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128, 128))
    # --- dense fusion and heads
    fusion_width: int = 128
    global_width: int = 128
    head_widths: tuple[int, ...] = (128, 64)
    # --- preprocessing (identical at training and inference)
    plane_distance_m: float = 0.005   # a point this close to the dominant (table) plane is "table"
    plane_samples: int = 4000         # pixels RANSAC sees
    max_candidates: int = 16384       # off-plane pixels kept before sampling N
    # --- training targets: offsets are (point - keypoint) / d, d = the target's diameter (m)
    offset_normalisation: str = "target_diameter"
    # Symmetric parts: "symmetric_min" = the loss takes, per view, the closest of every
    # symmetry-equivalent keypoint set; "canonical" = one equivalent chosen from the view (the
    # first demo checkpoint's targets). See models/targets.py.
    offset_targets: str = "symmetric_min"
    # SEG focal-loss weight of a point by its true role (background, target, base): the target
    # and base are a small fraction of the N points.
    seg_role_weights: tuple[float, ...] = (1.0, 3.0, 2.0)
    # A fourth head: per point, the target's twist about its symmetry axis as (cos n phi, sin n phi)
    # (models/twist.py), supervised on the target's points and used to turn the keypoint pose.
    # Off: at equal budget it learned no twist and slowed the other heads (BENCHMARKS.md, the A/B
    # of issue 16); `--set twist_code=true` trains it.
    twist_code: bool = False
    twist_loss_weight: float = 1.0
    # Inference: the votes' mean code must be at least this long (1 = all points agree) to be used.
    twist_min_resultant: float = 0.3
    # --- voting (mean-shift bandwidth = this fraction of the target's diameter)
    bandwidth_fraction: float = 0.2
    min_role_points: int = 8          # fewer target (base) points than this: no pose, a failure

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "ModelConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        cfg = dataclasses.replace(PRESETS[name], **overrides)
        return cfg

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown model config fields: {', '.join(unknown)}")
        for k, v in d.items():  # a checkpoint is a file: say which field is wrong, not a traceback later
            default = known[k].default
            if not _same_kind(v, default):
                raise ValueError(f"field '{k}' must be like {list(default) if isinstance(default, tuple) else default!r} "
                                 f"({type(default).__name__}), got {v!r}"[:300])
        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v
        return cls(**{k: tup(v) for k, v in d.items()})


def _same_kind(value, default) -> bool:
    """``value`` (from a file) has the type of the field's ``default`` (numbers, strings, nested lists)."""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, tuple):
        return isinstance(value, (list, tuple)) and (not default or all(_same_kind(x, default[0]) for x in value))
    return True


PRESETS: dict[str, ModelConfig] = {
    # Trains on 2 CPU cores in well under an hour (see BENCHMARKS.md); about 0.9 M parameters.
    "small": ModelConfig(preset="small"),
    # PVN3D's sizes: N = 12288, a ResNet-34 RGB stream at full resolution (torchvision layout, so
    # ImageNet weights load with --cnn-weights), PointNet++ with 4 levels, 1792-wide fusion.
    "paper": ModelConfig(
        preset="paper", n_points=12288, image_scale=1.0, cnn_stem_kernel=7,
        cnn_channels=(64, 128, 256, 512), cnn_blocks=(3, 4, 6, 3), image_features=128,
        sa_npoints=(2048, 1024, 512, 128), sa_neighbours=(32, 32, 32, 16), sa_sampling=("fps",) * 4,
        sa_mlps=((32, 32, 64), (64, 96, 128), (128, 196, 256), (256, 384, 512)),
        fp_mlps=((512, 512), (256, 256), (256, 128), (128, 128, 128)),
        fusion_width=512, global_width=1024, head_widths=(1024, 512, 128),
        max_candidates=65536, bandwidth_fraction=0.2),
}
