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

import heapq
import itertools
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
MAX_QUEUED = 32           # predictions waiting to run (each holds its sample, ~2.5 MB); older prefetches dropped first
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
    from pvra_viz.predictors.method_types import PluginsRefused
    from pvra_viz.predictors.methods import resolve_method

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


@dataclass(eq=False)
class _Job:
    """A queued prediction: who still wants it, and where it stands in the queue."""

    key: tuple
    future: Future
    run: Callable[[], Scored] | None  # dropped (set to None) once it runs or is dropped: frees its sample
    priority: int
    order: int                        # larger = asked later; the queue runs the latest first
    wanted_by: set = field(default_factory=set)


_ANYONE = "anyone"  # a request with no viewer (evaluation, Failures view): never withdrawn


class PredictionRunner:
    """One worker thread running predictions; results kept (LRU) per key.

    Keys start with ``(dataset id, sample id)``. The queue is bounded (``max_queued``) and runs
    the shown samples first, the latest asked first (after 300 quick Next clicks the sample on
    screen runs next, not the 299 before it), then prefetches, latest first. A request names
    the ``viewer`` (a tab) that asked; when that viewer shows another sample, or closes, its
    queued requests for samples it no longer shows are withdrawn, and a job nobody wants any more
    is dropped (its future cancelled, never run). When the bound is reached, the oldest prefetch
    (else the oldest shown request) is dropped.

    Done-callbacks of the futures run on the worker thread: they must not take a panel's lock
    (hand the result to the panel's Applier instead), or one busy tab stalls every tab's predictions.
    """

    def __init__(self, max_queued: int = MAX_QUEUED) -> None:
        self.max_queued = max_queued
        self._lock = threading.Condition(threading.Lock())
        self._heap: list[tuple[int, int, _Job]] = []   # (priority, -order, job); stale entries skipped
        self._queued: dict[tuple, _Job] = {}          # key -> job not yet started
        self._order = itertools.count()
        self._futures: OrderedDict[tuple, Future] = OrderedDict()
        self._shows: dict[object, tuple] = {}         # viewer -> (dataset id, sample id) it shows
        self._stopped = False
        self._thread = threading.Thread(target=self._work, name="pvra-predict", daemon=True)
        self._thread.start()

    def get(self, key: tuple, job: Callable[[], Scored], priority: int = PRIORITY_SHOWN,
            viewer: object | None = None) -> Future:
        """The future of ``key``: cached, queued, or queued now. A shown request moves a queued
        prefetch of the same key to the front; a shown request by ``viewer`` withdraws its queued
        requests for other samples."""
        dropped: list[Future] = []
        with self._lock:
            if viewer is not None and priority == PRIORITY_SHOWN:
                self._shows[viewer] = key[:2]
                dropped += self._withdraw(viewer, keep=key[:2])
            wanter = _ANYONE if viewer is None else viewer
            future = self._futures.get(key)
            if future is not None and not future.cancelled():
                self._futures.move_to_end(key)
                queued = self._queued.get(key)
                if queued is not None:
                    queued.wanted_by.add(wanter)
                    if priority <= queued.priority:  # asked again: it goes to the front of its class
                        queued.priority, queued.order = priority, next(self._order)
                        heapq.heappush(self._heap, (queued.priority, -queued.order, queued))
            else:
                future = Future()
                self._futures[key] = future
                while len(self._futures) > CACHE_KEEP:
                    self._futures.popitem(last=False)
                queued = _Job(key, future, job, priority, next(self._order), {wanter})
                self._queued[key] = queued
                heapq.heappush(self._heap, (priority, -queued.order, queued))
                while len(self._queued) > self.max_queued:
                    victim = max(self._queued.values(), key=lambda j: (j.priority, -j.order))
                    dropped.append(self._drop(victim))
                self._lock.notify()
        for f in dropped:  # outside the lock: cancel() runs their callbacks here
            f.cancel()
        return future

    def withdraw(self, viewer: object) -> None:
        """``viewer`` (a closed tab) wants nothing any more: drop what only it asked for."""
        with self._lock:
            self._shows.pop(viewer, None)
            dropped = self._withdraw(viewer, keep=None)
        for f in dropped:
            f.cancel()

    def queued(self) -> int:
        """How many predictions wait to run (the running one not counted)."""
        with self._lock:
            return len(self._queued)

    def _withdraw(self, viewer: object, keep: tuple | None) -> list[Future]:
        """Under the lock: take ``viewer`` off every queued job for a sample other than ``keep``;
        drop the jobs that nobody wants then."""
        dropped = []
        for job in list(self._queued.values()):
            if viewer in job.wanted_by and job.key[:2] != keep:
                job.wanted_by.discard(viewer)
                if not job.wanted_by:
                    dropped.append(self._drop(job))
        return dropped

    def _drop(self, job: _Job) -> Future:
        """Under the lock: forget a queued job (its heap entry is skipped later). The caller
        cancels the returned future once the lock is released."""
        del self._queued[job.key]
        job.run = None
        if self._futures.get(job.key) is job.future:
            del self._futures[job.key]
        return job.future

    def cached(self, key: tuple) -> Scored | None:
        with self._lock:
            future = self._futures.get(key)
        if future is not None and future.done() and not future.cancelled() and future.exception() is None:
            return future.result()
        return None

    def _next_job(self) -> _Job | None:
        with self._lock:
            while True:
                if self._stopped:
                    return None
                while self._heap:
                    _, neg_order, job = heapq.heappop(self._heap)
                    if job.run is not None and -neg_order == job.order and self._queued.get(job.key) is job:
                        del self._queued[job.key]
                        return job
                self._lock.wait()

    def _work(self) -> None:
        while True:
            job = self._next_job()
            if job is None:
                return
            run, job.run = job.run, None
            future = job.future
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = run()
            except Exception as e:  # run_predictor never raises; this is a bug, reported on the future
                future.set_exception(e)
                continue
            del run
            future.set_result(result)  # the boxes are drawn now ...
            complete = getattr(result, "complete", None)
            if callable(complete):
                try:
                    complete()  # ... the caption once it is scored
                except Exception:
                    traceback.print_exc()

    def fulfil(self, key: tuple, result: Scored) -> bool:
        """Give ``key`` a result computed on the way by another job (refine-X running X): a queued
        job for it is taken off the queue, and its future gets ``result``, scored here (the worker
        calls this). False, and nothing changes, when ``key`` already ran or was cancelled."""
        with self._lock:
            future = self._futures.get(key)
            if future is None:
                future = Future()
                self._futures[key] = future
                while len(self._futures) > CACHE_KEEP:
                    self._futures.popitem(last=False)
            elif future.done() or future.running():
                return False
            job = self._queued.pop(key, None)
            if job is not None:
                job.run = None  # its heap entry is skipped
        if not future.set_running_or_notify_cancel():
            return False
        future.set_result(result)
        try:
            result.complete()
        except Exception:
            traceback.print_exc()
        return True

    def forget(self, match: Callable[[tuple], bool]) -> None:
        dropped = []
        with self._lock:
            for job in [j for j in self._queued.values() if match(j.key)]:
                dropped.append(self._drop(job))
            for key in [k for k in self._futures if match(k)]:
                self._futures.pop(key)
        for f in dropped:
            f.cancel()

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            self._lock.notify_all()


def _key(dataset, sample_id: str, method: LoadedMethod) -> tuple:
    return (id(dataset), sample_id, method.name, id(method.predictor))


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

    def prediction(self, dataset, sample, method: LoadedMethod, priority: int = PRIORITY_SHOWN,
                   viewer: object | None = None) -> Future:
        """Future[Scored] of ``method`` on ``sample``, run at most once per (dataset, sample, method).
        ``viewer`` (a tab) asking: its queued work for samples it no longer shows is dropped (the
        future is then cancelled); without one the request is kept until it runs or the queue is full."""
        key = _key(dataset, sample.id, method)
        source = self._shared_source(method)
        if source is None:
            return self.runner.get(key, lambda: run_predictor(method.predictor, method.name, sample), priority, viewer)
        return self.runner.get(key, lambda: self._run_derived(dataset, sample, method, source), priority, viewer)

    def _shared_source(self, method: LoadedMethod) -> LoadedMethod | None:
        """The loaded method that ``method`` derives its prediction from (``refine-X`` or ``icp-X``
        loaded beside X: the same spec), so X runs once per sample for both; None if there is none."""
        derived = method.predictor
        spec = getattr(getattr(derived, "masks", None), "spec", None)
        if spec is None or not callable(getattr(derived, "prediction_with_masks", None)):
            return None
        for other in self.methods():
            if other is not method and getattr(other.predictor, "spec", None) == spec:
                return other
        return None

    def _run_derived(self, dataset, sample, method: LoadedMethod, source: LoadedMethod) -> Scored:
        """On the worker: ``method`` from ``source``'s prediction of ``sample``, the one already made
        if there is one, else made now and handed to ``source``'s own request (never waited for:
        the worker is the one thread that could make it)."""
        key = _key(dataset, sample.id, source)
        given = self.runner.cached(key)
        if given is None:
            given = run_predictor(source.predictor, source.name, sample)
            self.runner.fulfil(key, given)
        t0 = time.perf_counter()
        prediction = method.predictor.prediction_with_masks(sample, given.prediction)
        prediction.method = method.name
        return Scored(prediction, run_ms=given.run_ms + (time.perf_counter() - t0) * 1e3, sample=sample)

    def cached(self, dataset, sample_id: str, method: LoadedMethod) -> Scored | None:
        return self.runner.cached((id(dataset), sample_id, method.name, id(method.predictor)))

    def stop(self) -> None:
        self.runner.stop()
