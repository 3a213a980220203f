"""An evaluation output folder as the views read it: what its report.json says, and its samples
as its methods saw them (its dataset, read through its corruption when it has one). Shared by
the Failures view, the Evaluation view's 3D area and the link to the Dataset view."""

from __future__ import annotations

import json
from pathlib import Path


def read_evaluation_info(folder: Path) -> dict:
    """What report.json says about the run (dataset path, methods), {} if it says nothing."""
    try:
        data = json.loads((folder / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def evaluation_dataset(info: dict) -> str | None:
    """The dataset folder an evaluation ran on, if report.json names it."""
    for key in ("dataset", "data", "dataset_path"):
        value = info.get(key)
        if isinstance(value, dict):
            value = value.get("path") or value.get("root")
        if isinstance(value, str) and value:
            return value
    return None


def same_dataset(dataset, path: str) -> bool:
    try:
        return Path(path).expanduser().resolve() == Path(dataset.root).resolve()
    except OSError:
        return False


def evaluation_samples(session, info: dict):
    """The dataset an evaluation ran on, read through its corruption (report.json's), the Dataset
    view's open dataset when it is the same one (so they share their caches). Raises what opening
    raises (DatasetError, CorruptionError, ...), each naming the folder or the field."""
    app = session.app
    wanted = evaluation_dataset(info)
    dataset_panel = session.panels.get("Dataset")
    clean = getattr(dataset_panel, "clean_dataset", None)
    if clean is None or (wanted is not None and not same_dataset(clean, wanted)):
        clean = next((ds for ds in list(getattr(app, "_datasets", {}).values())  # the start-up thread's reader
                      if wanted is not None and same_dataset(ds, wanted)), None)
    if clean is None:
        clean = app.dataset(wanted or (dataset_panel.path.value if dataset_panel else "demo"))
    return app.read_through(clean, info.get("corruption"))
