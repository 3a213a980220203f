"""Which kit a dataset opened in the app uses, and the recent-datasets list."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pvra_viz.kits.catalog import load_kit
from pvra_viz.viewer.app import ViewerApp

ROOT = Path(__file__).resolve().parents[2]


def _synth(kit: str, out: Path, fmt: str, views: int = 1) -> Path:
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", kit, "--out", str(out), "--format", fmt,
                    "--views-per-step", str(views), "--width", "96", "--height", "72", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    return out


@pytest.fixture
def app():
    a = ViewerApp(load_kit("demo"), port=0)
    yield a
    a.stop()


def test_a_6dapose_dataset_brings_its_own_kit(app, nema17_spec, tmp_path):
    data = _synth(str(nema17_spec), tmp_path / "n6", "6dapose")
    dataset = app.dataset(str(data))
    assert dataset.layout == "6dapose"
    assert dataset.kit.name == "nema17_reducer"  # not the app's demo kit
    assert app.dataset(str(data)) is dataset  # opened once, shared by every tab
    assert app.recent_datasets()[0] == str(data.resolve())


def test_a_bop_dataset_without_kit_json_uses_the_apps_kit(app, nema17_spec, tmp_path):
    data = _synth(str(nema17_spec), tmp_path / "nb", "bop")
    (data / "kit.json").unlink()
    assert app.dataset(str(data)).kit.name == "demo"  # BOP files name no parts: the app's kit decides
    app.open_kit(nema17_spec)  # the user opens the right kit: the dataset is read again with it
    dataset = app.dataset(str(data))
    assert dataset.layout == "bop" and dataset.kit.name == "nema17_reducer"
    assert dataset.sample(2, 0).target == "housing"


def test_a_view_that_fails_on_a_new_kit_leaves_every_other_view_and_tab_on_it(app, nema17_spec, monkeypatch):
    from tests.viewer.headless_tab import headless_tab

    with headless_tab(app) as a, headless_tab(app) as b:
        seen = []
        first = next(iter(a.panels))

        def broken() -> None:
            raise RuntimeError("this view cannot draw the kit")

        monkeypatch.setattr(a.panels[first], "on_kit_changed", broken)
        for name, panel in list(a.panels.items())[1:] + list(b.panels.items()):
            real = panel.on_kit_changed
            monkeypatch.setattr(panel, "on_kit_changed", lambda real=real, name=name: seen.append(name) or real())
        kit = app.open_kit(str(nema17_spec))
        assert app.kit is kit and kit.name == "nema17_reducer"
        assert len(seen) == len(a.panels) - 1 + len(b.panels)  # every other view of both tabs heard


def test_a_new_kit_reopens_the_bop_dataset_shown_at_its_sample_not_the_path_typed_since(app, nema17_spec, tmp_path):
    from tests.viewer.headless_tab import headless_tab

    data = _synth(str(nema17_spec), tmp_path / "nb", "bop", views=2)
    (data / "kit.json").unlink()
    with headless_tab(app) as tab:
        panel = tab.panels["Dataset"]
        tab.view.value = "Dataset"
        assert panel.open(str(data))
        panel.go(2, 1)
        assert (panel.shown.step, panel.shown.index) == (2, 1)
        panel.path.value = str(tmp_path / "typed_but_not_opened")
        app.open_kit(str(nema17_spec))
        assert panel.clean_dataset.kit.name == "nema17_reducer" and panel.clean_dataset.root == data
        assert (panel.shown.step, panel.shown.index) == (2, 1)
