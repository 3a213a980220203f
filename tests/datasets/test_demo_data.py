"""The embedded demo dataset: built once into the cache, reused, rebuilt when the generator changes."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest

from pvra_viz.datasets import demo_data, open_dataset
from pvra_viz.datasets.check import check_dataset
from pvra_viz.datasets.demo_data import DEMO_CONFIG, cache_root, demo_dataset_path

TINY = replace(DEMO_CONFIG, width=64, height=48, views_per_step=1)


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PVRA_VIZ_CACHE", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c"
    monkeypatch.delenv("PVRA_VIZ_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache_root() == tmp_path / "x" / "pvra-viz"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "pvra-viz"


def test_the_demo_dataset_builds_quickly_and_lines_up(monkeypatch, tmp_path):
    monkeypatch.setenv("PVRA_VIZ_CACHE", str(tmp_path))
    t = time.perf_counter()
    path = demo_dataset_path(progress=False)
    built = time.perf_counter() - t
    assert built < 45, f"the demo dataset took {built:.1f} s"
    assert path.parent == tmp_path and (path / demo_data.COMPLETE_FILE).is_file()
    ds = open_dataset(path)
    assert ds.layout == "6dapose" and ds.kit.name == "demo" and len(ds) == 4 * DEMO_CONFIG.views_per_step
    s = ds.sample(1, 0)
    assert (s.width, s.height) == (640, 480)
    result = check_dataset(ds, limit=8, progress=False)
    assert result["failed"] == 0 and result["reproj_mean_mm"] < 1
    mtime = (path / "stage_1" / "rgb" / "0.png").stat().st_mtime_ns
    t = time.perf_counter()
    assert demo_dataset_path(progress=False) == path  # cached: not generated again
    assert time.perf_counter() - t < 1.0
    assert (path / "stage_1" / "rgb" / "0.png").stat().st_mtime_ns == mtime


def test_a_new_generator_version_regenerates(monkeypatch, tmp_path):
    first = demo_dataset_path(progress=False, config=TINY, root=tmp_path)
    monkeypatch.setattr(demo_data, "GENERATOR_VERSION", demo_data.GENERATOR_VERSION + 1)
    second = demo_dataset_path(progress=False, config=TINY, root=tmp_path)
    assert first != second and (second / demo_data.COMPLETE_FILE).is_file()
    assert len(open_dataset(second)) == 4


def test_two_builders_at_once_agree(tmp_path):
    results, errors = [], []

    def build():
        try:
            results.append(demo_dataset_path(progress=False, config=TINY, root=tmp_path))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=build) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(results)) == 1
    assert len(open_dataset(results[0])) == 4
    assert [p.name for p in tmp_path.iterdir()] == [results[0].name]  # no temporary folder left


def test_an_incomplete_folder_is_replaced(tmp_path):
    key = demo_data.demo_key(TINY)
    (tmp_path / key / "stage_1").mkdir(parents=True)  # e.g. copied by hand, half-way
    path = demo_dataset_path(progress=False, config=TINY, root=tmp_path)
    assert path == tmp_path / key and len(open_dataset(path)) == 4


@pytest.mark.parametrize("field", ["noise", "distractors"])
def test_the_demo_uses_domain_randomisation(field):
    assert getattr(DEMO_CONFIG, field)
    assert DEMO_CONFIG.colours == "metal" and DEMO_CONFIG.lighting == "random" and DEMO_CONFIG.layout == "view"
