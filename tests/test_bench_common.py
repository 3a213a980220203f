"""The benches' time budget (bench/_common.py): a wait that never comes true, or a budget spent,
stops the bench within its limit, after printing the figures it measured and one line saying why."""

from __future__ import annotations

import json
import time

import pytest

from bench._common import STOPPED_EXIT, Budget, Stopped, emit, run

pytestmark = pytest.mark.timeout(10)  # a wait that ignores its limit fails here instead of hanging


def _lines(out: str) -> list[dict]:
    return [json.loads(line) for line in out.splitlines()]


def _bench(budget: Budget, wait):
    """A bench that measures one figure, then waits; its report prints what it measured."""
    got = {}

    def measure() -> None:
        got["first"] = 12.5
        wait()
        got["second"] = 1.0

    def report() -> None:
        for name, value in got.items():
            emit(name, value, "ms")

    return lambda: run("bench_test", budget, measure, report)


def test_a_wait_that_never_comes_true_stops_after_its_timeout(capsys):
    budget = Budget(60)
    bench = _bench(budget, lambda: budget.wait_until(lambda: False, "a frame from the browser", timeout_s=0.3))
    t0 = time.monotonic()
    assert bench() == STOPPED_EXIT
    assert time.monotonic() - t0 < 3  # the wait's own timeout, not the 60 s budget
    lines = _lines(capsys.readouterr().out)
    assert lines[0] == {"name": "first", "value": 12.5, "unit": "ms"}  # measured before the stop
    assert len(lines) == 2  # nothing after the wait
    assert lines[1]["stopped"] == "timed out after 0.3 s waiting for a frame from the browser"
    assert lines[1]["bench"] == "bench_test" and lines[1]["budget_s"] == 60


def test_the_budget_cuts_a_longer_wait_short(capsys):
    budget = Budget(0.3)
    bench = _bench(budget, lambda: budget.wait_until(lambda: False, "the boxes", timeout_s=30))
    t0 = time.monotonic()
    assert bench() == STOPPED_EXIT
    assert time.monotonic() - t0 < 3
    first, stop = _lines(capsys.readouterr().out)
    assert first["name"] == "first"
    assert stop["stopped"] == "the 0.3 s budget ran out waiting for the boxes"


def test_a_spent_budget_stops_before_the_next_wait(capsys):
    budget = Budget(0.0)
    bench = _bench(budget, lambda: budget.call("a frame", 30, lambda timeout: pytest.fail("waited past the budget")))
    assert bench() == STOPPED_EXIT
    first, stop = _lines(capsys.readouterr().out)
    assert first["name"] == "first"
    assert stop["stopped"] == "the 0 s budget ran out before waiting for a frame"


def test_a_blocking_call_that_times_out_stops(capsys):
    budget = Budget(60)
    given = []

    def get_render(timeout: float):  # as viser's get_render: raises TimeoutError after `timeout`
        given.append(timeout)
        raise TimeoutError

    bench = _bench(budget, lambda: budget.call("a frame", 0.5, get_render))
    assert bench() == STOPPED_EXIT
    assert given == [0.5]
    assert _lines(capsys.readouterr().out)[-1]["stopped"] == "timed out after 0.5 s waiting for a frame"


def test_a_bench_that_finishes_prints_every_figure_and_no_stop(capsys):
    budget = Budget(60)
    bench = _bench(budget, lambda: budget.wait_until(lambda: True, "nothing", timeout_s=1))
    assert bench() == 0
    assert [line["name"] for line in _lines(capsys.readouterr().out)] == ["first", "second"]


def test_wait_until_returns_the_first_true_value():
    calls = iter([None, 0, {"a"}])
    assert Budget(60).wait_until(lambda: next(calls), "a session", timeout_s=5, poll_s=0.001) == {"a"}
    with pytest.raises(Stopped):
        Budget(60).wait_until(lambda: 0, "a zero", timeout_s=0.05, poll_s=0.001)
