"""The plugin contract as the docs show it: the example in docs/models-and-training.md, copied
from the page, runs."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from pvra_viz.metrics.errors import score_sample
from pvra_viz.predictors.methods import resolve_method

PAGE = Path(__file__).resolve().parents[2] / "docs" / "models-and-training.md"


def test_the_docs_plugin_example_runs_through_pred(tmp_path, demo_small_dataset, monkeypatch):
    text = PAGE.read_text()
    m = re.search(r"<!-- plugin-example: (\w+\.py) -->\s*```python\n(.*?)```", text, re.S)
    assert m, f"{PAGE} has no plugin example block"
    (tmp_path / m.group(1)).write_text(m.group(2))
    monkeypatch.syspath_prepend(str(tmp_path))
    method = resolve_method(f"mine={Path(m.group(1)).stem}:factory", demo_small_dataset, allow_plugins=True)
    assert method.kind == "plugin"
    sample = demo_small_dataset.sample(1, 0)
    pred = method.prediction(sample)
    assert pred.failure is None and pred.method == "mine"
    assert pred.T_cam_target.shape == (4, 4) and len(pred.pixel) == len(pred.role)
    score = score_sample(sample, pred)
    assert score.e_step is not None and score.ssa is not None
    sys.modules.pop(Path(m.group(1)).stem, None)


def test_a_plugin_that_is_not_a_predictor_is_refused(tmp_path, monkeypatch):
    (tmp_path / "not_a_predictor.py").write_text("def factory():\n    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import pytest

    from pvra_viz.predictors.method_types import MethodError

    with pytest.raises(MethodError, match="returned int, which is not a Predictor"):
        resolve_method("x=not_a_predictor:factory", allow_plugins=True)
    with pytest.raises(MethodError, match="cannot import 'no_such_module_here'"):
        resolve_method("x=no_such_module_here:factory", allow_plugins=True)
