"""Datasets: the 6DAPose and BOP layouts, the synthetic generator, the frame checker, the demo dataset.

``open_dataset(path, kit=None)`` detects the layout and returns a :class:`Dataset` whose samples
(:class:`Sample`) are read lazily by (step, index). Nothing here imports the viewer.
"""

from __future__ import annotations

from pathlib import Path

from pvra_viz.datasets.sample import Dataset, DatasetError, PointCloud, Sample, SampleError
from pvra_viz.kits.catalog import load_kit
from pvra_viz.kits.spec import Kit, KitError

__all__ = ["Dataset", "DatasetError", "PointCloud", "Sample", "SampleError", "open_dataset", "detect_layout"]


def _expected() -> str:
    from pvra_viz.datasets import bop, sixdapose

    return f"expected {sixdapose.EXPECTED}; or {bop.EXPECTED}"


def detect_layout(path: str | Path) -> tuple[str, Path, str | None]:
    """(layout, root, split) of a dataset folder; DatasetError saying what was expected otherwise.

    A BOP split folder (``<root>/train``) is accepted for its root.
    """
    from pvra_viz.datasets import bop, sixdapose

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such folder ({_expected()})")
    if not path.is_dir():
        raise DatasetError(f"{path}: is a file, not a dataset folder ({_expected()})")
    if sixdapose.looks_like(path):
        return "6dapose", path, None
    if bop.looks_like(path):
        return "bop", path, None
    if bop._scene_dirs(path):  # a split folder
        return "bop", path.parent, path.name
    raise DatasetError(f"{path}: not a dataset folder: {_expected()}")


def _resolve_kit(kit: Kit | str | Path | None) -> Kit | None:
    if kit is None or isinstance(kit, Kit):
        return kit
    try:
        return load_kit(kit)
    except KitError as e:
        raise DatasetError(f"cannot load kit {str(kit)!r}: {e}") from e


def open_dataset(path: str | Path, kit: Kit | str | Path | None = None, split: str | None = None) -> Dataset:
    """Open a 6DAPose or BOP dataset folder (layout detected). ``kit``: a Kit, 'demo', a spec file or
    a 6DAPose folder; default: the dataset's own (6DAPose: kit.json or model_meshes/; BOP: kit.json).
    ``split``: the BOP split folder (default: 'train' if present, else the one that exists)."""
    layout, root, found_split = detect_layout(path)
    kit_obj = _resolve_kit(kit)
    if layout == "6dapose":
        from pvra_viz.datasets.sixdapose import SixDAPoseDataset

        return SixDAPoseDataset(root, kit_obj)
    from pvra_viz.datasets.bop import BopDataset

    return BopDataset(root, kit_obj, split=split or found_split)
