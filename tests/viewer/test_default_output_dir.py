"""Evaluations started at the same moment (two tabs, two app instances, the start-up background
run) each get their own new folder: the default name is unique and the folder is made exclusively."""

from __future__ import annotations

import threading
from pathlib import Path

from pvra_viz.viewer.evaluation.panel import default_output_dir


def test_evaluations_started_at_once_never_share_a_default_folder(tmp_path):
    parent = tmp_path / "evaluations"
    got: list[Path] = []
    barrier = threading.Barrier(16)

    def start():
        barrier.wait()  # all at the same instant, as far as threads allow
        got.append(default_output_dir(Path("/data/my dataset"), parent))

    threads = [threading.Thread(target=start) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(got) == 16 and len(set(got)) == 16
    assert all(p.parent == parent and p.is_dir() and not any(p.iterdir()) for p in got)
    assert all(p.name.startswith("my_dataset-") for p in got)
    a, b = default_output_dir(Path("d"), parent, prefix="auto-"), default_output_dir(Path("d"), parent, prefix="auto-")
    assert a != b and a.name.startswith("auto-d-") and a.is_dir() and b.is_dir()
