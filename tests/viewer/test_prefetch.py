"""The Dataset view's loader: each sample's PNGs decoded once while it stays near the shown one,
and the display path asks for no normals."""

from __future__ import annotations

import threading
import time
from collections import Counter

from pvra_viz.viewer.dataset.panel import POINT_CHOICES, PREFETCH_KEEP, SamplePrefetcher

ALL = POINT_CHOICES["all"]  # (n_points, background_grid_points): every pixel


class CountingDataset:
    """Stands in for a reader: records every load (a load = decoding the sample's PNGs)."""

    def __init__(self) -> None:
        self.loads: Counter = Counter()
        self.normals_asked: set = set()
        self.lock = threading.Lock()

    def sample_with_cloud(self, step, index, n_points=None, seed=0, normals=True, background_grid_points=None):
        with self.lock:
            self.loads[(step, index)] += 1
            self.normals_asked.add(normals)
        return f"sample {step}/{index}", f"cloud {step}/{index}"


def _settle(pf: SamplePrefetcher) -> None:
    deadline = time.time() + 10
    while time.time() < deadline:
        with pf._lock:
            if all(f.done() for f in pf._futures.values()):
                return
        time.sleep(0.01)


def test_next_then_previous_decodes_each_sample_once():
    ds = CountingDataset()
    pf = SamplePrefetcher(sanity=lambda sample: {"sanity of": sample})
    try:
        shown = []
        for index in (5, 6, 7, 6, 5, 6):  # Next, Next, Previous, Previous, Next
            sample, cloud, sanity = pf.get(ds, 1, index, ALL)
            shown.append((sample, cloud, sanity.result(timeout=10)))
            _settle(pf)
            pf.prefetch(ds, [(1, index + 1), (1, index - 1)], ALL)
            _settle(pf)
        assert shown[3] == ("sample 1/6", "cloud 1/6", {"sanity of": "sample 1/6"})
        assert max(ds.loads.values()) == 1, ds.loads  # nothing read twice
        assert set(ds.loads) == {(1, i) for i in range(4, 9)}
        assert ds.normals_asked == {False}
        with pf._lock:
            assert len(pf._futures) <= PREFETCH_KEEP
    finally:
        pf.close()


def test_a_jump_loads_now_and_is_kept_for_coming_back():
    ds = CountingDataset()
    pf = SamplePrefetcher(sanity=lambda sample: {})
    try:
        pf.get(ds, 2, 10, ALL)
        _settle(pf)
        pf.prefetch(ds, [(2, 11), (2, 9)], ALL)
        _settle(pf)
        pf.get(ds, 2, 11, ALL)  # Next: prefetched
        _settle(pf)
        pf.prefetch(ds, [(2, 12), (2, 10)], ALL)  # the jumped-to sample is still loaded
        _settle(pf)
        pf.get(ds, 2, 10, ALL)
        assert ds.loads == Counter({(2, 10): 1, (2, 11): 1, (2, 9): 1, (2, 12): 1})
    finally:
        pf.close()


def test_a_step_of_the_severity_slider_finds_its_sample_loaded_as_next_does(tmp_path, monkeypatch):
    """Under a corruption the same sample at the severities beside the shown one is prefetched:
    moving the Severity slider by one loads nothing on the tab's thread (issue 28: switching
    Severity costs no more than Next)."""
    import subprocess
    import sys
    from pathlib import Path

    from pvra_viz.datasets.corrupted import CorruptedDataset
    from pvra_viz.kits.catalog import load_kit
    from pvra_viz.viewer.app import ViewerApp
    from tests.viewer.headless_tab import headless_tab

    data = tmp_path / "tiny"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(data),
                    "--views-per-step", "2", "--width", "96", "--height", "72", "--seed", "3", "--quiet"],
                   cwd=Path(__file__).resolve().parents[2], check=True, capture_output=True, timeout=300)
    reads: list[tuple[str, int, str]] = []  # (thread, severity, sample id) of every corrupted read
    real = CorruptedDataset._sample

    def counted(self, step, index, cloud, measured=None):
        reads.append((threading.current_thread().name, self.severity, self.global_id(step, index)))
        return real(self, step, index, cloud, measured)

    monkeypatch.setattr(CorruptedDataset, "_sample", counted)
    app = ViewerApp(load_kit("demo"), port=0, data=str(data))
    try:
        with headless_tab(app) as session:
            session.view.value = "Dataset"
            panel = session.panels["Dataset"]
            panel.corruption.value = "depth_noise"  # severity 3: loaded on the tab's thread (a jump)
            shown = panel.shown.sample.id
            assert panel.shown.sample.extras["corruption"]["severity"] == 3
            _settle(panel.prefetcher)
            prefetched = {(sev, sid) for name, sev, sid in reads if name.startswith("pvra-prefetch")}
            assert {(2, shown), (4, shown)} <= prefetched
            before = len(reads)
            panel.severity.value = 4
            assert panel.shown.sample.id == shown and panel.shown.sample.extras["corruption"]["severity"] == 4
            on_tab = [r for r in reads[before:] if not r[0].startswith("pvra-prefetch")]
            assert on_tab == []  # the switch read nothing itself: it found the prefetched sample
            assert "Severity 4" in panel.corruption_info.content
    finally:
        app.stop()
