"""A dataset read through a corruption: the same samples, ids and ground truth, with what a
method sees changed (:mod:`pvra_viz.datasets.corruptions`).

``CorruptedDataset(dataset, "depth_noise", 3)`` is a :class:`Dataset` like any other: every
consumer (evaluate, predict, the viewer) reads it as it reads the clean one. A spec string
``NAME:SEVERITY`` (``depth_noise:3``) names one on a command line.
"""

from __future__ import annotations

import numpy as np

from pvra_viz.datasets.corruptions import CorruptionError, ReadThrough, check_severity, get_corruption
from pvra_viz.datasets.sample import Dataset, PointCloud, Sample, SampleError


def parse_corruption(spec: str) -> tuple[str, int]:
    """``"depth_noise:3"`` -> ("depth_noise", 3); CorruptionError saying the form otherwise."""
    name, sep, severity = str(spec).strip().partition(":")
    if not sep or not severity.strip().isdigit():
        raise CorruptionError(f"corruption {spec!r}: write NAME:SEVERITY, e.g. depth_noise:3")
    get_corruption(name.strip())
    return name.strip(), check_severity(int(severity))


class CorruptedDataset(Dataset):
    """``dataset`` with every sample read through ``corruption`` at ``severity`` (seeded)."""

    def __init__(self, dataset: Dataset, corruption: str, severity: int, seed: int = 0) -> None:
        self.corruption = get_corruption(corruption)
        self.severity = check_severity(severity)
        self.seed = int(seed)
        self.inner = dataset
        # Ids and indexing are the clean dataset's: a sample keeps its id whatever is done to it.
        self.kit, self.root, self.layout, self.steps = dataset.kit, dataset.root, dataset.layout, dataset.steps
        self._groups = dataset._groups
        self.ID_FORMAT, self.ID_RE = dataset.ID_FORMAT, dataset.ID_RE
        self.ID_EXAMPLE, self.LAYOUT_NAME = dataset.ID_EXAMPLE, dataset.LAYOUT_NAME
        self.split = getattr(dataset, "split", None)
        self.warnings = getattr(dataset, "warnings", [])

    @property
    def spec(self) -> str:
        return f"{self.corruption.name}:{self.severity}"

    @property
    def location(self):
        return self.inner.location

    def _sample(self, step: int, index: int, cloud, measured=None) -> tuple[Sample, PointCloud | None]:
        try:
            return self._corrupted(step, index, cloud, measured)
        except CorruptionError as e:  # a sample the corruption cannot take (no colour image): that sample's error
            raise SampleError(f"{self.global_id(step, index)}: {e}") from None

    def _corrupted(self, step: int, index: int, cloud, measured) -> tuple[Sample, PointCloud | None]:
        if measured is not None:
            raise ValueError("a CorruptedDataset reads a clean dataset: corrupt that one, not this")
        if not self.severity:
            return self.inner._sample(step, index, cloud)
        # The reader applies the corruption where it costs least: the depth and intrinsics before it
        # back-projects, the colour on the thread that decodes it; what a depth corruption paints
        # (highlights, an occluder) goes on after, and the cloud takes those pixels' new colours.
        through = ReadThrough(self.corruption.name, self.severity, self.seed, self.global_id(step, index), self.kit,
                              step, index)
        sample, cloud_out = self.inner._sample(step, index, cloud, through)
        if through.finish(sample) and cloud_out is not None:
            cloud_out.rgb = np.take(sample.rgb.reshape(-1, 3), cloud_out.pixel, axis=0)
        return sample, cloud_out

    def __repr__(self) -> str:
        return f"<CorruptedDataset {self.spec} seed {self.seed} of {self.inner!r}>"


__all__ = ["CorruptedDataset", "CorruptionError", "parse_corruption"]
