"""Training examples from any dataset reader (6DAPose, BOP, generated) and the kit's keypoints.

Each view's candidates (:func:`preprocess.candidates`: plane removal, normals, the resized image)
are computed once: prepared on disk and read memory-mapped (:mod:`pvra_viz.models.prepared`, what
the trainer does), or kept in memory; every epoch then draws its own N points and
augmentation from them: colour jitter (per-channel gain and offset, the same on the points and
the image), point jitter (Gaussian, 1 mm) and random point dropout (up to 20 % of the points
replaced by copies of others, as PointNet++ trains).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from pvra_viz.datasets.sample import Dataset, SampleError
from pvra_viz.models import preprocess
from pvra_viz.models.config import ModelConfig
from pvra_viz.models.targets import KitKeypoints
from pvra_viz.models.views import View, drawn_positions, make_view  # noqa: F401  (View: this module's examples' source)


class TrainingViews(torch.utils.data.Dataset):
    """``dataset`` views as training examples (dicts of tensors); ``augment`` off for validation."""

    def __init__(self, dataset: Dataset, cfg: ModelConfig, keypoints: KitKeypoints, augment: bool = True,
                 seed: int = 0, limit: int | None = None, corruption_rate: float = 0.0,
                 corruptions: tuple[str, ...] | None = None):
        """``corruption_rate``: the share of a training epoch's views read through a random
        corruption and severity (:mod:`pvra_viz.datasets.corruptions`; ``corruptions``: the names
        to draw from, default all), drawn per (seed, epoch, view); such a view's candidates are
        made anew (not cached), the clean ones once."""
        from pvra_viz.datasets.corruptions import CORRUPTIONS, get_corruption

        if not 0.0 <= corruption_rate <= 1.0:
            raise ValueError(f"corruption rate {corruption_rate}: expected a share between 0 and 1")
        self.corruptions = tuple(corruptions) if corruptions else tuple(CORRUPTIONS)
        for name in self.corruptions:
            get_corruption(name)
        self.corruption_rate = float(corruption_rate)
        self.dataset, self.cfg, self.keypoints = dataset, cfg, keypoints
        self.augment, self.seed, self.epoch = augment, seed, 0
        keys = list(dataset.keys())
        positions = drawn_positions(len(keys), limit, seed)
        self.keys = [keys[i] for i in positions]
        self.positions = positions  # each view's place in the dataset: it seeds the view's candidates
        self.prepared = None
        self._cache: dict[int, View | None] = {}
        self.skipped: list[str] = []

    def use_prepared(self, prepared) -> None:
        """Read the views from a :class:`~pvra_viz.models.prepared.PreparedViews` cache (memory-mapped,
        nothing kept per view) instead of computing and keeping them in memory."""
        self.prepared = prepared
        self.skipped = prepared.skipped(self.positions)

    def __len__(self) -> int:
        return len(self.keys)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def view(self, i: int) -> View | None:
        if self.prepared is not None:
            return self.prepared.view(self.positions[i])
        if i not in self._cache:
            step, index = self.keys[i]
            try:
                self._cache[i] = make_view(self.dataset.sample(step, index), self.cfg, self.keypoints,
                                           seed=self.positions[i])
            except SampleError as e:  # one bad sample never stops training
                self._cache[i] = None
                self.skipped.append(str(e))
                print(f"skipping a sample: {e}", file=sys.stderr)
        return self._cache[i]

    def corruption_of(self, i: int) -> tuple[str, int] | None:
        """(corruption, severity) view ``i`` is read through this epoch, None for the clean view."""
        if not self.augment or self.corruption_rate <= 0:
            return None
        rng = np.random.default_rng((self.seed, 28, self.epoch, i))
        if rng.random() >= self.corruption_rate:
            return None
        return str(self.corruptions[int(rng.integers(len(self.corruptions)))]), int(rng.integers(1, 6))

    def _corrupted_view(self, i: int, name: str, severity: int) -> View | None:
        from pvra_viz.datasets.corruptions import CorruptionError, corrupt

        step, index = self.keys[i]
        try:
            sample = corrupt(self.dataset.sample(step, index), name, severity, seed=self.seed * 1000 + self.epoch)
            return make_view(sample, self.cfg, self.keypoints, seed=self.positions[i])
        except (SampleError, CorruptionError):  # a bad sample, or one the corruption cannot take: clean
            return None

    def __getitem__(self, item) -> dict[str, torch.Tensor] | None:
        """Example ``item``: a view's index (this epoch's draw, :meth:`set_epoch`), or (epoch,
        index) as :class:`EpochSampler` gives them, so that loader workers that outlive an epoch
        draw the same as the main process would."""
        if isinstance(item, tuple):
            self.epoch, i = item
        else:
            i = item
        chosen = self.corruption_of(i)
        v = self._corrupted_view(i, *chosen) if chosen is not None else None
        v = v if v is not None else self.view(i)
        if v is None:
            return None
        rng = np.random.default_rng((self.seed, self.epoch if self.augment else 0, i))
        return example(v, self.cfg, rng, self.augment)


class EpochSampler(torch.utils.data.Sampler):
    """``sampler``'s indices as (epoch, index): the epoch travels with each index to the loader's
    persistent workers, whose copy of the views never sees :meth:`TrainingViews.set_epoch`."""

    def __init__(self, sampler) -> None:
        self.sampler, self.epoch = sampler, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        if hasattr(self.sampler, "set_epoch"):
            self.sampler.set_epoch(epoch)

    def __iter__(self):
        return ((self.epoch, int(i)) for i in self.sampler)

    def __len__(self) -> int:
        return len(self.sampler)


def example(v: View, cfg: ModelConfig, rng: np.random.Generator, augment: bool) -> dict[str, torch.Tensor]:
    c = v.cands
    idx = preprocess.draw(c, cfg.n_points, rng)
    if augment and rng.random() < 0.5:  # point dropout: some points replaced by copies of others
        n_drop = int(rng.uniform(0, 0.2) * len(idx))
        drop = rng.choice(len(idx), n_drop, replace=False)
        idx = idx.copy()
        idx[drop] = idx[rng.choice(np.setdiff1d(np.arange(len(idx)), drop), n_drop)]
    rgb_points, image, xyz = None, None, c.xyz[idx]
    if augment:
        gain = rng.uniform(0.75, 1.25, 3) * rng.uniform(0.8, 1.2)
        shift = rng.uniform(-20, 20, 3)
        def jitter(a):
            return np.clip(a.astype(np.float32) * gain + shift, 0, 255).astype(np.uint8)
        rgb_points, image = jitter(c.rgb[idx]), jitter(c.image)
        xyz = xyz + rng.normal(0, 0.001, xyz.shape).astype(np.float32)
    x = preprocess.net_input(c, idx, v.step, cfg.image_scale, rgb_points, image, xyz)
    role = v.role[idx]
    # The offsets themselves, (point - keypoint) / d for each correct keypoint set, are made by the
    # loss (pvra_viz.models.loss.offset_targets): G sets of N x K x 3 would not fit a batch.
    return {
        "xyz": torch.from_numpy(x.xyz), "features": torch.from_numpy(x.features), "uv": torch.from_numpy(x.uv),
        "image": torch.from_numpy(x.image), "step": torch.tensor(v.step, dtype=torch.long),
        "role": torch.from_numpy(role.astype(np.int64)),
        "kp_target": torch.from_numpy(v.kp_target.astype(np.float32)),
        "kp_assembled": torch.from_numpy(v.kp_assembled.astype(np.float32)),
        "diameter": torch.tensor(v.diameter_m, dtype=torch.float32),
        "twist": torch.from_numpy(np.asarray(v.twist, np.float32)),
        "twist_weight": torch.tensor(v.twist_weight, dtype=torch.float32),
    }


# Per-view sets of different sizes (parts with different symmetry groups) are padded to the
# batch's largest by repeating the first set, with a mask saying which entries are real.
_SETS = ("kp_target", "kp_assembled")


def collate(items: list) -> dict[str, torch.Tensor] | None:
    items = [it for it in items if it is not None]
    if not items:
        return None
    out = {k: torch.stack([it[k] for it in items]) for k in items[0] if k not in _SETS}
    for k in _SETS:
        if k not in items[0]:
            continue
        g = max(len(it[k]) for it in items)
        padded, valid = [], torch.zeros(len(items), g, dtype=torch.bool)
        for i, it in enumerate(items):
            sets = it[k]
            valid[i, :len(sets)] = True
            padded.append(torch.cat([sets, sets[:1].expand(g - len(sets), *sets.shape[1:])]) if len(sets) < g else sets)
        out[k] = torch.stack(padded)
        out[f"{k}_valid"] = valid
    return out
