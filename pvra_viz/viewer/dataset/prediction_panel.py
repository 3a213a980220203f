"""The predictions part of the Dataset view: load methods, see each one's boxes and CAD against the
ground truth on the shown sample, its caption (the paper's), its labelled points, and inspect its
votes with keypoints switched off.

One per browser tab, owned by the DatasetPanel, which calls the hooks ``sample_shown``,
``prefetch``, ``draw_points`` and ``set_active``; it shares the DatasetPanel's lock (every scene
change of the view happens under one lock). Predictions come from the app's MethodRegistry
(shared by every tab, run on its worker thread, cached per sample and method); this panel only
draws them, so the GUI never waits for a network. Results come back through the DatasetPanel's
applier, never on the shared worker's thread: a worker that waited for one tab's lock would stall
every tab's predictions (and freeze this one if it waits on that worker).
"""

from __future__ import annotations

import functools
import time
from concurrent.futures import Future

import numpy as np

from pvra_viz import roles
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.viewer import draw
from pvra_viz.viewer.prediction_layers import (CONFUSION_HEX, CONFUSION_NAMES, GT_KEYPOINT_HEX, MODE_HEX,
                                               PREDICTION_COLOURINGS, VOTE_INLIER_HEX, VOTE_OUTLIER_HEX,
                                               PredictionLayers, points_colours, predicted_points, role_confusion,
                                               slot_box_hex, slot_cad_hex)
from pvra_viz.viewer.prediction_methods import PRIORITY_PREFETCH, LoadedMethod, MethodLoadError, Scored, score
from pvra_viz.viewer.dataset import prediction_votes as pv
from pvra_viz.viewer.dataset.clean_predictions import CleanPredictions
from pvra_viz.viewer.sample_layers import box_corners_cam

MAX_VOTES_SHOWN = 60_000


class PredictionPanel:
    def __init__(self, dataset_panel) -> None:
        self.dp = dataset_panel
        self.session = dataset_panel.session
        self.app = dataset_panel.app
        self.registry = self.app.methods
        self._lock = dataset_panel._lock
        self.layers = PredictionLayers(self.session.client.scene, dataset_panel.root)
        self.sample = None
        self.results: dict[str, Scored] = {}            # method -> its prediction on the shown sample
        self.running: set[str] = set()
        self.pending: dict[str, Future] = {}            # method -> the future this tab waits for on the shown sample
        self.drawn_at: dict[str, float] = {}            # method -> perf_counter() when its boxes were sent
        self.last_shown_ms = 0.0                        # what sample_shown took (bench)
        self.disabled: dict[str, set[int]] = {"target": set(), "assembled": set()}
        self._refit_cache: dict[tuple, tuple] = {}
        self.rows: dict[str, dict] = {}                 # method -> its GUI row
        self._syncing = False
        self.points_drawn = False  # the Points layer holds a method's points, not the sample's
        gui = self.session.client.gui
        self.folder = gui.add_folder("Predictions")
        with self.folder:
            self.status = gui.add_markdown("")
            self.method_path = gui.add_text("Method", initial_value="",
                                            hint="a checkpoint file, NAME=FILE of predictions, or a built-in name (gt, pvra); "
                                                 "a plugin only from the command line (--model)")
            self.load_button = gui.add_button("Load method")
            self.methods_folder = gui.add_folder("Loaded methods")
            self.show_clean = gui.add_checkbox("Clean predictions (faint)", initial_value=False, disabled=True,
                                               hint="with a corruption chosen: each method's boxes on the clean "
                                                    "input too, thin and faint, to see what the corruption moved")
            self.caption = gui.add_markdown("")
            self.inspect = gui.add_dropdown("Inspect method", ["-"], initial_value="-")
            self.legend = gui.add_html("")
        with gui.add_folder("Vote inspector", expand_by_default=False) as self.votes_folder:
            self.show_votes = gui.add_checkbox("Show votes", initial_value=False)
            self.head = gui.add_dropdown("Head", list(pv.HEADS), initial_value=list(pv.HEADS)[0])
            self.keypoint = gui.add_dropdown("Keypoint", ["all"], initial_value="all")
            self.use_all = gui.add_button("Use all keypoints")
            self.keypoint_table = gui.add_markdown("")
            self.use_boxes: list = []
        self.clean = CleanPredictions(self, caption_line)  # with a corruption chosen: the methods on the clean input
        self._wire()
        self.registry.listeners.append(self._methods_changed)
        self.registry.notifiers.append(self.session.notify)
        self.session.on_disconnect.append(self._close)
        for title, body, error in self.registry.start_messages:
            self.session.notify(title, body, error=error)
        self._methods_changed()

    # -- wiring ------------------------------------------------------------------------------------
    def _wire(self) -> None:
        self.load_button.on_click(lambda _e: self.load(self.method_path.value))
        self.inspect.on_update(lambda _e: self._syncing or self._inspected_changed())
        self.show_votes.on_update(lambda _e: self._redraw_inspector())
        self.head.on_update(lambda _e: self._syncing or self._head_changed())
        self.keypoint.on_update(lambda _e: self._redraw_inspector())
        self.use_all.on_click(lambda _e: self.set_disabled(self._head_key(), set()))
        self.dp.colour_by.on_update(lambda _e: self._write_legend())  # its confusion colours come and go
        self.show_clean.on_update(lambda _e: self.clean.toggled())

    def _close(self) -> None:
        self.registry.runner.withdraw(self)  # this tab shows nothing any more: drop what only it asked for
        self.registry.runner.withdraw(self.clean.token)
        for registered, item in ((self.registry.listeners, self._methods_changed), (self.registry.notifiers, self.session.notify)):
            if item in registered:
                registered.remove(item)

    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.votes_folder.visible = active

    # -- methods -----------------------------------------------------------------------------------
    def load(self, text: str) -> LoadedMethod | None:
        """Load a method typed in the panel. A bad file is a red notification naming it; nothing else changes."""
        dataset = self.dp.dataset
        kit = dataset.kit if dataset is not None else self.app.kit
        self.status.content = f"Loading {md_code(text.strip())}..."
        try:
            method = self.registry.load("auto", text, dataset=dataset, kit=kit)
        except MethodLoadError as e:
            print(f"[pvra-viz] cannot load method: {e}", flush=True)
            self.session.notify("Cannot load method", str(e), error=True)
            self._write_status()
            return None
        self.session.notify("Method loaded", f"{method.name} from {method.source}")
        return method

    def _methods_changed(self) -> None:
        with self._lock:
            methods = {m.name: m for m in self.registry.methods()}
            for name in [n for n in self.rows if n not in methods]:
                row = self.rows.pop(name)
                row["folder"].remove()
                self.layers.remove(row["slot"])
                self.results.pop(name, None)
            gui = self.session.client.gui
            for name, method in methods.items():
                if name in self.rows:
                    continue
                with self.methods_folder:
                    with gui.add_folder(name) as folder:
                        boxes = gui.add_checkbox(f"{name}: boxes", initial_value=True)
                        cad = gui.add_checkbox(f"{name}: CAD at predicted poses", initial_value=True)
                        remove = gui.add_button(f"Remove {name}")
                row = {"folder": folder, "slot": method.slot, "boxes": boxes, "cad": cad}
                self.rows[name] = row
                boxes.on_update(lambda _e, s=method.slot, b=boxes: self.layers.set_visible(s, "boxes", bool(b.value)))
                cad.on_update(lambda _e, s=method.slot, c=cad: self.layers.set_visible(s, "cad", bool(c.value)))
                remove.on_click(lambda _e, n=name: self.registry.remove(n))
            names = list(methods) or ["-"]
            self._syncing = True
            try:
                self.inspect.options = names
                if self.inspect.value not in names:
                    self.inspect.value = names[0]
            finally:
                self._syncing = False
            if self.sample is not None:
                self.sample_shown(self.sample, keep_refit=True)
            else:
                self._write_status()
                self._write_legend()

    def inspected(self) -> LoadedMethod | None:
        return self.registry.get(self.inspect.value)

    # -- hooks from the Dataset view ----------------------------------------------------------------
    def sample_shown(self, sample, keep_refit: bool = False) -> None:
        """A new sample is shown (None: it failed to load). Cached predictions are drawn now, the
        others when the worker has them."""
        t0 = time.perf_counter()
        with self._lock:
            self._sample_shown(sample, keep_refit)
        self.last_shown_ms = (time.perf_counter() - t0) * 1e3

    def _sample_shown(self, sample, keep_refit: bool) -> None:
        if sample is not self.sample or not keep_refit:
            self.disabled = {"target": set(), "assembled": set()}
            self._refit_cache = {}
        self.sample = sample
        self.results = {}
        self.running = set()
        self.pending = {}
        self.drawn_at = {}
        methods = self.registry.methods()
        if sample is None or self.dp.dataset is None:
            self.registry.runner.withdraw(self)  # this tab shows no sample now: its queued work is dropped
            for method in methods:
                self.layers.clear(method.slot)
            self.clean.request(None)
            self._after_results()
            return
        for method in methods:
            future = self.registry.prediction(self.dp.dataset, sample, method, viewer=self)
            if future.done() and not future.cancelled():
                self.results[method.name] = future.result()
                self._draw_method(method)
                self._caption_when_scored(method, sample)
            else:
                self.running.add(method.name)
                self.pending[method.name] = future
                self.layers.clear(method.slot)
                future.add_done_callback(self.dp.applier.on_done(functools.partial(self._arrived, method, sample)))
        self.clean.request(sample)
        self._after_results()

    def prefetch(self, keys: list[tuple[int, int]]) -> None:
        """Run the methods on the samples Next / Previous would show, once the sample prefetcher has them."""
        methods = self.registry.methods()
        dataset = self.dp.dataset
        if not methods or dataset is None:
            return
        shown = self.sample
        for step, index in keys:
            future = self.dp.prefetcher.pending(dataset, step, index, self.dp._points_choice())
            if future is None:
                continue

            def loaded(f: Future, dataset=dataset) -> None:  # on the prefetch worker: takes no panel lock
                if f.cancelled() or f.exception() is not None or self.sample is not shown:
                    return  # (the tab has moved on: these are no longer its neighbours)
                for method in methods:
                    self.registry.prediction(dataset, f.result()[0], method, PRIORITY_PREFETCH, viewer=self)

            future.add_done_callback(loaded)

    def draws_points(self, mode: str) -> bool:
        return mode in PREDICTION_COLOURINGS

    def draw_points(self, mode: str) -> None:
        """Show the inspected method's labelled points, coloured by ``mode``, in the Points layer."""
        method = self.inspected()
        scored = self.results.get(method.name) if method else None
        points = predicted_points(self.sample, scored.prediction) if scored and self.sample is not None else None
        size = self.dp.point_size_mm.value / 1000
        if points is None:
            self.dp.layers.set_cloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), size)
        else:
            xyz, predicted, truth = points
            self.dp.layers.set_cloud(xyz, points_colours(mode, predicted, truth), size)
        self.dp.layers.set_visible("points", bool(self.dp.toggles["Points"].value))
        self.points_drawn = True
        self._write_legend()

    # -- drawing -----------------------------------------------------------------------------------
    def _arrived(self, method: LoadedMethod, sample, future: Future) -> None:
        """On the applier: a prediction is done (or was dropped from a full queue)."""
        if not future.cancelled() and future.exception() is not None:
            return
        with self._lock:
            if (sample is not self.sample or self.registry.get(method.name) is not method
                    or self.pending.get(method.name) is not future):  # (an older request's late news)
                return
            if future.cancelled():  # dropped from the queue: say so rather than "running..." for ever
                self.running.discard(method.name)
                self.session.notify("Prediction skipped", f"{method.name} on {sample.id}: too many predictions "
                                    "were queued; show the sample again to run it", error=True)
                self._after_results()
                return
            self.results[method.name] = future.result()
            self.running.discard(method.name)
            self._draw_method(method)
            self._caption_when_scored(method, sample)
            if method is self.inspected() and self.draws_points(self.dp.colour_by.value):
                self.draw_points(self.dp.colour_by.value)
            self._after_results()

    def _caption_when_scored(self, method: LoadedMethod, sample) -> None:
        scored = self.results[method.name]
        if scored.is_scored:
            return

        def scored_now() -> None:
            with self._lock:
                if sample is self.sample and self.results.get(method.name) is scored:
                    self._write_caption()

        scored.when_scored(lambda: self.dp.applier.post(scored_now))  # scored on the shared worker

    def shown_prediction(self, method: LoadedMethod):
        """(prediction, scores, score error) of a method on the shown sample, refitted when the
        inspector has keypoints switched off for it."""
        scored = self.results.get(method.name)
        if scored is None:
            return None, None, None
        if method is not self.inspected() or not any(self.disabled.values()):
            return scored.prediction, scored.scores, scored.score_error
        model_kps = self._model_keypoints(scored.prediction)
        key = (method.name, frozenset(self.disabled["target"]), frozenset(self.disabled["assembled"]))
        if key not in self._refit_cache:
            if model_kps is None:
                self._refit_cache[key] = (scored.prediction, scored.scores, "no keypoints to refit with")
            else:
                refitted = pv.refit(scored.prediction, model_kps, self.disabled,
                                    self.sample.kit.parts.get(self.sample.target))
                try:
                    self._refit_cache[key] = (refitted, score(self.sample, refitted), None)
                except Exception as e:
                    self._refit_cache[key] = (refitted, None, f"{type(e).__name__}: {e}")
        return self._refit_cache[key]

    def _draw_method(self, method: LoadedMethod) -> None:
        prediction, _, _ = self.shown_prediction(method)
        row = self.rows.get(method.name)
        if prediction is None or row is None:
            self.layers.clear(method.slot)
            return
        part = self.sample.kit.parts[self.sample.target]
        self.layers.set_prediction(method.slot, part, prediction.T_cam_target, prediction.T_cam_assembled)
        self.layers.set_visible(method.slot, "boxes", bool(row["boxes"].value))
        self.layers.set_visible(method.slot, "cad", bool(row["cad"].value))
        self.drawn_at[method.name] = time.perf_counter()

    def _after_results(self) -> None:
        self._write_status()
        self._write_caption()
        self._redraw_inspector()
        self._write_legend()

    def _write_status(self) -> None:
        methods = self.registry.methods()
        if not methods:
            note = getattr(self.registry, "default_note", None) or "No method loaded."
            self.status.content = (f"{md_text(note, MAX_MESSAGE_CHARS)}  \nType a checkpoint file or `NAME=FILE` of predictions, then *Load method* "
                                   "(a plugin, `package.module:factory`, only from the command line: `--model`).")
        elif self.running and self.sample is not None:
            self.status.content = f"Running {md_text(', '.join(sorted(self.running)))} on {md_code(self.sample.id)}..."
        else:
            self.status.content = f"{len(methods)} method{'s' if len(methods) > 1 else ''} loaded."

    def _write_caption(self) -> None:
        lines = []
        for method in self.registry.methods():
            if method.name in self.running:
                lines.append(f"**{md_text(method.name)}**: running...")
                continue
            prediction, scores, error = self.shown_prediction(method)
            if prediction is None:
                continue
            if not self.results[method.name].is_scored:
                lines.append(f"**{md_text(method.name)}**: scoring...")
                continue
            lines.append(caption_line(method.name, prediction, scores, error))
            self._label_boxes(method, prediction, scores)
            lines += self.clean.caption_lines(method, prediction)
        method = self.inspected()
        scored = self.results.get(method.name) if method else None
        if scored is not None and self.sample is not None:
            points = predicted_points(self.sample, scored.prediction)
            if points is not None:
                counts = np.bincount(role_confusion(points[1], points[2]), minlength=4)
                lines.append(f"roles of {md_text(method.name)}'s {len(points[1]):,} points: "
                             + ", ".join(f"{CONFUSION_NAMES[i].split(' (')[0]} {counts[i]:,}" for i in range(4)))
        self.caption.content = "  \n".join(lines)

    def _label_boxes(self, method: LoadedMethod, prediction, scores) -> None:
        """The caption's e_step and verdict as a scene label by the method's target box (issue 17)."""
        if prediction.T_cam_target is None or self.sample is None or scores is None or scores.e_step is None:
            self.layers.set_caption(method.slot, None, None)
            return
        corners = box_corners_cam(self.sample.kit.parts[self.sample.target], prediction.T_cam_target)
        text = f"{method.name}: e_step {scores.e_step:.3f} {'pass' if scores.passed else 'fail'}"
        self.layers.set_caption(method.slot, text, corners)

    def _write_legend(self) -> None:
        entries = []
        for method in self.registry.methods():
            target_hex, assembly_hex = slot_box_hex(method.slot)
            entries += [(target_hex, f"target box, {method.name} (solid)", "solid"),
                        (assembly_hex, f"assembly box, {method.name} (solid)", "solid"),
                        (slot_cad_hex(method.slot), f"CAD at {method.name}'s poses (faint: assembled)", "fill")]
            entries += self.clean.legend_entries(method)
        if entries:
            entries.append(("#777777", "ground truth boxes are dashed", "dashed"))
        mode = self.dp.colour_by.value
        if mode == "role confusion":
            entries += [(CONFUSION_HEX[i], f"points: {CONFUSION_NAMES[i]}", "fill") for i in range(4)]
        elif mode == "predicted role":
            entries += [(roles.TARGET_HEX, "points predicted target", "fill"), (roles.BASE_HEX, "points predicted base", "fill"),
                        (roles.OTHER_HEX, "points predicted background", "fill")]
        if self.show_votes.value:
            entries += [(VOTE_INLIER_HEX, "votes in the mean-shift mode", "fill"), (VOTE_OUTLIER_HEX, "other votes", "fill"),
                        (MODE_HEX, "voted keypoint (mode)", "fill"), (GT_KEYPOINT_HEX, "ground-truth keypoint", "fill")]
        self.legend.content = draw.legend_html(entries) if entries else ""

    # -- the vote inspector --------------------------------------------------------------------------
    def _head_key(self) -> str:
        return pv.HEADS[self.head.value]

    def _model_keypoints(self, prediction):
        annotated = self.app.target_keypoints(self.sample.kit, self.sample.target) if self.sample is not None else None
        return pv.model_keypoints(prediction, annotated)

    def _inspected_changed(self) -> None:
        with self._lock:
            self.disabled = {"target": set(), "assembled": set()}
            for method in self.registry.methods():
                self._draw_method(method)
            if self.draws_points(self.dp.colour_by.value):
                self.draw_points(self.dp.colour_by.value)
            self._after_results()

    def _head_changed(self) -> None:
        with self._lock:
            self._redraw_inspector()

    def set_disabled(self, head: str, off: set[int]) -> None:
        """Switch keypoints of a head off (and the others on); the pose, boxes and caption follow at once."""
        with self._lock:
            self.disabled[head] = set(off)
            method = self.inspected()
            if method is not None:
                self._draw_method(method)
            self._after_results()

    def _use_toggled(self, i: int, box) -> None:
        if self._syncing:
            return
        head = self._head_key()
        off = set(self.disabled[head])
        off.discard(i) if box.value else off.add(i)
        self.set_disabled(head, off)

    def _ensure_use_boxes(self, k: int) -> None:
        gui = self.session.client.gui
        while len(self.use_boxes) < k:
            i = len(self.use_boxes)
            with self.votes_folder:
                box = gui.add_checkbox(f"Use keypoint {i}", initial_value=True)
            box.on_update(lambda _e, i=i, box=box: self._use_toggled(i, box))
            self.use_boxes.append(box)
        for i, box in enumerate(self.use_boxes):
            box.visible = i < k

    def _redraw_inspector(self) -> None:
        with self._lock:
            method = self.inspected()
            scored = self.results.get(method.name) if method else None
            head = self._head_key()
            prediction = scored.prediction if scored else None
            hv = pv.head_votes(prediction, head) if prediction is not None else None
            if hv is None or hv.keypoints is None or self.sample is None:
                self.keypoint_table.content = ("No votes: the method gave none for this head." if scored is not None
                                               else "No prediction on this sample yet.")
                self.layers.show_votes(False)
                self._ensure_use_boxes(0)
                return
            k = len(hv.keypoints)
            self._syncing = True
            try:
                options = ["all", *map(str, range(k))]
                if list(self.keypoint.options) != options:
                    self.keypoint.options = options
                self._ensure_use_boxes(k)
                for i in range(k):
                    self.use_boxes[i].value = i not in self.disabled[head]
            finally:
                self._syncing = False
            model_kps = self._model_keypoints(prediction)
            truth = None if model_kps is None or len(model_kps) != k else pv.ground_truth_keypoints(self.sample, model_kps, head)
            errors = pv.keypoint_errors_mm(hv.keypoints, truth)
            self.keypoint_table.content = keypoint_table(hv, errors, self.disabled[head])
            self._draw_votes(hv, truth)

    def _draw_votes(self, hv: pv.HeadVotes, truth) -> None:
        if not self.show_votes.value:
            self.layers.show_votes(False)
            return
        k = len(hv.keypoints)
        chosen = list(range(k)) if self.keypoint.value == "all" else [int(self.keypoint.value)]
        votes = inlier = None
        if hv.votes is not None and len(hv.votes):
            votes = hv.votes[:, chosen, :].transpose(1, 0, 2).reshape(-1, 3)
            inlier = (hv.inliers[chosen].reshape(-1) if hv.inliers is not None else np.zeros(len(votes), bool))
            if len(votes) > MAX_VOTES_SHOWN:
                pick = np.random.default_rng(0).choice(len(votes), MAX_VOTES_SHOWN, replace=False)
                votes, inlier = votes[pick], inlier[pick]
        part = self.sample.kit.parts[self.sample.target]
        self.layers.set_votes(votes, inlier, hv.keypoints[chosen], None if truth is None else truth[chosen],
                              [str(i) for i in chosen], radius_m=part.diameter_m * 0.03,
                              point_size_m=self.dp.point_size_mm.value / 1000)
        self.layers.show_votes(True)


def caption_line(name: str, prediction, scores, error: str | None) -> str:
    """The paper's caption for one method on one sample ('T/A: x/y mm, e_step = z, pass'), SSA,
    and the failure reason where a pose is missing. ``scores``: pvra_viz.metrics.SampleScore."""
    from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD

    if scores is None:
        if not prediction.has_pose:
            return f"**{md_text(name)}**: no pose: {md_text(prediction.failure or 'no reason given', MAX_MESSAGE_CHARS)}"
        return f"**{md_text(name)}**: pose drawn; metrics unavailable ({md_text(error, MAX_MESSAGE_CHARS)})"

    def mm(value):
        return "-" if value is None else f"{value:.1f}"

    parts = [f"**{md_text(name)}**: T/A: {mm(scores.mssd_target_mm)}/{mm(scores.mssd_assembly_mm)} mm"]
    if scores.e_step is not None:
        verdict = "**pass**" if scores.passed else "**fail**"
        parts.append(f"e_step = {scores.e_step:.3f}, {verdict} at {HEADLINE_THRESHOLD:g} d")
    else:
        parts.append(f"no pose: {md_text(scores.failure or prediction.failure or 'no reason given', MAX_MESSAGE_CHARS)}")
    parts.append("SSA -" if scores.ssa is None else f"SSA {scores.ssa:.3f}")
    text = ", ".join(parts)
    if prediction.info and prediction.info.get("refit_disabled"):
        off = "; ".join(f"{'KpOF' if h == 'target' else 'AKpOF'} {md_text(', '.join(map(str, v)))}"
                        for h, v in prediction.info["refit_disabled"].items())
        text += f" (refit without keypoints {off})"
    return text


def keypoint_table(hv: pv.HeadVotes, errors_mm, off: set[int]) -> str:
    """Markdown: per keypoint whether it is used, its votes (in the mode / all) and its error."""
    m = 0 if hv.votes is None else len(hv.votes)
    rows = ["| kp | used | votes in mode | error (mm) |", "|---|---|---|---|"]
    for i in range(len(hv.keypoints)):
        n_in = int(hv.inliers[i].sum()) if hv.inliers is not None else 0
        err = "-" if errors_mm is None or not np.isfinite(errors_mm[i]) else f"{errors_mm[i]:.2f}"
        rows.append(f"| {i} | {'no' if i in off else 'yes'} | {n_in}/{m} | {err} |")
    return "\n".join(rows)
