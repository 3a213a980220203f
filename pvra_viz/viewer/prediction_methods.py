"""The methods loaded into the app (checkpoints, plugins, prediction files) and the predictions
they made, shared by every browser tab.

A method is anything that implements :class:`pvra_viz.predictors.Predictor`; how a checkpoint,
a ``package.module:factory`` plugin or a prediction file becomes one is decided by
``pvra_viz.predictors.methods.resolve_method`` (the same resolution ``evaluate`` uses), so the
viewer never parses a model file itself. Predictions run on one worker thread (the machine has
two cores; a second worker would slow the shown sample down) with the shown sample first and
Next / Previous prefetches after it, and each result is scored once with ``pvra_viz.metrics``
and kept per (dataset, sample, method).
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
import traceback
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pvra_viz.predictors import Prediction, Predictor, failed

CACHE_KEEP = 64           # predictions kept (one with its votes is a few MB at N = 12288)
PRIORITY_SHOWN = 0        # the sample a tab shows runs before any prefetch
PRIORITY_PREFETCH = 1


class MethodLoadError(Exception):
    """A method that cannot be loaded; the message names the file or spec and why."""


@dataclass
class LoadedMethod:
    name: str
    predictor: Predictor
    source: str      # what the user gave: a path, a module:factory, NAME=FILE
    slot: int        # draw order: 0 gets the paper's colours, later ones lighter shades


@dataclass
class Scored:
    """A prediction with its per-sample scores (``pvra_viz.metrics.SampleScore``), or why they
    are missing. The worker hands the prediction over first (its boxes are drawn at once) and
    scores it right after: ``when_scored`` callbacks run then."""

    prediction: Prediction
    scores: object | None = None
    score_error: str | None = None
    run_ms: float = 0.0
    sample: object | None = None  # kept only until scored
    _scored: threading.Event = field(default_factory=threading.Event)
    _callbacks: list = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def is_scored(self) -> bool:
        return self._scored.is_set()

    def complete(self) -> None:
        """Score the prediction (on the worker thread), then tell whoever waits."""
        if self.sample is not None and not self._scored.is_set():
            try:
                self.scores = score(self.sample, self.prediction)
            except Exception as e:  # metrics failing on a bad pose: the boxes are still worth drawing
                self.score_error = f"{type(e).__name__}: {e}"
        self.sample = None
        with self._lock:
            self._scored.set()
            callbacks, self._callbacks = self._callbacks, []
        for callback in callbacks:
            callback()

    def when_scored(self, callback: Callable[[], None]) -> None:
        with self._lock:
            if not self._scored.is_set():
                self._callbacks.append(callback)
                return
        callback()


def load_method(kind: str, value: str, dataset=None, kit=None, *, allow_plugins: bool = False) -> Predictor:
    """A Predictor from a command-line or GUI spec. ``kind``: 'checkpoint' (a file), 'model'
    ('package.module:factory'), 'predictions' ('NAME=FILE', or a built-in NAME such as ``gt``) or
    'auto' (what the text looks like). Prediction files are checked against ``dataset``.
    ``allow_plugins``: only the command line (``--model``) passes True; without it a
    module:factory (in any kind, also inside NAME=...) is refused and nothing is imported, so
    what a browser types or a report.json names never runs code.
    Raises MethodLoadError naming ``value`` and the reason; nothing of a refused file is run."""
    from pvra_viz.predictors.methods import PluginsRefused, resolve_method

    value = value.strip()
    if not value:
        raise MethodLoadError("no method given: type a checkpoint file, a prediction file (NAME=FILE) or a built-in name")
    if kind == "auto":
        kind = guess_kind(value)
    if kind == "model" and not allow_plugins:
        raise MethodLoadError(plugin_refusal(value))
    spec = method_spec(kind, value)
    try:
        method = resolve_method(spec, dataset, kit=kit, allow_plugins=allow_plugins)
    except PluginsRefused:
        raise MethodLoadError(plugin_refusal(value)) from None
    except Exception as e:  # MethodError (bad file, refused pickle, other kit), a plugin's own error
        text = str(e)
        raise MethodLoadError(text if value in text else f"{value}: {text}") from e
    return _checked(method, value)


def plugin_refusal(value: str) -> str:
    return (f"{value}: a plugin (package.module:factory) is loaded only from the command line: start the app "
            "with --model package.module:factory. Here: a checkpoint file, a prediction file (NAME=FILE) or a "
            "built-in name (gt, pvra, icp-gt).")


def guess_kind(value: str) -> str:
    """'predictions' for NAME=FILE (and a bare built-in name), 'model' for package.module:factory,
    else 'checkpoint' (a file)."""
    if "=" in value or (value.replace("-", "_").isidentifier() and not Path(value).exists()):
        return "predictions"
    head, sep, tail = value.partition(":")
    if sep and tail.isidentifier() and all(p.isidentifier() for p in head.split(".")) and not Path(value).exists():
        return "model"
    return "checkpoint"


def method_spec(kind: str, value: str) -> str:
    """The ``--pred NAME[=VALUE]`` text resolve_method reads: a checkpoint is named after its file,
    a plugin after its factory."""
    if kind == "predictions":
        return value
    if kind == "model":
        return f"{_safe_name(value.rpartition(':')[2])}={value}"
    from pvra_viz.predictors.methods import CHECKPOINT_SUFFIXES

    stem = Path(value).name
    for suffix in sorted(CHECKPOINT_SUFFIXES, key=len, reverse=True):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    return f"{_safe_name(stem)}={value}"


def _safe_name(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "method"


def _checked(predictor, value: str) -> Predictor:
    if not isinstance(predictor, Predictor) or not callable(getattr(predictor, "predict", None)):
        raise MethodLoadError(f"{value}: {type(predictor).__name__} is not a Predictor (it needs a name and predict(sample))")
    return predictor


def score(sample, prediction: Prediction):
    """The metrics module's per-sample scores of a prediction (MSSD target / assembly in mm,
    e_step, pass at 0.15 d, SSA); raises what it raises."""
    from pvra_viz.metrics import score_sample

    return score_sample(sample, prediction)


def run_predictor(predictor: Predictor, name: str, sample) -> Scored:
    """predict(), never raising: a predictor that raises is a failure with its reason. The result
    is scored by ``Scored.complete`` (the runner calls it once the prediction is handed over)."""
    t0 = time.perf_counter()
    try:
        prediction = predictor.predict(sample)
        if not isinstance(prediction, Prediction):
            prediction = failed(sample, name, f"predict() returned {type(prediction).__name__}, not a Prediction")
    except Exception as e:  # a plugin's bug: shown as this sample's failure, the app keeps going
        traceback.print_exc()
        prediction = failed(sample, name, f"predict() raised {type(e).__name__}: {e}")
    run_ms = (time.perf_counter() - t0) * 1e3
    prediction.method = name  # the name the app shows (two checkpoints may call themselves the same)
    return Scored(prediction, run_ms=run_ms, sample=sample)


class PredictionRunner:
    """One worker thread running predictions by priority; results kept (LRU) per key."""

    def __init__(self) -> None:
        self._queue: queue.PriorityQueue = queue.PriorityQueue()
        self._order = itertools.count()
        self._futures: OrderedDict[tuple, Future] = OrderedDict()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._work, name="pvra-predict", daemon=True)
        self._stopped = False
        self._thread.start()

    def get(self, key: tuple, job: Callable[[], Scored], priority: int = PRIORITY_SHOWN) -> Future:
        """The future of ``key``: cached, queued, or queued now. A shown request moves a queued
        prefetch of the same key to the front."""
        with self._lock:
            future = self._futures.get(key)
            if future is not None and not future.cancelled():
                self._futures.move_to_end(key)
                if priority == PRIORITY_SHOWN and not future.done() and not future.running():
                    # queued as a prefetch: queue it again at the front; the worker skips the later copy
                    self._queue.put((priority, next(self._order), key, future, job))
                return future
            future = Future()
            self._futures[key] = future
            while len(self._futures) > CACHE_KEEP:
                self._futures.popitem(last=False)
            self._queue.put((priority, next(self._order), key, future, job))
            return future

    def cached(self, key: tuple) -> Scored | None:
        with self._lock:
            future = self._futures.get(key)
        if future is not None and future.done() and not future.cancelled() and future.exception() is None:
            return future.result()
        return None

    def _work(self) -> None:
        while True:
            priority, _, key, future, job = self._queue.get()
            if job is None:
                return
            if future.done() or future.running():
                continue
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = job()
            except Exception as e:  # run_predictor never raises; this is a bug, reported on the future
                future.set_exception(e)
                continue
            future.set_result(result)  # the boxes are drawn now ...
            complete = getattr(result, "complete", None)
            if callable(complete):
                try:
                    complete()  # ... the caption once it is scored
                except Exception:
                    traceback.print_exc()

    def forget(self, match: Callable[[tuple], bool]) -> None:
        with self._lock:
            for key in [k for k in self._futures if match(k)]:
                self._futures.pop(key)

    def stop(self) -> None:
        self._stopped = True
        self._queue.put((-1, -1, None, None, None))


class MethodRegistry:
    """The loaded methods, shared by every tab; listeners hear when the list changes."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._methods: dict[str, LoadedMethod] = {}
        self.listeners: list[Callable[[], None]] = []
        self.runner = PredictionRunner()
        self.start_messages: list[tuple[str, str, bool]] = []  # (title, body, error) shown to each new tab
        self.notifiers: list[Callable[[str, str, bool], None]] = []  # the open tabs' notify(title, body, error)
        self.default_note: str | None = None  # why no method is loaded, when none was asked for

    def methods(self) -> list[LoadedMethod]:
        with self._lock:
            return sorted(self._methods.values(), key=lambda m: m.slot)

    def get(self, name: str) -> LoadedMethod | None:
        with self._lock:
            return self._methods.get(name)

    def add(self, predictor: Predictor, source: str) -> LoadedMethod:
        """Add a loaded Predictor; a name already taken gets a suffix (two checkpoints of one run)."""
        with self._lock:
            base = str(getattr(predictor, "name", "") or "method")
            name = base
            for i in itertools.count(2):
                if name not in self._methods:
                    break
                name = f"{base} ({i})"
            used = {m.slot for m in self._methods.values()}
            slot = next(i for i in itertools.count() if i not in used)
            method = LoadedMethod(name, predictor, source, slot)
            self._methods[name] = method
        self._changed()
        return method

    def load(self, kind: str, value: str, dataset=None, kit=None, *, allow_plugins: bool = False) -> LoadedMethod:
        """Load and add; raises MethodLoadError (the registry is unchanged then). ``allow_plugins``:
        see :func:`load_method` (only the command line passes True)."""
        return self.add(load_method(kind, value, dataset=dataset, kit=kit, allow_plugins=allow_plugins), value)

    def remove(self, name: str) -> None:
        with self._lock:
            method = self._methods.pop(name, None)
        if method is not None:
            self.runner.forget(lambda key: key[2] == name)
            self._changed()

    def notify_all(self, title: str, body: str, error: bool = False) -> None:
        for notify in list(self.notifiers):
            try:
                notify(title, body, error)
            except Exception:  # a tab closing meanwhile
                pass

    def _changed(self) -> None:
        for listener in list(self.listeners):
            try:
                listener()
            except Exception:  # one broken tab must not stop the others hearing
                traceback.print_exc()

    def prediction(self, dataset, sample, method: LoadedMethod, priority: int = PRIORITY_SHOWN) -> Future:
        """Future[Scored] of ``method`` on ``sample``, run at most once per (dataset, sample, method)."""
        key = (id(dataset), sample.id, method.name, id(method.predictor))
        return self.runner.get(key, lambda: run_predictor(method.predictor, method.name, sample), priority)

    def cached(self, dataset, sample_id: str, method: LoadedMethod) -> Scored | None:
        return self.runner.cached((id(dataset), sample_id, method.name, id(method.predictor)))

    def stop(self) -> None:
        self.runner.stop()
