"""The Evaluation view's analysis panel: the e_step histogram of every method (overlaid), the
per-step x target-part table, the role confusion matrix, the what-if table and the paired
comparison of the shown evaluation; and a second evaluation folder compared with it (the e_step
scatter, one point per sample, and the samples B fixes and breaks).

Every plot and table leads to the samples behind it in one action: viser 1.1.1's plots report no
clicks (neither uPlot's nor Plotly's component sends an event to Python), so beside each one a
dropdown lists its non-empty bins / cells with their sample counts and a button opens the
Failures view filtered to exactly those samples (``FailuresPanel.filter_to``). The numbers are
:mod:`pvra_viz.analysis` (no viser there).
"""

from __future__ import annotations

import html
import threading
from pathlib import Path

import numpy as np

from pvra_viz import analysis, triage
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_document, md_text
from pvra_viz.analysis import Cell
from pvra_viz.metrics.whatif import variant_label

NONE = "-"
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f")
LIST_FIXED = "fixed by B (A fails, B passes)"
LIST_BROKEN = "broken by B (A passes, B fails)"


def accuracy_interval(outcomes) -> tuple[float, float] | None:
    """The metrics engine's 95 % interval of an accuracy (the mean of 0/1 outcomes): Wilson's,
    which keeps its coverage on the small cells of the per-step x part table (None: no samples)."""
    from pvra_viz.metrics.intervals import proportion_ci

    ci = proportion_ci(int(np.sum(outcomes)), len(outcomes))
    return None if ci is None else (ci[0], ci[1])


def histogram_figure(hist: analysis.Histogram):
    """Overlaid bars, one colour per method, the 0.15 d pass threshold as a dashed line."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for i, (method, counts) in enumerate(hist.counts.items()):
        fig.add_trace(go.Bar(x=hist.bin_labels, y=counts, name=html.escape(method), opacity=0.55,
                             marker_color=PALETTE[i % len(PALETTE)]))
    threshold_at = int(round(analysis.HEADLINE_THRESHOLD / analysis.BIN_WIDTH)) - 0.5  # between two categories
    fig.add_shape(type="line", x0=threshold_at, x1=threshold_at, y0=0, y1=1, yref="paper",
                  line=dict(dash="dash", color="#444", width=1))
    fig.update_layout(barmode="overlay", title=dict(text="e_step per sample (x d; dashed: pass threshold 0.15)",
                                                    font=dict(size=12)),
                      margin=dict(l=40, r=10, t=40, b=70), legend=dict(orientation="h", y=1.02, x=0),
                      xaxis=dict(tickangle=-60, tickfont=dict(size=9), type="category"),
                      yaxis=dict(title="samples"), bargap=0.05)
    return fig


def scatter_figure(comparison: analysis.Comparison):
    """e_step of A (x) against B (y), one point per sample; the diagonal and the pass thresholds."""
    import plotly.graph_objects as go

    top = max([analysis.HIST_MAX, *comparison.e_a.tolist(), *comparison.e_b.tolist()])
    t = analysis.HEADLINE_THRESHOLD
    fig = go.Figure(go.Scatter(x=comparison.e_a, y=comparison.e_b, mode="markers", text=[html.escape(i) for i in comparison.sample_ids],
                               marker=dict(size=6, color=PALETTE[0], opacity=0.7), name="samples"))
    fig.add_shape(type="line", x0=0, y0=0, x1=top, y1=top, line=dict(color="#999", width=1))
    fig.add_shape(type="line", x0=t, x1=t, y0=0, y1=top, line=dict(dash="dash", color="#444", width=1))
    fig.add_shape(type="line", x0=0, x1=top, y0=t, y1=t, line=dict(dash="dash", color="#444", width=1))
    fig.update_layout(title=dict(text="e_step per sample: A (x) against B (y); below the diagonal B is better",
                                 font=dict(size=12)),
                      margin=dict(l=50, r=10, t=40, b=40), showlegend=False,
                      xaxis=dict(title=f"A: {html.escape(comparison.label_a)}"),
                      yaxis=dict(title=f"B: {html.escape(comparison.label_b)}"))
    return fig


class EvaluationAnalysis:
    """Built inside the Evaluation view's folder; hidden until an evaluation is shown."""

    def __init__(self, session) -> None:
        self.session = session
        self._lock = threading.RLock()
        self.folder_path: Path | None = None
        self.rows: list[triage.Row] = []
        self.other_path: Path | None = None
        self.other_rows: list[triage.Row] = []
        self.hist: analysis.Histogram | None = None
        self.parts: analysis.PartTable | None = None
        self.confusion: list[analysis.Confusion] = []
        self.comparison: analysis.Comparison | None = None
        self.paired: list[analysis.Comparison] = []
        # id(dropdown) -> option text -> (evaluation folder the Failures view must have open, the cell)
        self.choices: dict[int, dict[str, tuple[Path, Cell]]] = {}
        self.on_selected = None  # (folder, Cell) -> None: the Evaluation view's 3D area shows a chosen cell
        self.hist_plot = None
        self.scatter_plot = None
        # Plotly's 3 MB script goes to a tab with its first plot: drawn only once the Evaluation view
        # is open (a start-up evaluation must not load every tab that never looks at it).
        self.active = False
        self._pending: dict[str, object] = {}  # "hist" / "scatter" -> figure not sent yet
        gui = session.client.gui
        self.folder = gui.add_folder("Analysis", visible=False)
        with self.folder:
            self.intro = gui.add_markdown("")
            self.hist_bin = gui.add_dropdown("Histogram bin", [NONE], initial_value=NONE,
                                             hint="a method's bin of the histogram above, with its sample count")
            self.hist_open = gui.add_button("Open bin in Failures", disabled=True)
            self.parts_md = gui.add_markdown("")
            self.part_cell = gui.add_dropdown("Table cell", [NONE], initial_value=NONE,
                                              hint="a cell of the table above: method, step and target part")
            self.part_open = gui.add_button("Open cell in Failures", disabled=True)
            self.confusion_md = gui.add_markdown("")
            self.confusion_cell = gui.add_dropdown("Confusion cell", [NONE], initial_value=NONE,
                                                   hint="the samples with at least one point of this true role "
                                                        "given this predicted role")
            self.confusion_open = gui.add_button("Open confusion cell in Failures", disabled=True)
            self.whatif_md = gui.add_markdown("")
            self.whatif_cell = gui.add_dropdown("What-if cell", [NONE], initial_value=NONE,
                                                hint="a method's failing samples that pass with this component removed")
            self.whatif_open = gui.add_button("Open what-if samples in Failures", disabled=True)
            self.paired_md = gui.add_markdown("")
            self.paired_list = gui.add_dropdown("Paired list", [NONE], initial_value=NONE,
                                                hint="the samples one method passes and the other fails")
            self.paired_open = gui.add_button("Open paired list in Failures", disabled=True)
        self.compare_folder = gui.add_folder("Compare with another evaluation", visible=False)
        with self.compare_folder:
            self.other_text = gui.add_text("Other evaluation folder (B)", initial_value="",
                                           hint="another pvra-viz evaluate output folder: another checkpoint, a baseline")
            self.compare_button = gui.add_button("Compare")
            self.method_a = gui.add_dropdown("Method of A (shown)", [NONE], initial_value=NONE)
            self.method_b = gui.add_dropdown("Method of B", [NONE], initial_value=NONE)
            self.compare_md = gui.add_markdown("")
            self.compare_list = gui.add_dropdown("Comparison list", [NONE], initial_value=NONE)
            self.compare_open = gui.add_button("Open comparison list in Failures", disabled=True)
        self._pairs = ((self.hist_bin, self.hist_open), (self.part_cell, self.part_open),
                       (self.confusion_cell, self.confusion_open), (self.whatif_cell, self.whatif_open),
                       (self.paired_list, self.paired_open),
                       (self.compare_list, self.compare_open))
        for dropdown, button in self._pairs:
            button.on_click(lambda _e, d=dropdown: self.open_choice(d))
            dropdown.on_update(lambda _e, d=dropdown, b=button: self._selected(d, b))
        self.compare_button.on_click(lambda _e: self.load_other(self.other_text.value))
        self.method_a.on_update(lambda _e: self._recompare())
        self.method_b.on_update(lambda _e: self._recompare())

    # -- the shown evaluation ---------------------------------------------------------------------
    def show(self, folder: Path) -> bool:
        """Analyse ``folder``'s samples.csv (the evaluation the Evaluation view shows)."""
        folder = Path(folder).resolve()
        try:
            rows = triage.read_samples_csv(folder / "samples.csv")
        except triage.TriageError as e:
            self.session.notify("Cannot analyse the evaluation", str(e), error=True)
            return False
        try:
            self._analyse(folder, rows)
        except Exception as e:  # an odd table must not take the Evaluation view's report with it
            self.session.notify("Cannot analyse the evaluation", f"{folder / 'samples.csv'}: {type(e).__name__}: {e}",
                                error=True)
            return False
        return True

    def _analyse(self, folder: Path, rows: list[triage.Row]) -> None:
        with self._lock:
            self.folder_path, self.rows = folder, rows
            self.hist = analysis.histogram(rows)
            self.parts = analysis.part_table(rows, accuracy_interval)
            self.confusion = analysis.confusions(rows)
            self._draw_histogram()
            self.intro.content = (f"{len(rows)} rows of {md_code(folder.name + '/samples.csv')}. Choose a bin or cell below a plot "
                                  "or table and open exactly its samples in the *Failures* view.")
            self.parts_md.content = md_document("#### Per step and target part\n\nCells: evaluated / samples · Step Acc@0.15d "
                                     "[95 % Wilson interval] over the evaluated samples · median e_step\n\n"
                                                + self.parts.markdown())
            self._set_choices(self.part_cell, {
                f"{m}: step {s}, {t or '-'} ({c.n_rows})": (folder, c.cell)
                for (s, t, m), c in sorted(self.parts.cells.items(), key=lambda kv: (kv[0][2], kv[0][0], kv[0][1]))})
            self._draw_confusion()
            self._draw_whatif_and_paired()
            methods = triage.methods_of(rows) or [NONE]
            self.method_a.options = methods
            self.method_a.value = next((m for m in methods if m != "gt"), methods[0])
            self.folder.visible = True
            self.compare_folder.visible = True
            if self.other_path is not None:
                self._recompare()

    def _draw_histogram(self) -> None:
        self._plot("hist", histogram_figure(self.hist))
        folder = self.folder_path
        options = {}
        for method in self.hist.counts:
            for b, label in enumerate(self.hist.bin_labels):
                cell = self.hist.cells.get((method, b))
                if cell is not None:
                    options[f"{method}: {label} ({len(cell)})"] = (folder, cell)
        self._set_choices(self.hist_bin, options)

    def _draw_confusion(self) -> None:
        if not self.confusion:
            self.confusion_md.content = ("#### Role confusion\n\n*No role counts in samples.csv* (none of these "
                                         "methods labels points, or the table predates the roles_* columns).")
            self._set_choices(self.confusion_cell, {})
            return
        self.confusion_md.content = ("#### Role confusion (points over all labelled samples; fraction of each true "
                                     "role's points)\n\n" + "\n\n".join(c.markdown() for c in self.confusion))
        options = {}
        for c in self.confusion:
            for truth in analysis.ROLES:
                for pred in analysis.ROLES:
                    cell = c.cells.get((truth, pred))
                    if cell is not None:
                        options[f"{c.method}: {truth} as {pred} ({len(cell)})"] = (self.folder_path, cell)
        self._set_choices(self.confusion_cell, options)

    def _draw_whatif_and_paired(self) -> None:
        table = analysis.whatif(self.rows)
        if table is None:
            self.whatif_md.content = "#### What-if\n\n*No what-if columns in samples.csv* (an older evaluation)."
            self._set_choices(self.whatif_cell, {})
        else:
            self.whatif_md.content = md_document("#### What-if, all steps: the failing samples each removal makes pass\n\nStep Acc@0.15d / "
                                      "SLA-AUC over the evaluated samples with that component of the estimate "
                                      "replaced by the ground truth's; (n): failing samples it would make pass.\n\n"
                                                 + table.markdown())
            self._set_choices(self.whatif_cell, {
                f"{m}: {variant_label(v)} ({len(c)})": (self.folder_path, c) for (m, v), c in table.fixes.items()})
        pairs = analysis.paired_comparisons(self.rows)
        self.paired = pairs
        if not pairs:
            self.paired_md.content = "#### Paired comparison\n\n*One method only: nothing to compare.*"
            self._set_choices(self.paired_list, {})
            return
        lines = ["#### Paired comparison (B - A on the samples both scored, failures as misses)", ""]
        lines += [f"- **{md_text(c.label_a)} -> {md_text(c.label_b)}**: {c.summary()}"
                  for c in pairs]
        self.paired_md.content = md_document("\n".join(lines))
        options = {}
        for c in pairs:
            options[f"{c.label_a} -> {c.label_b}: fixed by {c.label_b} ({len(c.fixed)})"] = (self.folder_path, c.fixed)
            options[f"{c.label_a} -> {c.label_b}: broken by {c.label_b} ({len(c.broken)})"] = (self.folder_path, c.broken)
        self._set_choices(self.paired_list, options)

    def set_active(self, active: bool) -> None:
        """Called by the Evaluation view when it opens or closes: draws the plots waiting for it."""
        with self._lock:
            self.active = active
            if active:
                for which, fig in list(self._pending.items()):
                    self._plot(which, fig)

    def _plot(self, which: str, fig) -> None:
        """Send ``fig`` as the histogram or the scatter (now if the view is open, else when it opens)."""
        if not self.active:
            self._pending[which] = fig
            return
        self._pending.pop(which, None)
        handle = self.hist_plot if which == "hist" else self.scatter_plot
        if handle is not None:
            handle.figure = fig
            return
        folder, before = (self.folder, self.hist_bin) if which == "hist" else (self.compare_folder, self.compare_md)
        with folder:
            handle = self.session.client.gui.add_plotly(fig, aspect=1.3 if which == "hist" else 1.0,
                                                        order=before.order - 0.5, config={"displayModeBar": False})
        if which == "hist":
            self.hist_plot = handle
        else:
            self.scatter_plot = handle

    def _set_choices(self, dropdown, options: dict[str, tuple[Path, Cell]]) -> None:
        self.choices[id(dropdown)] = options
        dropdown.options = [NONE, *options] if options else [NONE]
        dropdown.value = NONE
        for d, b in self._pairs:
            if d is dropdown:
                b.disabled = True

    def _selected(self, dropdown, button) -> None:
        button.disabled = dropdown.value == NONE
        with self._lock:
            chosen = self.choices.get(id(dropdown), {}).get(dropdown.value)
        if chosen is not None and self.on_selected is not None:
            self.on_selected(*chosen)

    # -- to the Failures view ---------------------------------------------------------------------
    def open_choice(self, dropdown) -> bool:
        """Open the chosen bin / cell / list of ``dropdown`` in the Failures view."""
        with self._lock:
            chosen = self.choices.get(id(dropdown), {}).get(dropdown.value)
        if chosen is None:
            return False
        return self.open_in_failures(*chosen)

    def open_in_failures(self, folder: Path, cell: Cell) -> bool:
        """The Failures view on ``folder``, showing exactly ``cell``'s samples; this tab goes there."""
        failures = self.session.panels.get("Failures")
        if failures is None:
            return False
        failures.opened_once = True
        if failures.folder_path != folder and not failures.open_folder(folder):
            return False
        failures.filter_to(cell.keys, cell.label)
        if self.session.view.value != "Failures":
            self.session.view.value = "Failures"
        return True

    # -- a second evaluation ------------------------------------------------------------------------
    def load_other(self, text: str) -> bool:
        """Read evaluation B (another folder) and compare it with the shown one."""
        path = Path(text.strip()).expanduser()
        try:
            if not text.strip():
                raise triage.TriageError("type the folder of another evaluation (the --out of pvra-viz evaluate)")
            if not (path / "samples.csv").is_file():
                raise triage.TriageError(f"{path}: no samples.csv here; expected the output folder of pvra-viz evaluate")
            rows = triage.read_samples_csv(path / "samples.csv")
        except triage.TriageError as e:
            self.session.notify("Cannot compare", str(e), error=True)
            self.compare_md.content = f"**Cannot compare with** {md_code(path)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        with self._lock:
            self.other_path, self.other_rows = path.resolve(), rows
            methods = triage.methods_of(rows) or [NONE]
            keep = self.method_a.value if self.method_a.value in methods else next(
                (m for m in methods if m != "gt"), methods[0])
            self.method_b.options = methods
            self.method_b.value = keep
            self._recompare()
        return True

    def _recompare(self) -> None:
        with self._lock:
            if self.other_path is None or self.folder_path is None:
                return
            a, b = self.method_a.value, self.method_b.value
            c = analysis.compare(self.rows, a, self.other_rows, b, label_a=f"{self.folder_path.name} {a}",
                                 label_b=f"{self.other_path.name} {b}")
            self.comparison = c
            self._plot("scatter", scatter_figure(c))
            self.compare_md.content = md_document(f"A: {md_code(self.folder_path)} ({md_text(a)})  \nB: {md_code(self.other_path)} ({md_text(b)})  \n"
                                                  + c.markdown())
            self._set_choices(self.compare_list, {
                f"{LIST_FIXED} ({len(c.fixed)})": (self.folder_path, c.fixed),
                f"{LIST_BROKEN} ({len(c.broken)})": (self.other_path, c.broken)})
