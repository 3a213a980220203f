"""The Failures view: every sample a method was evaluated on, worst first, to walk through why
it failed, tag what is wrong and hand a list of sample ids on.

The rows are an evaluation's ``samples.csv`` (``pvra-viz evaluate`` or the Evaluation view);
filtering and ranking are :mod:`pvra_viz.triage` (no viser there). viser has no table widget, so
the current page is a column of buttons, one per row, whose label is the row (rank, sample id,
step, e_step, pass / fail or the failure reason): one click shows that sample in this view's own
3D area (:mod:`pvra_viz.viewer.row_scene`: the Dataset view's layers, the method's boxes
beside the ground truth), *Next failure* / *Previous failure* walk the filtered list without
leaving the view, and *Show in Dataset view* opens it there. The buttons are reused (a filter
change relabels them, it does not rebuild the GUI). The clicked row's numbers (with the pose
error split along the insertion axis), its tags and its note stay below the list. Tags and notes
are saved in ``triage.json`` beside ``samples.csv``. :meth:`FailuresPanel.filter_to` shows exactly
a given set of (method, sample) rows (the Evaluation view's plots and tables open their samples so).
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Sequence

from pvra_viz import triage
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.triage import Filter, Row, TriageError
from pvra_viz.viewer.evaluation_folder import evaluation_dataset, evaluation_samples, read_evaluation_info
from pvra_viz.viewer.failures.labels import LabelColumn
from pvra_viz.viewer.failures.text import DECOMPOSITION_COLUMNS, column_value, details_markdown, parse_range, row_label
from pvra_viz.viewer.row_scene import RowScene

PAGE_ROWS = 12
ANY = "any"
ALL = "all"
OFF = "off"
QUICK_TAGS = triage.SUGGESTED_TAGS[:3]  # occluded, symmetry flip, bad label
NO_SELECTION = "Click a row to show its sample here (or *Next failure*)."

__all__ = ["FailuresPanel", "parse_range", "row_label", "read_evaluation_info", "evaluation_dataset"]


class FailuresPanel:
    title = "Failures"
    root = "/failures"
    up_direction = "-y"

    def __init__(self, session) -> None:
        self.session = session
        self.app = session.app
        self._lock = threading.RLock()
        self._syncing = False
        self.folder_path: Path | None = None
        self.info: dict = {}
        self.rows: list[Row] = []
        self.shown: list[Row] = []          # the filtered, ranked rows
        self.page = 0
        self.selected: Row | None = None
        self.notes: triage.TriageNotes | None = None
        self._loaded = triage.SampleNotes()  # the selected sample's tags and note as last shown here
        self._conflict_pending = False
        self.only: tuple[frozenset[tuple[str, str]], str] | None = None  # filter_to's rows and why
        gui = session.client.gui
        self.root_frame = session.client.scene.add_frame(self.root, show_axes=False)
        self.folder = gui.add_folder("Failures")
        with self.folder:
            self.path = gui.add_text("Evaluation folder", initial_value=str(getattr(self.app, "evaluation_dir", None) or ""),
                                     hint="a pvra-viz evaluate output folder (samples.csv, report.json)")
            self.open_button = gui.add_button("Open evaluation")
            self.eval_info = gui.add_markdown("No evaluation open: run one in the *Evaluation* view, or type an "
                                              "evaluate output folder and *Open evaluation*.")
            self.auto_status = gui.add_markdown("", visible=False)
            self.auto_stop = gui.add_button("Stop the background evaluation", color="red", visible=False)
            self.method = gui.add_dropdown("Method", ["-"], initial_value="-")
            self.compare = gui.add_dropdown("Compare", [OFF], initial_value=OFF,
                                            hint="list the samples where one method passes and the other fails")
            with gui.add_folder("Filters"):
                self.step = gui.add_dropdown("Step", [ALL], initial_value=ALL)
                self.outcome = gui.add_dropdown("Outcome", list(triage.OUTCOMES), initial_value="all")
                self.failure = gui.add_dropdown("Failure reason", [ANY], initial_value=ANY)
                self.target = gui.add_dropdown("Target part", [ANY], initial_value=ANY)
                self.e_range = gui.add_text("Error range", initial_value="",
                                            hint="a range of e_step: MIN-MAX, e.g. 0.15-0.5; 0.15- for at least 0.15; empty = all")
                self.tag_filter = gui.add_dropdown("Tagged", [ANY], initial_value=ANY)
                self.range_column = gui.add_dropdown("Column", [OFF], initial_value=OFF,
                                                     hint="a pose-error column of samples.csv to filter by")
                self.column_range = gui.add_text("Column range", initial_value="",
                                                 hint="MIN-MAX of the chosen column, e.g. 10- for a twist over 10 degrees")
            self.only_info = gui.add_markdown("", visible=False)
            self.labels = LabelColumn(self, gui)
            self.clear_only = gui.add_button("Show all rows again", visible=False)
            self.summary = gui.add_markdown("")
            self.row_buttons = [gui.add_button(f"row {i + 1}", visible=False) for i in range(PAGE_ROWS)]
            self.prev_page = gui.add_button("Previous page", visible=False)
            self.next_page = gui.add_button("Next page", visible=False)
            self.export_button = gui.add_button("Export CSV of these sample ids", disabled=True)
            with gui.add_folder("Selected sample"):
                self.prev_failure = gui.add_button("Previous failure", disabled=True)
                self.next_failure = gui.add_button("Next failure", disabled=True)
                self.scene_status = gui.add_markdown("")
                self.details = gui.add_markdown(NO_SELECTION)
                self.quick_tags = gui.add_button_group("Toggle tag", list(QUICK_TAGS), visible=False)
                self.tags_text = gui.add_text("Tags", initial_value="", disabled=True,
                                              hint="comma-separated, e.g. occluded, bad label")
                self.note_text = gui.add_text("Note", initial_value="", multiline=True, disabled=True)
                self.save_button = gui.add_button("Save tags and note", disabled=True)
                self.reopen_button = gui.add_button("Show in Dataset view", disabled=True)
        self.scene = RowScene(session, self.root, on_drawn=self._scene_drawn)
        self._wire()
        self.opened_once = False
        session.on_disconnect.append(self._close)
        from pvra_viz.viewer.evaluation.auto_evaluate import follow_auto_evaluation

        follow_auto_evaluation(self)  # the start-up evaluation's progress, then its rows

    def _close(self) -> None:
        if self.notes is not None and self._notes_changed in self.notes.listeners:
            self.notes.listeners.remove(self._notes_changed)

    def _notes_changed(self, sample_id: str) -> None:
        """Called by the notes of the open evaluation after any tab's save. Handed to a thread: the
        saving tab holds its own lock, and two tabs saving at once must not wait on each other."""
        threading.Thread(target=self._apply_notes_change, args=(sample_id,), name="pvra-triage-sync",
                         daemon=True).start()

    def _apply_notes_change(self, sample_id: str) -> None:
        """Relabel the rows; the selected sample's fields follow too, unless this tab's user has
        edited them (then Save says so)."""
        with self._lock:
            if self.notes is None:
                return
            self._refresh_method_choices()
            self._draw_page(self.notes.tags())
            if self.selected is not None and self.selected.sample_id == sample_id:
                stored = self.notes.get(sample_id)
                self._set_fields(stored, tags=self.tags_text.value == ", ".join(self._loaded.tags),
                                 note=self.note_text.value == self._loaded.note)

    def _set_fields(self, entry: triage.SampleNotes, tags: bool, note: bool) -> None:
        """Show ``entry``'s tags and/or note in the fields and remember them as what was shown."""
        self._syncing = True
        try:
            if tags:
                self.tags_text.value = ", ".join(entry.tags)
                self._loaded.tags = list(entry.tags)
            if note:
                self.note_text.value = entry.note
                self._loaded.note = entry.note
        finally:
            self._syncing = False

    # -- wiring --------------------------------------------------------------------------------
    def _wire(self) -> None:
        self.open_button.on_click(lambda _e: self.open_folder(self.path.value))
        for control in (self.method, self.compare, self.step, self.outcome, self.failure, self.target, self.e_range,
                        self.tag_filter, self.range_column, self.column_range, self.labels.filter):
            control.on_update(lambda _e: self._filters_changed())
        for i, button in enumerate(self.row_buttons):
            button.on_click(lambda _e, i=i: self.click_row(self.page * PAGE_ROWS + i))
        self.prev_page.on_click(lambda _e: self.set_page(self.page - 1))
        self.next_page.on_click(lambda _e: self.set_page(self.page + 1))
        self.export_button.on_click(lambda e: self.export(e.client))
        self.quick_tags.on_click(lambda _e: self.toggle_tag(self.quick_tags.value))
        self.save_button.on_click(lambda _e: self.save_notes(self.tags_text.value, self.note_text.value))
        self.reopen_button.on_click(lambda _e: self.selected is not None and self.open_in_dataset_view(self.selected))
        self.next_failure.on_click(lambda _e: self.step_failure(+1))
        self.prev_failure.on_click(lambda _e: self.step_failure(-1))
        self.clear_only.on_click(lambda _e: self.clear_filter_to())

    # -- panel protocol -------------------------------------------------------------------------
    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.root_frame.visible = active
        self.scene.set_active(active)
        if active and not self.opened_once:
            self.opened_once = True
            if self.folder_path is None and self.path.value.strip():
                self.open_folder(self.path.value)

    def on_kit_changed(self) -> None:
        pass  # the rows are numbers from samples.csv; the kit matters only in the Dataset view

    # -- opening --------------------------------------------------------------------------------
    def open_folder(self, path: str | Path) -> bool:
        """Open an evaluation folder (or its samples.csv); on failure say why, keep what was shown."""
        p = Path(str(path).strip()).expanduser()
        folder = p.parent if p.name == "samples.csv" else p
        try:
            if not str(path).strip():
                raise TriageError("type an evaluation folder (the --out of pvra-viz evaluate)")
            if not (folder / "samples.csv").is_file():
                raise TriageError(f"{folder}: no samples.csv here; expected the output folder of pvra-viz evaluate")
            rows = triage.read_samples_csv(folder / "samples.csv")
            notes = triage.notes_for(folder, owner=self.app)
        except TriageError as e:
            self.session.notify("Cannot open evaluation", str(e), error=True)
            self.eval_info.content = f"**Cannot open** {md_code(folder)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        with self._lock:
            if self.notes is not None and self._notes_changed in self.notes.listeners:
                self.notes.listeners.remove(self._notes_changed)
            notes.listeners.append(self._notes_changed)
            self.folder_path, self.rows, self.notes = folder.resolve(), rows, notes
            self.info = read_evaluation_info(folder)
            self.labels.find_beside(folder)
            self.selected = None
            self._set_only(None)
            self.scene.clear()
            methods = triage.methods_of(rows) or ["-"]
            self._syncing = True
            try:
                self.path.value = str(self.folder_path)
                self.method.options = methods
                # The oracle passes everywhere: start on the first method that can fail.
                self.method.value = next((m for m in methods if m != "gt"), methods[0])
                self.step.options = [ALL, *[str(s) for s in sorted({r.step for r in rows})]]
                self.step.value = ALL
                self.outcome.value = "all"
                self.target.options = [ANY, *sorted({r.target for r in rows if r.target})]
                self.target.value = ANY
                self.e_range.value = ""
                present = [c for c in DECOMPOSITION_COLUMNS if any(column_value(r, c) is not None for r in rows)]
                self.range_column.options = [OFF, *present]
                self.range_column.value = OFF
                self.column_range.value = ""
            finally:
                self._syncing = False
            dataset = evaluation_dataset(self.info)
            n_samples = len({r.sample_id for r in rows})
            self.eval_info.content = (f"**{len(rows)} rows**: {n_samples} samples x {len(methods)} method(s) "
                                      f"({md_text(', '.join(methods))})  \n{md_code(self.folder_path)}"
                                      + (f"  \ndataset {md_code(dataset)}" if dataset else "")
                                      + (f"  \n**Tags and notes not read**: {md_text(notes.error, MAX_MESSAGE_CHARS)}"
                                         " (the rows are shown with the tags as last read, if any; saving is refused until the file is mended)"
                                         if notes.error else ""))
            self._refresh_method_choices()
            self.refresh()
            self._show_selected(None)
            first = self._failure_index(+1)
            if first is None and self.shown:
                first = 0
        if first is not None:  # the view opens on its worst row, drawn in its 3D area
            self.click_row(first)
        return True

    def _refresh_method_choices(self) -> None:
        """Failure reasons, tags and comparisons for the chosen method."""
        method = self.method.value
        others = [m for m in triage.methods_of(self.rows) if m != method]
        compare = [OFF, *[f"{method} passes, {o} fails" for o in others], *[f"{o} passes, {method} fails" for o in others]]
        reasons = triage.failure_reasons(r for r in self.rows if r.method == method)
        tags = self.notes.all_tags() if self.notes else []
        self._syncing = True
        try:
            for control, options in ((self.compare, compare), (self.failure, [ANY, *reasons]),
                                     (self.tag_filter, [ANY, *tags])):
                keep = control.value if control.value in options else options[0]
                control.options = options
                control.value = keep
        finally:
            self._syncing = False

    # -- filtering ------------------------------------------------------------------------------
    def current_filter(self) -> Filter:
        """The Filter the controls describe. Raises ValueError for a malformed e_step range."""
        lo, hi = parse_range(self.e_range.value)
        return Filter(method=None if self.method.value == "-" else self.method.value,
                      steps=None if self.step.value == ALL else frozenset({int(self.step.value)}),
                      outcome=self.outcome.value,
                      failure=None if self.failure.value == ANY else self.failure.value,
                      target=None if self.target.value == ANY else self.target.value,
                      e_min=lo, e_max=hi,
                      tag=None if self.tag_filter.value == ANY else self.tag_filter.value)

    def _filters_changed(self) -> None:
        if self._syncing:
            return
        with self._lock:
            self._refresh_method_choices()
            self.page = 0
            self.refresh()

    def refresh(self) -> None:
        """Re-filter and redraw the list (keeps the page where possible)."""
        with self._lock:
            if self.folder_path is None:
                return
            try:
                f = self.current_filter()
            except ValueError as e:
                self.summary.content = f"**{md_text(e, MAX_MESSAGE_CHARS)}**"
                return
            tags = self.notes.tags() if self.notes else {}
            compare = self.compare.value
            if self.only is not None:  # filter_to: exactly these rows, whatever the controls say
                keys = self.only[0]
                rows = triage.rank(r for r in self.rows if (r.method, r.sample_id) in keys)
            elif compare != OFF:
                rows = self._disagreeing_rows(f, compare, tags)
            else:
                rows = triage.filter_rows(self.rows, f, tags)
            if self.only is None and self.range_column.value != OFF:
                try:
                    lo, hi = parse_range(self.column_range.value, what=self.range_column.value)
                except ValueError as e:
                    self.summary.content = f"**{md_text(e, MAX_MESSAGE_CHARS)}**"
                    return
                rows = triage.in_column_range(rows, self.range_column.value, lo, hi)
            if self.only is None:
                rows = self.labels.keep(rows)
            self.shown = rows
            self._draw_page(tags)
            self._update_walk_buttons()

    def _disagreeing_rows(self, f: Filter, compare: str, tags) -> list[Row]:
        """The rows of the failing method where ``compare`` ('A passes, B fails') holds, filtered by
        everything but method and outcome (the comparison decides those)."""
        passing, failing = compare.split(" passes, ")
        failing = failing[: -len(" fails")]
        a_only, _ = triage.disagreements(self.rows, passing, failing)
        keep = {(d.fails.sample_id) for d in a_only}
        candidates = [r for r in self.rows if r.method == failing and r.sample_id in keep]
        g = Filter(steps=f.steps, failure=f.failure, target=f.target, e_min=f.e_min, e_max=f.e_max, tag=f.tag)
        return triage.filter_rows(candidates, g, tags)

    def set_page(self, page: int) -> None:
        with self._lock:
            n_pages = max(1, -(-len(self.shown) // PAGE_ROWS))
            self.page = max(0, min(page, n_pages - 1))
            self._draw_page(self.notes.tags() if self.notes else {})

    def _draw_page(self, tags: dict) -> None:
        n = len(self.shown)
        n_pages = max(1, -(-n // PAGE_ROWS))
        self.page = max(0, min(self.page, n_pages - 1))
        start = self.page * PAGE_ROWS
        for i, button in enumerate(self.row_buttons):
            k = start + i
            if k < n:
                row = self.shown[k]
                button.label = row_label(k + 1, row, tags.get(row.sample_id, [])) + self.labels.suffix(row)
                button.color = None if row.passed else "orange" if row.e_step is not None else "red"
                button.visible = True
            else:
                button.visible = False
        self.prev_page.visible = self.next_page.visible = n_pages > 1
        self.prev_page.disabled = self.page == 0
        self.next_page.disabled = self.page >= n_pages - 1
        self.export_button.disabled = n == 0
        scope = (f"method **{md_text(self.method.value)}**" if self.compare.value == OFF
                 else f"**{md_text(self.compare.value)}**")
        total = sum(1 for r in self.rows if r.method == self.method.value)
        if self.only is not None:
            scope, total = f"the chosen rows ({md_text(self.only[1])})", len(self.only[0])
        order = "worst first (no pose, then e_step from high to low)"
        self.summary.content = (f"{n} of {total} samples of {scope}, {order}"
                                + (f"; page {self.page + 1} of {n_pages}" if n_pages > 1 else "")
                                + ("" if n else "  \n*Nothing matches these filters.*"))

    # -- a row ----------------------------------------------------------------------------------
    def click_row(self, k: int) -> None:
        """Select row k of the filtered list and show its sample in this view's 3D area."""
        with self._lock:
            if not 0 <= k < len(self.shown):
                return
            row = self.shown[k]
            self._show_selected(row)
            self.page = k // PAGE_ROWS
            self._draw_page(self.notes.tags() if self.notes else {})
            self._update_walk_buttons()
        self.show_in_scene(row)

    def show_in_scene(self, row: Row):
        """Draw the row's sample here (on the scene's worker); None when there is no dataset."""
        dataset = self._dataset()
        if dataset is None:
            return None
        self.scene_status.content = f"Loading {md_code(row.sample_id)}..."
        return self.scene.show(row, dataset)

    def _scene_drawn(self, text: str) -> None:
        self.scene_status.content = text  # markdown made by RowScene, its file-borne text escaped there

    def _dataset(self):
        """The evaluation's dataset (report.json's), shared with the Dataset view when it is the same."""
        try:
            # The samples as the evaluation's methods saw them: read through its corruption, if any.
            return evaluation_samples(self.session, self.info)
        except Exception as e:  # DatasetError, CorruptionError and friends name the folder or the field
            self.scene_status.content = f"**Cannot open the evaluation's dataset**: {md_text(e, MAX_MESSAGE_CHARS)}"
            return None

    def _failure_index(self, direction: int) -> int | None:
        """The index in the filtered list of the next (+1) or previous (-1) failing row from the selection."""
        current = next((i for i, r in enumerate(self.shown) if r is self.selected), None)
        if current is None:
            candidates = range(len(self.shown)) if direction > 0 else range(len(self.shown) - 1, -1, -1)
        else:
            candidates = range(current + 1, len(self.shown)) if direction > 0 else range(current - 1, -1, -1)
        return next((i for i in candidates if not self.shown[i].passed), None)

    def step_failure(self, direction: int) -> None:
        """Select the next / previous failure of the filtered list (and show it here)."""
        with self._lock:
            k = self._failure_index(direction)
        if k is not None:
            self.click_row(k)

    def _update_walk_buttons(self) -> None:
        self.next_failure.disabled = self._failure_index(+1) is None
        self.prev_failure.disabled = self._failure_index(-1) is None

    # -- a given set of rows ------------------------------------------------------------------
    def filter_to(self, keys: Sequence[tuple[str, str]], label: str) -> None:
        """Show exactly the rows ``keys`` ((method, sample_id) pairs), worst first, saying ``label``
        (why these), with a button to go back to the filters; switch this tab to the Failures view."""
        with self._lock:
            self._set_only((frozenset((str(m), str(s)) for m, s in keys), label))
            self.page = 0
            self.refresh()
        if self.session.view.value != self.title:
            self.session.view.value = self.title

    def clear_filter_to(self) -> None:
        with self._lock:
            self._set_only(None)
            self.page = 0
            self.refresh()

    def _set_only(self, only) -> None:
        self.only = only
        self.only_info.visible = self.clear_only.visible = only is not None
        if only is not None:
            self.only_info.content = f"**Showing {len(only[0])} chosen rows**: {md_text(only[1])}  \n(the filters above are set aside)"

    def _show_selected(self, row: Row | None) -> None:
        self.selected = row
        self._conflict_pending = False
        enabled = row is not None
        self.quick_tags.visible = enabled  # viser's button groups cannot be disabled
        for control in (self.tags_text, self.note_text, self.save_button, self.reopen_button):
            control.disabled = not enabled
        if row is None:
            self.labels.details(None)
            self.details.content = NO_SELECTION
            self._syncing = True
            try:
                self.tags_text.value = self.note_text.value = ""
            finally:
                self._syncing = False
            return
        entry = self.notes.get(row.sample_id) if self.notes else triage.SampleNotes()
        self._set_fields(entry, tags=True, note=True)
        self.details.content = details_markdown(row, self.rows) + self.labels.details(row)

    def open_in_dataset_view(self, row: Row) -> None:
        """Switch this tab to the Dataset view on the row's sample, with the row's method shown."""
        from pvra_viz.viewer.failures.dataset_link import open_in_dataset_view

        open_in_dataset_view(self, row)

    def method_spec(self, name: str) -> str | None:
        """The --pred spec report.json gives for a method (what evaluate resolved), if any."""
        from pvra_viz.viewer.failures.dataset_link import method_spec

        return method_spec(self.info, name)

    # -- tags and notes -------------------------------------------------------------------------
    def toggle_tag(self, tag: str) -> None:
        with self._lock:
            row = self.selected
            if row is None or self.notes is None or self._refuse_write():
                return
            current = self.notes.get(row.sample_id)
            try:
                entry = (self.notes.remove_tag(row.sample_id, tag) if tag in current.tags
                         else self.notes.add_tag(row.sample_id, tag))
            except (OSError, ValueError) as e:
                self.session.notify("Cannot save the tag", str(e), error=True)
                return
            self._set_fields(entry, tags=True, note=False)  # a toggle is an edit of the tags: it wins
            self._refresh_method_choices()
            self._draw_page(self.notes.tags())

    def _refuse_write(self) -> bool:
        """True (and a notification naming the allowed folders) when triage.json would be written
        outside the folders the app may write into: an evaluation folder typed in a browser."""
        refusal = self.app.write_roots.refusal(self.folder_path, "Tags and notes of")
        if refusal is not None:
            self.session.notify("Cannot save", refusal, error=True)
        return refusal is not None

    def save_notes(self, tags_text: str, note: str) -> bool:
        """Save the selected sample's tags and note. If another tab or program changed them since
        they were shown here (while this tab's user edited them too), the first Save says so and
        shows theirs; a second Save replaces them."""
        with self._lock:
            row = self.selected
            if row is None or self.notes is None or self._refuse_write():
                return False
            try:
                tags = list(dict.fromkeys(triage.clean_tag(t) for t in tags_text.split(",") if t.strip()))
            except ValueError as e:
                self.session.notify("Cannot save", str(e), error=True)
                return False
            stored = self.notes.get(row.sample_id)
            theirs_note = stored.note != self._loaded.note and stored.note != note
            theirs_tags = stored.tags != self._loaded.tags and stored.tags != tags
            if (theirs_note or theirs_tags) and not self._conflict_pending:
                self._conflict_pending = True
                what = " and ".join(x for x, changed in (("note", theirs_note), ("tags", theirs_tags)) if changed)
                self.session.notify(f"{what.capitalize()} changed elsewhere",
                                    f"Another tab or program changed the {what} of {row.sample_id} to: note "
                                    f"{stored.note!r}, tags {', '.join(stored.tags) or '(none)'}. "
                                    "Save again to replace them with yours.", error=True)
                return False
            try:
                entry = self.notes.set(row.sample_id, tags=tags, note=note)
            except (OSError, ValueError) as e:
                self.session.notify("Cannot save", str(e), error=True)
                return False
            self._conflict_pending = False
            self._set_fields(entry, tags=True, note=True)
            self._refresh_method_choices()
            self._draw_page(self.notes.tags())
        self.session.notify("Saved", f"{row.sample_id}: tags and note saved to {self.notes.path}")
        return True

    # -- export ---------------------------------------------------------------------------------
    def export_csv(self) -> tuple[str, bytes]:
        """(file name, CSV bytes) of the filtered list, sample ids first, in the shown order."""
        with self._lock:
            name = re.sub(r"[^A-Za-z0-9._-]+", "_", f"failures_{self.method.value}") + ".csv"
            return name, triage.ids_csv(self.shown, self.notes.tags() if self.notes else {}).encode("utf-8")

    def export(self, client) -> None:
        if client is None or not self.shown:
            return
        name, data = self.export_csv()
        client.send_file_download(name, data, save_immediately=True)
