"""Score methods on a dataset: the engine behind ``pvra-viz evaluate`` and the viewer's
evaluation panel.

``evaluate(dataset, methods, ...)`` reads each sample once, asks every method for its Prediction
(:meth:`pvra_viz.predictors.method_types.Method.prediction`, which never raises), scores it
(:func:`pvra_viz.metrics.errors.score_sample`) and returns an :class:`EvaluationResult` holding
every per-sample score; Table 2's figures are computed from those (``overall()``, ``per_step()``).
A sample that cannot be read is recorded with its error and counted for no method. With
``jobs > 1`` the samples are spread over worker processes (spawned: safe beside threads and
torch), each of which opens the dataset and resolves the methods from their spec strings again.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence


from pvra_viz.metrics.errors import SampleScore, ground_truth_poses, score_sample
from pvra_viz.metrics.summary import summarise

CHUNK = 8  # samples per task given to a worker process (small: Stop answers quickly)


class EvaluationError(RuntimeError):
    """An evaluation that could not run to its end (not a bad sample or method: those are results)."""


@dataclass
class MethodInfo:
    name: str
    spec: str | None = None
    kind: str = "predictor"
    source: str = ""


@dataclass
class EvaluationResult:
    """Every (sample, method) score of one evaluation, and what it was run on."""

    dataset: str                    # the dataset's folder
    layout: str
    split: str | None
    kit: str                        # the kit's name
    steps: list[int]
    limit: int | None
    methods: list[MethodInfo]
    scores: list[SampleScore]       # sample by sample (dataset order), methods in order
    n_samples: int                  # samples asked for (after --steps and --limit)
    unreadable: dict[str, str] = field(default_factory=dict)  # sample id -> why it could not be read
    stopped: bool = False           # stopped before every sample was scored
    elapsed_s: float = 0.0
    accuracy_interval: str = "wilson"  # the accuracies' 95 % interval: 'wilson' or 'clopper-pearson' (exact)
    corruption: dict | None = None  # {"name", "severity", "seed"} when the dataset was read through a corruption

    @property
    def method_names(self) -> list[str]:
        return [m.name for m in self.methods]

    @property
    def n_done(self) -> int:
        """Samples scored (read or found unreadable) so far."""
        return len({s.sample_id for s in self.scores})

    def scores_of(self, method: str, step: int | None = None) -> list[SampleScore]:
        return [s for s in self.scores if s.method == method and (step is None or s.step == step)]

    def overall(self) -> dict[str, dict]:
        """Table 2's figures per method over every scored sample."""
        return {m: summarise(self.scores_of(m), accuracy_interval=self.accuracy_interval) for m in self.method_names}

    def per_step(self) -> dict[int, dict[str, dict]]:
        """The same per assembly step."""
        steps = sorted({s.step for s in self.scores})
        return {t: {m: summarise(self.scores_of(m, t), accuracy_interval=self.accuracy_interval)
                    for m in self.method_names} for t in steps}


ProgressFn = Callable[[int, int], None]


def _stop_requested(stop) -> bool:
    if stop is None:
        return False
    is_set = getattr(stop, "is_set", None)
    return bool(is_set() if callable(is_set) else stop())


def select_keys(dataset, steps: Sequence[int] | None = None, limit: int | None = None) -> list[tuple[int, int]]:
    """(step, index) of the samples to score: the given steps (default all), and ``limit`` of them
    spread evenly (every step represented), as check-data picks them."""
    if steps is not None:
        unknown = sorted(set(steps) - set(dataset.steps))
        if unknown:
            raise ValueError(f"{dataset.location}: no step {', '.join(map(str, unknown))} "
                             f"(the dataset has steps {', '.join(map(str, dataset.steps))})")
    from pvra_viz.datasets.check import pick_keys

    return pick_keys(dataset, limit, [k for k in dataset.keys() if steps is None or k[0] in set(steps)])


def score_key(dataset, methods, key: tuple[int, int]) -> tuple[list[SampleScore], str | None, str | None]:
    """(scores of every method, unreadable sample id, its error) for one sample; never raises for
    a bad sample or method."""
    return score_keys(dataset, methods, [key])[0][1:]


def _unreadable(dataset, methods, key, e) -> tuple[list[SampleScore], str, str]:
    step, index = key
    sample_id = dataset.global_id(step, index)
    st = dataset.kit.step(step)
    error = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    return ([SampleScore(sample_id=sample_id, method=m.name, step=step, target=st.target, base=st.base,
                         failure=f"the sample could not be read: {error}", roles_failure="the sample could not be read",
                         readable=False) for m in methods], sample_id, error)


def _same_method(a, b) -> bool:
    """Whether ``a`` and ``b`` are one method: the same object, or resolved from the same --pred
    text. ``icp-X=FILE`` beside ``X=OTHER`` names its source X too, but predicts from FILE."""
    return a is b or (a.spec is not None and a.spec == getattr(b, "spec", None))


def score_keys(dataset, methods, keys: list[tuple[int, int]]) -> list[tuple[tuple[int, int], list[SampleScore],
                                                                           str | None, str | None]]:
    """(key, scores of every method, unreadable sample id, its error) for each of ``keys``, each
    method run on the readable samples together (a network runs them as one batch); never raises
    for a bad sample or method."""
    from pvra_viz.datasets import SampleError

    read: dict = {}
    unreadable: dict = {}
    for key in keys:
        try:
            sample = dataset.sample(*key)
            ground_truth_poses(sample)  # a sample without its target's or base's pose cannot be scored
            read[key] = sample
        except (SampleError, KeyError) as e:
            unreadable[key] = _unreadable(dataset, methods, key, e)
    samples = list(read.values())
    position = {key: i for i, key in enumerate(read)}
    done: dict = {}  # method name -> its predictions of ``samples``
    listed = {m.name: m for m in methods}
    for m in methods:
        masks_from = getattr(m, "masks_from", None)
        if masks_from in done and hasattr(m, "prediction_with_masks") and _same_method(listed[masks_from], m.masks):
            # icp-X beside X: reuse X's roles instead of running X (a network) a second time.
            done[m.name] = [m.prediction_with_masks(s, p) for s, p in zip(samples, done[masks_from])]
        else:
            done[m.name] = m.predictions(samples) if len(samples) > 1 else [m.prediction(s) for s in samples]
    out = []
    for key in keys:
        if key in unreadable:
            out.append((key, *unreadable[key]))
            continue
        i = position[key]
        sample, scores = read[key], []
        for m in methods:
            prediction = done[m.name][i]
            try:
                scores.append(score_sample(sample, prediction))
            except Exception as e:  # a prediction the metrics cannot use (e.g. a singular matrix) is its failure
                scores.append(SampleScore(sample_id=sample.id, method=m.name, step=sample.step, target=sample.target,
                                          base=sample.base, time_s=prediction.time_s,
                                          failure=f"cannot be scored: {type(e).__name__}: {e}",
                                          roles_failure="cannot be scored"))
        out.append((key, scores, None, None))
    return out


def evaluate(dataset, methods: Sequence, steps: Sequence[int] | None = None, limit: int | None = None,
             jobs: int = 1, progress: ProgressFn | None = None, stop=None, kit=None,
             split: str | None = None, allow_plugins: bool = False, batch: int = 1,
             device: str | None = None) -> EvaluationResult:
    """Score every method on the dataset's samples.

    ``dataset``: a Dataset or a folder (opened with ``kit`` and ``split``). ``methods``: Method
    objects or ``--pred`` spec strings (resolved against the dataset; MethodError names a bad
    one). ``steps``: the assembly steps (default all); ``limit``: that many samples spread over
    them. ``jobs``: worker processes (needs methods with a spec). ``progress(done, total)`` is
    called after every sample; ``stop`` (a callable, or an object with ``is_set()`` such as a
    threading.Event) ends the run early: the result holds what was scored and ``stopped`` is True.
    ``allow_plugins``: whether a spec may import code (``package.module:factory``), the caller's
    decision (True only for what a user typed on a command line); the worker processes of
    ``jobs`` resolve the specs under the same decision, never a wider one. ``batch``: samples
    each method runs on at once (a checkpoint's network sees them as one batch); ``device``: where
    the networks of checkpoints named by spec run (default cpu).
    """
    from pvra_viz.datasets import open_dataset
    from pvra_viz.predictors.method_types import Method, MethodError
    from pvra_viz.predictors.methods import method_from_predictor, resolve_methods

    t0 = time.perf_counter()
    if batch < 1:
        raise ValueError(f"batch {batch}: expected 1 or more samples")
    if device is not None:
        from pvra_viz.predictors.pvra import use_device

        use_device(device)
    if isinstance(dataset, (str, os.PathLike)):
        dataset = open_dataset(dataset, kit=kit, split=split)
    specs = [m for m in methods if isinstance(m, str)]
    resolved = resolve_methods(specs, dataset, allow_plugins=allow_plugins) if specs else []
    it = iter(resolved)
    method_objs: list[Method] = [next(it) if isinstance(m, str) else method_from_predictor(m) for m in methods]
    names = [m.name for m in method_objs]
    if len(set(names)) != len(names):
        raise ValueError(f"two methods share a name: {names}")
    keys = select_keys(dataset, steps, limit)
    result = EvaluationResult(
        dataset=str(dataset.root), layout=dataset.layout, split=getattr(dataset, "split", None), kit=dataset.kit.name,
        steps=sorted({k[0] for k in keys}), limit=limit,
        methods=[MethodInfo(m.name, m.spec, m.kind, m.source) for m in method_objs], scores=[], n_samples=len(keys),
        corruption=None if corruption_of(dataset) is None else dict(zip(("name", "severity", "seed"), corruption_of(dataset))))
    try:
        if jobs > 1 and len(keys) > CHUNK:
            missing = [m.name for m in method_objs if not m.spec]
            if missing:
                raise ValueError(f"jobs > 1 rebuilds each method in a worker process from its --pred spec; "
                                 f"{', '.join(missing)} has none (run it with jobs=1)")
            plugins = [m.name for m in method_objs if m.kind == "plugin"]
            if plugins and not allow_plugins:
                raise MethodError(f"jobs > 1 imports the code of {', '.join(plugins)} again in each worker process, "
                                  "and this caller did not allow plugins (allow_plugins); run it with jobs=1")
            _run_parallel(dataset, [m.spec for m in method_objs], keys, jobs, result, progress, stop, allow_plugins,
                          batch, device)
        else:
            done = 0
            for start in range(0, len(keys), batch):
                if _stop_requested(stop):
                    result.stopped = True
                    break
                for _, scores, bad_id, error in score_keys(dataset, method_objs, keys[start:start + batch]):
                    result.scores.extend(scores)
                    if bad_id is not None:
                        result.unreadable[bad_id] = error
                    done += 1
                    if progress is not None:
                        progress(done, len(keys))
    finally:
        for m in resolved:  # the methods evaluate resolved itself (files it opened)
            m.close()
    result.elapsed_s = time.perf_counter() - t0
    return result


# ---------------------------------------------------------------------------------------------
# Worker processes

_WORKER: dict = {}


def _worker_init(root: str, kit, split: str | None, specs: list[str], allow_plugins: bool,
                 corruption: tuple[str, int, int] | None = None, batch: int = 1, device: str | None = None) -> None:
    from pvra_viz.allocator import keep_freed_memory
    from pvra_viz.datasets import open_dataset
    from pvra_viz.predictors.methods import resolve_methods

    keep_freed_memory()  # as the parent command has it (a spawned worker starts with malloc's defaults)
    dataset = open_dataset(root, kit=kit, split=split)
    if corruption is not None:  # the parent's dataset was read through a corruption: so is the worker's
        from pvra_viz.datasets.corrupted import CorruptedDataset

        dataset = CorruptedDataset(dataset, *corruption)
    _WORKER["dataset"], _WORKER["batch"] = dataset, batch
    if device is not None:
        from pvra_viz.predictors.pvra import use_device

        use_device(device)
    # The parent's caller decided whether a spec may import code; the decision travels here with
    # the specs (a worker never widens it).
    _WORKER["methods"] = resolve_methods(specs, dataset, allow_plugins=allow_plugins)


def corruption_of(dataset) -> tuple[str, int, int] | None:
    """(name, severity, seed) of a dataset read through a corruption, None for a clean one."""
    c = getattr(dataset, "corruption", None)
    return None if c is None else (c.name, dataset.severity, dataset.seed)


def _worker_run(keys: list[tuple[int, int]]) -> list[tuple[tuple[int, int], list[SampleScore], str | None, str | None]]:
    dataset, methods, batch = _WORKER["dataset"], _WORKER["methods"], _WORKER["batch"]
    return [row for i in range(0, len(keys), batch) for row in score_keys(dataset, methods, keys[i:i + batch])]


def _run_parallel(dataset, specs: list[str], keys, jobs: int, result: EvaluationResult, progress, stop,
                  allow_plugins: bool, batch: int = 1, device: str | None = None) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    chunks = [keys[i:i + CHUNK] for i in range(0, len(keys), CHUNK)]
    ctx = multiprocessing.get_context("spawn")
    by_key: dict[tuple[int, int], list[SampleScore]] = {}
    done = 0
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(chunks)), mp_context=ctx, initializer=_worker_init,
                               initargs=(str(dataset.root), dataset.kit, getattr(dataset, "split", None), specs,
                                         allow_plugins, corruption_of(dataset), batch, device))
    try:
        try:
            pending = {pool.submit(_worker_run, c) for c in chunks}
        except BrokenProcessPool as e:  # a worker could not start (its initialiser failed)
            raise EvaluationError(f"the worker processes of --jobs {jobs} could not start: {e}; "
                                  "run with --jobs 1 to see the error") from None
        while pending:
            if _stop_requested(stop):
                result.stopped = True
                break
            finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in finished:
                try:
                    chunk = fut.result()
                except BrokenProcessPool as e:  # a worker died (killed, out of memory) or could not start
                    raise EvaluationError(f"a worker process of --jobs {jobs} stopped: {e}; "
                                          "run with --jobs 1 to see the error") from None
                for key, scores, bad_id, error in chunk:
                    by_key[key] = scores
                    if bad_id is not None:
                        result.unreadable[bad_id] = error
                    done += 1
                    if progress is not None:
                        progress(done, len(keys))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    for key in keys:  # dataset order, whatever order the workers finished in
        result.scores.extend(by_key.get(key, []))
