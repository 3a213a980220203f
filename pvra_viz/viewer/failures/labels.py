"""The Failures view's label check (issue 29.4): ``pvra-viz check-labels``' labels.csv beside an
evaluation's rows, so that a failure whose ground truth the depth contradicts is seen as a
suspect label before the network is blamed for it.

With a label check open, a row whose sample has a flagged pose says so in its button ("label?
1.8": the sample's worst suspicion, >= 1 flagged), the *Labels* filter keeps the flagged (or the
unflagged) samples, the selected row's details list its poses' checks, and *Correct the label in
Annotate* opens the sample's image in the Annotate view on its most suspect part. There a
correction is saved as ``scene_gt.annotated.json`` beside the dataset's own scene_gt.json, which
is never replaced (:mod:`pvra_viz.annotation.pose_store`). The check is found by itself when it
lies in the evaluation folder (``labels.csv`` or ``labels/labels.csv``, i.e. ``check-labels DATA
--out EVAL/labels``).
"""

from __future__ import annotations

from pathlib import Path

from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.triage import Row

ANY, FLAGGED, NOT_FLAGGED = "any", "flagged", "not flagged"
FOUND_AT = ("labels.csv", "labels/labels.csv")  # where a label check beside samples.csv is looked for
NO_CHECK = ("No label check open: `pvra-viz check-labels DATA --out EVAL/labels` writes one that opens "
            "with the evaluation, or type a check-labels folder.")


class LabelColumn:
    """The label check's controls and what it adds to the rows (``panel``: the FailuresPanel)."""

    def __init__(self, panel, gui) -> None:
        self.panel = panel
        self.by_sample: dict[str, list] = {}   # sample id -> its LabelChecks, worst first
        self.path: Path | None = None
        with gui.add_folder("Label check", expand_by_default=False):
            self.info = gui.add_markdown(NO_CHECK)
            self.path_text = gui.add_text("Label check folder", initial_value="",
                                          hint="the --out of pvra-viz check-labels, or its labels.csv")
            self.open_button = gui.add_button("Open label check")
            self.filter = gui.add_dropdown("Labels", [ANY, FLAGGED, NOT_FLAGGED], initial_value=ANY,
                                           hint="flagged: a pose of the sample that Snap moves or the depth contradicts")
            self.annotate_button = gui.add_button("Correct the label in Annotate", disabled=True,
                                                  hint="the selected sample's image in the Annotate view, on its most "
                                                       "suspect part; saved beside the dataset's scene_gt.json")
        self.open_button.on_click(lambda _e: self.open(self.path_text.value) and self.panel.refresh())
        self.annotate_button.on_click(lambda _e: self.panel.selected is not None and self.annotate(self.panel.selected))

    # -- opening ----------------------------------------------------------------------------------
    def find_beside(self, folder: Path) -> None:
        """Open the label check lying in an evaluation folder, if there is one; else close any."""
        found = next((folder / name for name in FOUND_AT if (folder / name).is_file()), None)
        if found is not None:
            self.open(str(found))
        else:
            self.by_sample, self.path = {}, None
            self.info.content = NO_CHECK

    def open(self, path: str) -> bool:
        """Read a check-labels folder's labels.csv (or the file itself); on failure say why, keep what was open."""
        from pvra_viz.annotation.check_labels import LabelsError, read_labels_csv

        p = Path(str(path).strip()).expanduser()
        csv_path = p / "labels.csv" if p.is_dir() else p
        try:
            if not str(path).strip():
                raise LabelsError("type a check-labels folder (its --out) or its labels.csv")
            if not csv_path.is_file():
                raise LabelsError(f"{csv_path}: no such file (expected the labels.csv of pvra-viz check-labels)")
            checks = read_labels_csv(csv_path)
        except LabelsError as e:
            self.panel.session.notify("Cannot open the label check", str(e), error=True)
            self.info.content = f"**Cannot open** {md_code(csv_path)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        by_sample: dict[str, list] = {}
        for c in sorted(checks, key=lambda c: -c.suspicion):
            by_sample.setdefault(c.sample_id, []).append(c)
        self.by_sample, self.path = by_sample, csv_path.resolve()
        self.path_text.value = str(self.path)
        rows = {r.sample_id for r in self.panel.rows}
        flagged = sum(1 for cs in by_sample.values() if cs[0].flagged)
        self.info.content = (f"**{len(checks)} poses** of {len(by_sample)} samples checked, {flagged} samples with a "
                             f"flagged pose; {len(rows & set(by_sample))} of the evaluation's {len(rows)} samples "
                             f"among them  \n{md_code(self.path)}")
        return True

    # -- what it adds to the rows ------------------------------------------------------------------
    def keep(self, rows: list[Row]) -> list[Row]:
        """The rows the *Labels* filter lets through (all while no check is open)."""
        if self.filter.value == ANY or not self.by_sample:
            return rows
        want = self.filter.value == FLAGGED
        return [r for r in rows if self.flagged(r.sample_id) == want]

    def flagged(self, sample_id: str) -> bool:
        checks = self.by_sample.get(sample_id)
        return bool(checks) and checks[0].flagged

    def suffix(self, row: Row) -> str:
        """What a row's button says of its sample's labels ("" when none is flagged)."""
        checks = self.by_sample.get(row.sample_id)
        return f" | label? {checks[0].suspicion:.1f}" if checks and checks[0].flagged else ""

    def details(self, row: Row | None) -> str:
        """The selected sample's label checks, as markdown (one line per pose, worst first)."""
        self.annotate_button.disabled = row is None or row.sample_id not in self.by_sample
        checks = self.by_sample.get(row.sample_id) if row is not None else None
        if not checks:
            return "" if not self.by_sample or row is None else "\n\n*Not in the label check.*"
        lines = ["", "", "**Label check** (Snap from the label, the depth before and after)", "",
                 "| part | role | suspicion | move (mm, d) | depth agrees before / after |", "|---|---|---|---|---|"]
        for c in checks:
            move = "-" if c.move_mm is None else f"{c.move_mm:.1f}, {c.move_d:.3f}"
            agree = " / ".join("-" if a is None else f"{a:.0%}" for a in (c.agreement_before, c.agreement_after))
            lines.append(f"| {md_text(c.part)} | {md_text(c.role)} | {c.suspicion:.2f}{' **flagged**' if c.flagged else ''}"
                         f" | {move} | {agree} |")
        return "\n".join(lines)

    # -- to the Annotate view ----------------------------------------------------------------------
    def annotate(self, row: Row) -> bool:
        """Open the row's image in the Annotate view on its most suspect part."""
        from pvra_viz.viewer.evaluation_folder import evaluation_dataset

        session = self.panel.session
        annotate = session.panels.get("Annotate")
        checks = self.by_sample.get(row.sample_id)
        dataset = evaluation_dataset(self.panel.info)
        if annotate is None or not checks:
            return False
        if not dataset or dataset == "demo":
            session.notify("Cannot correct the label", "the evaluation's dataset is not a BOP folder on disk "
                           "(the Annotate view edits BOP scenes)", error=True)
            return False
        if not annotate.open_sample(dataset, row.sample_id, checks[0].part):
            return False
        if session.view.value != annotate.title:
            session.view.value = annotate.title
        return True
