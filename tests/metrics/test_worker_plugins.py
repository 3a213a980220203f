"""Issue 27.3: the worker processes of ``evaluate(jobs=N)`` resolve the specs under the decision
the parent's caller made about plugins (code named by a spec), never a wider one."""

from __future__ import annotations

import pytest

from pvra_viz.datasets import open_dataset
from pvra_viz.metrics import evaluate as evaluate_module
from pvra_viz.metrics.evaluate import EvaluationError, evaluate
from pvra_viz.predictors.method_types import MethodError
from pvra_viz.predictors.methods import resolve_method
from tests.tiny_data import tiny_6dapose  # noqa: F401  (fixture)

PLUGIN = "shifted=tests.viewer.perturbed_predictor:make"


@pytest.fixture(autouse=True)
def small_chunks(monkeypatch):
    monkeypatch.setattr(evaluate_module, "CHUNK", 2)  # the tiny set then goes to the workers in 4 tasks


def test_a_spec_that_imports_code_is_refused_unless_the_caller_allows_it(tiny_6dapose):
    with pytest.raises(MethodError, match="plugin"):
        evaluate(tiny_6dapose, [PLUGIN], steps=[1, 2, 3, 4], jobs=2)
    result = evaluate(tiny_6dapose, [PLUGIN], steps=[1, 2, 3, 4], jobs=2, allow_plugins=True)
    assert result.n_done == result.n_samples > 0 and all(s.method == "shifted" for s in result.scores)


def test_workers_do_not_widen_the_decision_of_the_parent(tiny_6dapose):
    """A plugin method handed over already resolved (the app's --model) runs in worker processes
    only if the caller of evaluate allows plugins: the workers re-import it from its spec."""
    method = resolve_method(PLUGIN, tiny_6dapose, allow_plugins=True)
    with pytest.raises(MethodError, match="did not allow plugins"):
        evaluate(tiny_6dapose, [method], steps=[1, 2, 3, 4], jobs=2)
    # And were the parent's check skipped, the workers themselves refuse (they get the decision).
    with pytest.raises(EvaluationError, match="worker process"):
        evaluate_module._run_parallel(open_dataset(tiny_6dapose), [PLUGIN], [(1, 0), (1, 1), (2, 0)], 2,
                                      evaluate_module.EvaluationResult("d", "6dapose", None, "demo", [1], None, [], [], 3),
                                      None, None, False)
    result = evaluate(tiny_6dapose, [method], steps=[1, 2, 3, 4], jobs=2, allow_plugins=True)
    assert result.n_done == result.n_samples
