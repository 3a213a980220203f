"""A dataset read through a corruption: the same samples, ids and ground truth, with what a
method sees changed (:mod:`pvra_viz.datasets.corruptions`).

``CorruptedDataset(dataset, "depth_noise", 3)`` is a :class:`Dataset` like any other: every
consumer (evaluate, predict, the viewer) reads it as it reads the clean one. A spec string
``NAME:SEVERITY`` (``depth_noise:3``) names one on a command line.
"""

from __future__ import annotations

import threading

import numpy as np

from pvra_viz.datasets.corruptions import (CorruptionError, Paint, check_severity, get_corruption, has_colour,
                                           missing_input, sample_rng, with_changes)
from pvra_viz.datasets.noise import random_bytes
from pvra_viz.datasets.sample import Dataset, PointCloud, Sample, SampleError


def parse_corruption(spec: str) -> tuple[str, int]:
    """``"depth_noise:3"`` -> ("depth_noise", 3); CorruptionError saying the form otherwise."""
    name, sep, severity = str(spec).strip().partition(":")
    if not sep or not severity.strip().isdigit():
        raise CorruptionError(f"corruption {spec!r}: write NAME:SEVERITY, e.g. depth_noise:3")
    get_corruption(name.strip())
    return name.strip(), check_severity(int(severity))


class ReadThrough:
    """One sample's corruption as a reader applies it (``Dataset._sample(..., measured=this)``):

    - ``this(depth, K, labels)`` on the reading thread, before the back-projection: the depth,
      intrinsics and labels the corruption makes (unchanged for a colour corruption);
    - ``this.colour(rgb)`` on the thread that decodes the colour image: a colour corruption's new
      image; for a depth corruption that paints (highlights, an occluder), the decoded image,
      painted there if the depth is measured already. Whichever thread comes second paints, so
      the painting overlaps the reading thread's back-projection instead of following it. A
      constant image is left as it is, for :meth:`finish` to name;
    - ``this.finish(sample)`` after the read: raises CorruptionError for what the sample lacks,
      paints what was not painted yet (a reader that has no decoding thread) and says whether
      it did (so a cloud made before must take the new colours).

    The same bytes as :func:`corrupt` on the clean sample: the same draws in the same order (a
    paint draws after the measure, and the reading thread draws nothing after the measure).
    """

    def __init__(self, name: str, severity: int, seed: int, sample_id: str, kit, step: int, index: int) -> None:
        self.corruption = c = get_corruption(name)
        self.severity, self.seed = check_severity(severity), int(seed)
        self._level = c.level(self.severity)
        self._rng = sample_rng(sample_id, c.name, self.severity, self.seed)
        self._id, self._kit, self._step, self._index = sample_id, kit, step, index
        self._colourless = False  # the corruption needs colour and met a constant image
        self.colour = self._colour if c.colour is not None else self._decoded
        self._drawn: _FirstBytes | None = None  # the colour corruption's first draw, made ahead
        self._draw_lock = threading.Lock()
        # A depth corruption's paint: set by the measure; applied by whichever of the two threads
        # comes second (the other has left its part under the lock), once, to the decoded image.
        self._paint: Paint | None = None
        self._measured_shape: tuple[int, int] | None = None
        self._image: np.ndarray | None = None  # the decoded image, once the decoding thread has it
        self._painted: np.ndarray | None = None  # the image painted, once it is
        self._paint_lock = threading.Lock()

    def __call__(self, depth, K, labels):
        c = self.corruption
        if c.measure is None:
            if c.draws_bytes_first:  # on the reading thread, while the colour image decodes
                self._first_bytes(int(np.prod(depth.shape[:2])) * 3)
            return depth, K, labels
        stub = Sample(id=self._id, step=self._step, index=self._index, kit=self._kit, rgb=None, depth_m=depth, K=K,
                      T_cam_part={}, labels=labels, source=self._id)
        out, paint = c.measure(stub, self._level, self._rng)
        with self._paint_lock:
            self._paint, self._measured_shape = paint, out.depth_m.shape[:2]
            image = self._image  # decoded already: this thread paints it
        if image is not None:
            self._paint_image(image)
        return out.depth_m, out.K, out.labels

    def _first_bytes(self, n: int) -> _FirstBytes:
        with self._draw_lock:  # whichever thread comes first draws; the other finds them
            if self._drawn is None:
                self._drawn = _FirstBytes(self._rng, random_bytes(self._rng, n))
            return self._drawn

    def _colour(self, rgb: np.ndarray) -> np.ndarray:
        if not has_colour(rgb):
            self._colourless = True
            return rgb
        rng = self._first_bytes(rgb.size) if self.corruption.draws_bytes_first else self._rng
        return self.corruption.colour(rgb, self._level, rng)

    def _decoded(self, rgb: np.ndarray) -> np.ndarray:
        """On the decoding thread: paint ``rgb`` (its own new array) if the measure is done."""
        with self._paint_lock:
            self._image = rgb
            measured = self._measured_shape is not None
        if measured:
            self._paint_image(rgb)
        return rgb

    def _paint_image(self, rgb: np.ndarray) -> None:
        """Paint the decoded image in place; left for the reader and :meth:`finish` to judge where it
        is not this depth's size (the reader names that) or is constant and colour is needed."""
        if self._paint is None or rgb.shape[:2] != self._measured_shape or not rgb.flags.c_contiguous:
            return
        if "colour" in self.corruption.needs and not has_colour(rgb):
            self._colourless = True
            return
        self._painted = self._paint(rgb)

    def finish(self, sample: Sample) -> bool:
        c = self.corruption
        missing = missing_input(c, with_changes(sample, rgb=None)) if self._colourless else \
            missing_input(c, sample) if self._paint is not None and self._painted is None else None
        if missing is not None:
            raise CorruptionError(missing)
        sample.extras = {**sample.extras, "corruption": {"name": c.name, "severity": self.severity, "seed": self.seed}}
        if self._paint is None or (self._painted is not None and self._painted is sample.rgb):
            return False  # nothing to paint, or painted before the cloud took its colours
        sample.rgb = self._paint(sample.rgb)
        return True


class _FirstBytes:
    """A generator whose first ``bytes(n)`` were drawn already (by :class:`ReadThrough`'s reading
    thread): handed out once when the size matches; every other draw is the generator's own. (A
    colour image of another size than its depth is that sample's error whatever it draws.)"""

    def __init__(self, rng: np.random.Generator, first: np.ndarray) -> None:
        self._rng, self._first = rng, first

    def bytes(self, n: int) -> np.ndarray:  # (n,) uint8, as :func:`random_bytes` gives them
        first, self._first = self._first, None
        return first if first is not None and len(first) == n else random_bytes(self._rng, n)

    def __getattr__(self, name):
        return getattr(self._rng, name)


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


__all__ = ["CorruptedDataset", "CorruptionError", "ReadThrough", "parse_corruption"]
