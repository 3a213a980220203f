"""The Evaluation view: ``pvra-viz evaluate`` inside the app.

Runs :func:`pvra_viz.metrics.evaluate.evaluate` (the same engine as the command, so the same
numbers) over the dataset open in the Dataset view, or one of its steps, or a limit of samples
spread over it, for the methods loaded in the app (the Dataset view's methods), the built-in
ground-truth oracle and any ``--pred`` specs typed here. The run is on a worker thread with a
progress bar and a Stop button; its files (samples.csv, report.json, report.md, curves.png) are
written by :func:`pvra_viz.metrics.report.write_report` into an output folder, which the Failures
view then opens. An existing evaluate output folder can be loaded instead. The panel shows the
Table 2 report (markdown) and the threshold curves (uPlot: step accuracy against the threshold,
per method, solid over the evaluated samples, dashed with failures counted as misses). Its 3D area
shows the worst sample of the evaluation, then of whatever bin, cell or list is chosen below, with
its method's boxes beside the ground truth (the Failures view's scene).
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np

from pvra_viz import triage
from pvra_viz.io import remove_if_empty
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.viewer.evaluation_folder import evaluation_samples, read_evaluation_info
from pvra_viz.viewer.evaluation.analysis import EvaluationAnalysis
from pvra_viz.viewer.evaluation.robustness import RobustnessSection
from pvra_viz.viewer.row_scene import RowScene

ALL = "all"
GT_LABEL = "gt (ground-truth oracle)"
CURVE_POINTS = 101                 # thresholds 0 .. 0.50 d
PROGRESS_MIN_INTERVAL_S = 0.1      # GUI updates at most this often during a run
MAX_SAMPLE_LIMIT = 10_000_000      # far past any dataset: the bound the server checks a typed limit against
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f")


def default_output_dir(dataset_root: Path, parent: Path | None = None, prefix: str = "") -> Path:
    """A new, empty folder ``<parent>/<prefix><dataset folder name>-<local time, microseconds>[-n]``
    (parent: <user cache>/evaluations), created here, so two runs started at once never share one."""
    from pvra_viz.io import user_cache_dir
    from pvra_viz.manifest import new_unique_dir

    name = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(dataset_root).name) or "dataset"
    return new_unique_dir(user_cache_dir() / "evaluations" if parent is None else parent, prefix + name)


def report_for_panel(result) -> str:
    """report.md's text as the panel shows it: the same tables (the image is drawn as a plot)."""
    from pvra_viz.metrics.report import report_markdown

    text = report_markdown(result, result.overall(), result.per_step())
    lines = []
    for line in text.splitlines():
        if line.startswith("!["):
            continue  # curves.png: drawn as a plot above
        if line.startswith("#"):
            line = "##" + line  # the panel is narrow: headings two levels down
        lines.append(line)
    return "\n".join(lines)


def curve_data(result) -> tuple[tuple[np.ndarray, ...], list[tuple[str, str, bool]]]:
    """(x, y per series), and (method, colour, with_failures) per series, from the metrics module's
    accuracy_curve over each method's per-sample e_step."""
    from pvra_viz.metrics.accuracy import AUC_MAX, accuracy_curve

    x = np.linspace(0.0, AUC_MAX, CURVE_POINTS)
    ys, series = [x], []
    for i, m in enumerate(result.method_names):
        scores = [s for s in result.scores_of(m) if s.readable]
        colour = PALETTE[i % len(PALETTE)]
        evaluated = [s.e_step for s in scores if s.e_step is not None]
        with_failures = [np.inf if s.e_step is None else s.e_step for s in scores]
        for errors, wf in ((evaluated, False), (with_failures, True)):
            ys.append(np.asarray(accuracy_curve(errors, x), dtype=float) if errors else np.full_like(x, np.nan))
            series.append((m, colour, wf))
    return tuple(ys), series


class EvaluationPanel:
    title = "Evaluation"
    root = "/evaluation"
    up_direction = "-y"

    def __init__(self, session) -> None:
        self.session = session
        self.app = session.app
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_progress = 0.0
        self.result = None
        self.out_dir: Path | None = None
        self.error: str | None = None
        gui = session.client.gui
        self.root_frame = session.client.scene.add_frame(self.root, show_axes=False)
        self.folder = gui.add_folder("Evaluation")
        with self.folder:
            self.dataset_info = gui.add_markdown("")
            with gui.add_folder("Methods to evaluate") as self.methods_folder:
                self.gt_box = gui.add_checkbox(GT_LABEL, initial_value=False,
                                               hint="scores the dataset's own poses: every error 0 (a test of the pipeline)")
                self.method_boxes: dict[str, object] = {}
                self.more = gui.add_text("More methods", initial_value="",
                                         hint="--pred specs, comma-separated: NAME=FILE.csv (BOP results), NAME=FILE (records)")
            self.steps = gui.add_dropdown("Steps", [ALL], initial_value=ALL)
            self.limit = gui.add_number("Sample limit", initial_value=0, min=0, max=MAX_SAMPLE_LIMIT, step=1,
                                        hint="0 = every sample; N = N samples spread over the steps")
            self.out_text = gui.add_text("Output folder", initial_value="",
                                         hint="empty = a new folder in the evaluations folder (user cache or --evaluations); "
                                              "a relative path is inside it; nothing outside it is written")
            self.run_button = gui.add_button("Run evaluation")
            self.stop_button = gui.add_button("Stop", disabled=True, color="red")
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.status = gui.add_markdown("")
            self.load_text = gui.add_text("Evaluation folder", initial_value="",
                                          hint="a pvra-viz evaluate output folder (report.json, samples.csv), "
                                               "or a pvra-viz robustness one (robustness.json)")
            self.load_button = gui.add_button("Load evaluation")
            self.failures_button = gui.add_button("Walk through the failures", disabled=True,
                                                  hint="open this evaluation in the Failures view")
            self.scene_status = gui.add_markdown("")
            self.plot = None
            self.report = gui.add_markdown("")
            self.analysis = EvaluationAnalysis(session)  # histogram, tables, comparison: hidden until a result
            self.robustness = RobustnessSection(session)  # a pvra-viz robustness folder: hidden until one
        self.scene = RowScene(session, self.root, on_drawn=self._scene_drawn)
        self.active = False
        self._preview: tuple[Path, object] | None = None  # (folder, Cell) to draw once the view opens
        self._preview_label = ""
        self._rows_cache: dict[Path, list] = {}  # evaluation folder -> its samples.csv rows
        self.analysis.on_selected = self.preview
        self.robustness.on_selected = self.preview
        self._wire()
        registry = getattr(self.app, "methods", None)
        if registry is not None and hasattr(registry, "listeners"):
            registry.listeners.append(self._methods_changed)
            session.on_disconnect.append(lambda: self._forget_listener(registry))
        session.on_disconnect.append(self._stop.set)
        self._methods_changed()
        if not self.method_boxes:
            self.gt_box.value = True  # nothing loaded yet: the oracle, so Run does something checkable

    def _forget_listener(self, registry) -> None:
        try:
            registry.listeners.remove(self._methods_changed)
        except ValueError:
            pass

    def _wire(self) -> None:
        self.run_button.on_click(lambda _e: self.start())
        self.stop_button.on_click(lambda _e: self.stop())
        self.load_button.on_click(lambda _e: self.load(self.load_text.value))
        self.failures_button.on_click(lambda _e: self.open_failures(switch=True))

    # -- panel protocol -------------------------------------------------------------------------
    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.root_frame.visible = active
        self.analysis.set_active(active)
        self.active = active
        self.scene.set_active(active)
        if active:
            self._describe_dataset()
            wanted, self._preview = self._preview, None
            if wanted is not None:
                self.preview(*wanted)

    # -- the 3D area ------------------------------------------------------------------------------
    def preview(self, folder: Path, cell=None) -> bool:
        """Draw the worst sample of ``cell`` (an analysis.Cell of ``folder``'s rows; None: of the
        whole evaluation) in this view's 3D area, its method's boxes beside the ground truth. Drawn
        once the view is open (a start-up evaluation loads nothing into tabs that never look)."""
        if not self.active:
            self._preview = (folder, cell)
            return False
        folder = Path(folder).resolve()
        try:
            rows = self._rows_cache.get(folder)
            if rows is None:
                rows = self._rows_cache[folder] = triage.read_samples_csv(folder / "samples.csv")
        except triage.TriageError as e:
            self.scene_status.content = f"**3D area**: cannot read the samples: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        keys = None if cell is None else {(str(m), str(s)) for m, s in cell.keys}
        chosen = [r for r in rows if (r.method, r.sample_id) in keys] if keys is not None else [
            r for r in rows if r.method != "gt"] or rows
        label = "this evaluation" if cell is None else cell.label
        if not chosen:
            self.scene.clear()
            self.scene_status.content = f"**3D area**: {md_text(label)} has no samples to show."
            return False
        try:
            dataset = evaluation_samples(self.session, read_evaluation_info(folder))
        except Exception as e:  # DatasetError, CorruptionError: each names the folder or the field
            self.scene_status.content = f"**3D area**: cannot open the evaluation's dataset: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        self._preview_label = label
        self.scene_status.content = f"**3D area**, the worst of {md_text(label)}: loading..."
        self.scene.show(triage.rank(chosen)[0], dataset)
        return True

    def _scene_drawn(self, text: str) -> None:
        # ``text`` is markdown made by RowScene, its file-borne text escaped there
        self.scene_status.content = f"**3D area**, the worst of {md_text(self._preview_label)}: {text}"

    def on_kit_changed(self) -> None:
        self._describe_dataset()

    # -- inputs ---------------------------------------------------------------------------------
    def _dataset(self):
        """The Dataset view's dataset, opened there first if it has not been yet."""
        panel = self.session.panels.get("Dataset")
        if panel is None:
            return None
        if panel.dataset is None:
            panel.opened_once = True
            panel.open(panel.path.value)
        return panel.dataset

    def _describe_dataset(self) -> None:
        panel = self.session.panels.get("Dataset")
        dataset = getattr(panel, "dataset", None)
        if dataset is None:
            typed = getattr(getattr(panel, "path", None), "value", "demo")
            self.dataset_info.content = f"Evaluates the dataset of the *Dataset* view ({md_code(typed)}, opened on Run)."
            return
        spec = getattr(dataset, "spec", None)  # a CorruptedDataset's "name:severity"
        self.dataset_info.content = (f"Evaluates the dataset of the *Dataset* view: **{dataset.layout}**, "
                                     f"{len(dataset)} samples  \n{md_code(dataset.root)}"
                                     + (f"  \nread through the corruption {md_code(spec)}" if spec else ""))
        options = [ALL, *[str(s) for s in dataset.steps]]
        if list(self.steps.options) != options:
            keep = self.steps.value if self.steps.value in options else ALL
            self.steps.options = options
            self.steps.value = keep

    def _methods_changed(self) -> None:
        """One checkbox per method loaded in the app (ticked when it arrives)."""
        registry = getattr(self.app, "methods", None)
        names = [m.name for m in registry.methods()] if registry is not None and hasattr(registry, "methods") else []
        with self._lock:
            for name in [n for n in self.method_boxes if n not in names]:
                self.method_boxes.pop(name).remove()
            for name in names:
                if name not in self.method_boxes:
                    with self.methods_folder:
                        self.method_boxes[name] = self.session.client.gui.add_checkbox(
                            name, initial_value=True, order=self.gt_box.order - 0.5, hint="a method loaded in the app")

    def chosen_methods(self) -> list:
        """Method objects and --pred specs, in the order the report will list them."""
        from pvra_viz.predictors.methods import method_from_predictor

        out: list = []
        registry = getattr(self.app, "methods", None)
        for name, box in self.method_boxes.items():
            if box.value and registry is not None:
                loaded = registry.get(name)
                if loaded is not None:
                    out.append(method_from_predictor(loaded.predictor, loaded.name))
        if self.gt_box.value:
            out.append("gt")
        out += [s.strip() for s in self.more.value.split(",") if s.strip()]
        return out

    # -- running --------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> bool:
        """Start an evaluation on a worker thread; False (and a notification) if it cannot start."""
        from pvra_viz.metrics.report import OutputDirError, check_output_dir

        with self._lock:
            if self.running:
                return False
            dataset = self._dataset()
            if dataset is None:
                self.session.notify("Cannot evaluate", "no dataset is open in the Dataset view", error=True)
                return False
            self._describe_dataset()
            methods = self.chosen_methods()
            if not methods:
                self.session.notify("Cannot evaluate", "choose at least one method (tick gt, load one in the "
                                    "Dataset view, or type a --pred spec)", error=True)
                return False
            from pvra_viz.viewer.security import WriteRefused

            root, typed = self.app.evaluations_root, self.out_text.value.strip()
            out = (root / Path(typed).expanduser()) if typed else default_output_dir(dataset.root, root)
            made = not typed or not out.exists()  # a folder this run makes goes again if it fails before writing
            try:
                out = self.app.write_roots.check(out, "Output folder")  # a browser writes only where the app was told
                check_output_dir(out)
            except (OutputDirError, WriteRefused) as e:
                self.session.notify("Cannot evaluate", str(e), error=True)
                return False
            steps = None if self.steps.value == ALL else [int(self.steps.value)]
            limit = int(self.limit.value) or None
            self._stop.clear()
            self.error = None
            self.run_button.disabled = True
            self.load_button.disabled = True
            self.stop_button.disabled = False
            self.progress.value = 0.0
            self.progress.visible = True
            self.status.content = f"Starting: {len(methods)} method(s), writing to {md_code(out)}..."
            self._thread = threading.Thread(target=self._run, args=(dataset, methods, steps, limit, out, made),
                                            name="pvra-evaluate", daemon=True)
            self._thread.start()
            return True

    def stop(self) -> None:
        """Ask the running evaluation to stop; it writes the report of what it scored."""
        self._stop.set()
        self.stop_button.disabled = True
        self.status.content += "  \nStopping after the current sample..."

    def _progress(self, done: int, total: int, t0: float) -> None:
        now = time.perf_counter()
        if done < total and now - self._last_progress < PROGRESS_MIN_INTERVAL_S:
            return
        self._last_progress = now
        elapsed = now - t0
        eta = elapsed / done * (total - done) if done else 0.0
        self.progress.value = 100.0 * done / max(total, 1)
        self.status.content = f"Scored **{done} / {total}** samples in {elapsed:.1f} s (about {eta:.0f} s left)."

    def _run(self, dataset, methods, steps, limit, out: Path, made: bool = False) -> None:
        from pvra_viz.metrics.evaluate import evaluate
        from pvra_viz.metrics.report import write_report
        from pvra_viz.metrics.report_html import worst_tiles

        t0 = time.perf_counter()
        try:
            result = evaluate(dataset, methods, steps=steps, limit=limit,
                              progress=lambda d, n: self._progress(d, n, t0), stop=self._stop,
                              batch=getattr(self.app, "evaluation_batch", 1))
            write_report(result, out, tiles=worst_tiles(result, dataset, methods))  # report.html's images
        except Exception as e:  # a bad --pred spec, an unwritable folder: said in the panel, the app runs on
            self.error = f"{type(e).__name__}: {e}" if not isinstance(e, ValueError) else str(e)
            if made:
                remove_if_empty(out)  # a failed run leaves no empty folder behind
            self.status.content = f"**Evaluation failed**: {md_text(self.error, MAX_MESSAGE_CHARS)}"
            self.session.notify("Evaluation failed", self.error, error=True)
        else:
            self._show(result, out)
            done = "stopped early: " if result.stopped else ""
            self.status.content = (f"**Done** ({done}{result.n_done} of {result.n_samples} samples, "
                                   f"{result.elapsed_s:.1f} s). Files in {md_code(out)}.")
        finally:
            self.run_button.disabled = False
            self.load_button.disabled = False
            self.stop_button.disabled = True
            self.progress.visible = False

    # -- loading and showing ----------------------------------------------------------------------
    def load(self, folder: str) -> bool:
        """Show an evaluate output folder; a bad one is a notification, the panel keeps what it showed."""
        from pvra_viz.metrics.report import load_evaluation

        path = Path(folder.strip()).expanduser()
        if folder.strip() and (path / "robustness.json").is_file():  # a robustness sweep: its own section
            if not self.robustness.show(path):
                return False
            self.status.content = (f"Loaded the robustness run {md_code(path)}: its table and curves are in "
                                   "*Robustness* below; each cell opens in the Failures view.")
            return True
        try:
            if not folder.strip():
                raise ValueError("type an evaluation folder (the --out of pvra-viz evaluate)")
            result = load_evaluation(path)
        except (ValueError, OSError, KeyError, TypeError) as e:
            self.session.notify("Cannot load evaluation", str(e), error=True)
            self.status.content = f"**Cannot load** {md_code(path)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        self._show(result, path)
        self.status.content = f"Loaded {md_code(path)} ({result.n_done} samples x {len(result.methods)} method(s))."
        return True

    def _show(self, result, out: Path) -> None:
        with self._lock:
            self.result, self.out_dir = result, Path(out).resolve()
            self.load_text.value = str(self.out_dir)
            self.report.content = report_for_panel(result)
            self._draw_curves(result)
            self.failures_button.disabled = False
            self.analysis.show(self.out_dir)
            self._rows_cache.pop(self.out_dir, None)  # a run rewrote it
        self.preview(self.out_dir)
        self.open_failures(switch=False)

    def _draw_curves(self, result) -> None:
        from viser import uplot

        data, series = curve_data(result)
        specs = [uplot.Series(label="threshold (d)")]
        for method, colour, wf in series:
            s = uplot.Series(label=f"{method}{' (failures = misses)' if wf else ''}", stroke=colour, width=2)
            if wf:
                s["dash"] = [6, 4]
            specs.append(s)
        if self.plot is not None:
            self.plot.remove()
        with self.folder:
            self.plot = self.session.client.gui.add_uplot(
                data, tuple(specs), title="Step accuracy against threshold", aspect=1.4,
                scales={"x": uplot.Scale(time=False, range=(0.0, 0.5)), "y": uplot.Scale(range=(0.0, 1.0))},
                axes=(uplot.Axis(label="threshold on e_step (x d)"), uplot.Axis(label="step accuracy")),
                order=self.report.order - 0.5)

    def open_failures(self, switch: bool) -> None:
        """Open the shown evaluation in the Failures view (and go there when ``switch``)."""
        failures = self.session.panels.get("Failures")
        if failures is None or self.out_dir is None:
            return
        failures.opened_once = True
        failures.open_folder(self.out_dir)
        if switch and self.session.view.value != "Failures":
            self.session.view.value = "Failures"
