"""The Dataset view with a corruption chosen: every loaded method on the clean input of the shown
sample too, its boxes drawn thin and faint beside the corrupted input's (*Clean predictions
(faint)*), and the caption saying how far the corruption moved each pose.

Owned by the PredictionPanel and run under its lock. The clean sample comes from the view's
sample prefetcher and its predictions from the shared worker, asked for under a token of their
own: a tab's shown request withdraws its other queued requests, and the clean and the corrupted
sample are two requests of one tab. Results come back through the view's applier.
"""

from __future__ import annotations

import functools
from concurrent.futures import Future

import numpy as np

from pvra_viz.viewer.prediction_layers import clean_box_hex


class _CleanRequests:
    """The token a tab's clean-input predictions are asked for under."""


class CleanPredictions:
    def __init__(self, panel, caption_line) -> None:
        self.panel = panel
        self.caption_line = caption_line  # (name, prediction, scores, error) -> the caption's markdown line
        self.results: dict[str, object] = {}  # method -> its Scored prediction on the clean input
        self.token = _CleanRequests()

    def corruption_changed(self, corrupted: bool) -> None:
        """The Dataset view chose a corruption (or none): the toggle means something or not."""
        self.panel.show_clean.disabled = not corrupted

    def toggled(self) -> None:
        with self.panel._lock:
            self.request(self.panel.sample)
            self.panel._after_results()

    def request(self, sample) -> None:
        """Under the panel's lock: forget the clean predictions drawn, and when the toggle is on and
        ``sample`` (the shown one) is corrupted, ask for every method's prediction on it read clean."""
        panel, dp = self.panel, self.panel.dp
        self.results = {}
        methods = panel.registry.methods()
        for method in methods:
            panel.layers.clear_clean(method.slot)
        clean, shown = dp.clean_dataset, dp.shown
        if not (panel.show_clean.value and sample is not None and clean is not None and dp.dataset is not clean
                and methods):
            panel.registry.runner.withdraw(self.token)
            return
        points = dp._points_choice()
        dp.prefetcher.prefetch(clean, [(shown.step, shown.index)], points)
        loaded = dp.prefetcher.pending(clean, shown.step, shown.index, points)
        if loaded is None:
            return

        def on_loaded(f: Future) -> None:  # on the prefetch worker: takes no panel lock
            if f.cancelled() or f.exception() is not None or panel.sample is not sample:
                return
            clean_sample = f.result()[0]
            for method in methods:
                future = panel.registry.prediction(clean, clean_sample, method, viewer=self.token)
                future.add_done_callback(dp.applier.on_done(functools.partial(self._arrived, method, sample)))

        loaded.add_done_callback(on_loaded)

    def _arrived(self, method, sample, future: Future) -> None:
        """On the applier: a method's prediction on the clean input of the shown sample."""
        if future.cancelled() or future.exception() is not None:
            return
        panel = self.panel
        with panel._lock:
            if (sample is not panel.sample or panel.registry.get(method.name) is not method
                    or not panel.show_clean.value):
                return
            scored = self.results[method.name] = future.result()
            prediction = scored.prediction
            part = sample.kit.parts[sample.target]
            panel.layers.set_clean_prediction(method.slot, part, prediction.T_cam_target, prediction.T_cam_assembled)
            panel.layers.set_visible(method.slot, "clean", True)
            if not scored.is_scored:
                def scored_now() -> None:
                    with panel._lock:
                        if sample is panel.sample and self.results.get(method.name) is scored:
                            panel._write_caption()

                scored.when_scored(lambda: panel.dp.applier.post(scored_now))
            panel._write_caption()
            panel._write_legend()

    def caption_lines(self, method, corrupted) -> list[str]:
        """The caption's line for ``method`` on the clean input, once scored ([] otherwise)."""
        scored = self.results.get(method.name)
        if scored is None or not scored.is_scored:
            return []
        prediction = scored.prediction
        text = self.caption_line(f"{method.name} on the clean input", prediction, scored.scores, scored.score_error)
        moves = []
        for label, a, b in (("target", prediction.T_cam_target, corrupted.T_cam_target),
                            ("assembled", prediction.T_cam_assembled, corrupted.T_cam_assembled)):
            if a is not None and b is not None:  # the distance between the two predicted positions
                moves.append(f"{label} {np.linalg.norm(np.asarray(a)[:3, 3] - np.asarray(b)[:3, 3]) * 1e3:.1f} mm")
        if moves:
            text += "; the corruption moved its " + ", ".join(moves)
        return [text]

    def legend_entries(self, method) -> list[tuple[str, str, str]]:
        if method.name not in self.results:
            return []
        target_hex, assembly_hex = clean_box_hex(method.slot)
        return [(target_hex, f"target box, {method.name} on the clean input (thin)", "solid"),
                (assembly_hex, f"assembly box, {method.name} on the clean input (thin)", "solid")]
