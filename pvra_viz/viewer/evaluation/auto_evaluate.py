"""The first look: evaluate the loaded methods on the open dataset in the background at start,
so the Failures and Evaluation views open on real rows (the demo: 24 samples).

One worker thread at the lowest CPU priority (Linux: a thread's own nice value), so the first
view a user opens is not slowed; the same :func:`pvra_viz.metrics.evaluate.evaluate` engine
and :func:`pvra_viz.metrics.report.write_report` files as the Evaluation view, written into the
app's evaluation root. Every tab's Failures view shows its progress (with a Stop button) and
opens its rows when done; the Evaluation view shows them too. Off with ``--no-auto-evaluate``,
and whenever the caller passes its own evaluation (``--evaluation DIR``).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Callable

from pvra_viz.io import remove_if_empty
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text

PROGRESS_MIN_INTERVAL_S = 0.25
LOWEST_PRIORITY = 19


class AutoEvaluation:
    """One background evaluation and its state, shared by every tab (``app.auto_evaluation``)."""

    def __init__(self, dataset, methods: list, out_dir: Path, names: list[str], batch: int = 1) -> None:
        self.dataset = dataset
        self.batch = batch  # samples each method runs on at once (a checkpoint's network: one batch)
        self.methods = methods
        self.names = names
        self.out_dir = Path(out_dir)
        self.done = 0
        self.total = 0
        self.state = "starting"      # starting, running, done, stopped, failed
        self.error: str | None = None
        self.result = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._listeners: list[Callable[[AutoEvaluation], None]] = []
        self._last = 0.0
        self.thread = threading.Thread(target=self._run, name="pvra-auto-evaluate", daemon=True)

    # -- for the panels ---------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.state in ("done", "stopped", "failed")

    def listen(self, callback: Callable[["AutoEvaluation"], None]) -> None:
        """Call ``callback(self)`` on every progress step and at the end (and now)."""
        with self._lock:
            self._listeners.append(callback)
        try:
            callback(self)
        except Exception as e:  # a view failing to show the status must not stop its tab from opening
            print(f"[pvra-viz] the background evaluation's status could not be shown: {type(e).__name__}: {e}", flush=True)

    def forget(self, callback) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def stop(self) -> None:
        self._stop.set()

    def status_text(self) -> str:
        what = f"{md_text(', '.join(self.names))} on {md_code(Path(str(self.dataset.root)).name)}"
        if self.state in ("starting", "running"):
            return (f"Evaluating {what} in the background: **{self.done} / {self.total or '?'}** samples "
                    "(the rows appear here when it is done)")
        if self.state == "failed":
            return f"**The background evaluation failed**: {md_text(self.error, MAX_MESSAGE_CHARS)}"
        stopped = "stopped early, " if self.state == "stopped" else ""
        return f"Background evaluation of {what}: {stopped}{self.done} / {self.total} samples, {md_code(self.out_dir)}"

    # -- the worker --------------------------------------------------------------------------------
    def start(self) -> "AutoEvaluation":
        self.thread.start()
        return self

    def _tell(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < PROGRESS_MIN_INTERVAL_S:
            return
        self._last = now
        with self._lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(self)
            except Exception:  # a tab that went away: the others still hear
                pass

    def _progress(self, done: int, total: int) -> None:
        self.done, self.total, self.state = done, total, "running"
        self._tell(force=done == total)

    def _run(self) -> None:
        from pvra_viz.metrics.evaluate import evaluate
        from pvra_viz.metrics.report import write_report

        try:  # this thread only (Linux nice is per thread): the tabs' own work goes first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOWEST_PRIORITY)
        except (AttributeError, OSError):
            pass
        try:
            result = evaluate(self.dataset, self.methods, progress=self._progress, stop=self._stop, batch=self.batch)
            if result.n_done == 0:
                raise RuntimeError("stopped before any sample was scored")
            write_report(result, self.out_dir)
        except Exception as e:  # said in the Failures view; the app runs on
            self.error = f"{type(e).__name__}: {e}"
            self.state = "failed"
            remove_if_empty(self.out_dir)  # the folder start_auto_evaluation made, if nothing was written
        else:
            self.result = result
            self.state = "stopped" if result.stopped else "done"
        self._tell(force=True)


def evaluation_root(app) -> Path:
    """Where the app writes evaluations: ``app.evaluations_root`` when the app has one, else the
    user cache's evaluations/ (as the Evaluation view)."""
    root = getattr(app, "evaluations_root", None) or getattr(app, "evaluation_root", None)
    if root is not None:
        return Path(root)
    from pvra_viz.io import user_cache_dir

    return user_cache_dir() / "evaluations"


def start_auto_evaluation(app, dataset) -> AutoEvaluation | None:
    """Evaluate the app's loaded methods on ``dataset`` in the background; None when nothing is
    loaded. Sets ``app.auto_evaluation`` (the tabs follow it) and tells the open tabs."""
    from pvra_viz.predictors.methods import method_from_predictor
    from pvra_viz.viewer.evaluation.panel import default_output_dir

    loaded = app.methods.methods()
    if dataset is None or not loaded:
        return None
    out = default_output_dir(dataset.root, evaluation_root(app), prefix="auto-")
    job = AutoEvaluation(dataset, [method_from_predictor(m.predictor, m.name) for m in loaded], out,
                         [m.name for m in loaded], batch=getattr(app, "evaluation_batch", 1))
    app.auto_evaluation = job
    with app.lock:
        sessions = list(app.sessions.values())
    for session in sessions:
        failures = session.panels.get("Failures")
        if failures is not None:
            follow_auto_evaluation(failures)
    return job.start()


def follow_auto_evaluation(failures_panel) -> None:
    """Let a tab's Failures view show the start-up evaluation's progress and open its rows (and its
    Evaluation view its report) once done, unless the tab has opened another evaluation by then."""
    job = getattr(failures_panel.app, "auto_evaluation", None)
    if job is None or getattr(failures_panel, "_following", None) is job:
        return
    failures_panel._following = job
    session = failures_panel.session
    stop_button = failures_panel.auto_stop
    stop_button.on_click(lambda _e: (job.stop(), setattr(stop_button, "disabled", True)))

    def heard(j: AutoEvaluation) -> None:
        failures_panel.auto_status.content = j.status_text()
        failures_panel.auto_status.visible = True
        stop_button.visible = not j.finished
        if j.finished:
            job.forget(heard)
            if j.state != "failed" and failures_panel.folder_path is None:
                _open_result(session, failures_panel, j.out_dir)

    job.listen(heard)
    session.on_disconnect.append(lambda: job.forget(heard))


def _open_result(session, failures_panel, out_dir: Path) -> None:
    evaluation = session.panels.get("Evaluation")
    if evaluation is not None and getattr(evaluation, "result", None) is None and not getattr(evaluation, "running", False):
        evaluation.load(str(out_dir))  # also opens it in the Failures view
    if failures_panel.folder_path is None:
        failures_panel.opened_once = True
        failures_panel.open_folder(out_dir)
