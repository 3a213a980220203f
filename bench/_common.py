"""Shared by the bench scripts: one JSON line per figure, median timings."""

from __future__ import annotations

import json
import time

import numpy as np


def emit(name: str, value: float, unit: str, digits: int = 3, **extra) -> None:
    """Print one figure as a JSON line (name, value, unit, and e.g. reference, ratio = ours / reference)."""
    print(json.dumps({"name": name, "value": round(value, digits), "unit": unit, **extra}), flush=True)


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of fn() in ms, after warm-up calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000.0)
    return float(np.median(times))
