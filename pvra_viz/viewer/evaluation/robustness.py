"""The Evaluation view's robustness section: a ``pvra-viz robustness`` folder opened in the app.

A table of methods x corruptions at a chosen severity (Step Acc@0.15d with failures as misses,
its interval and the drop from clean; the cell's mark says how far it fell), the curves, and from
any (method, corruption, severity) cell the Failures view on that cell's evaluation: first the
samples that pass clean and fail corrupted, or all of the method's samples there.
"""

from __future__ import annotations

import threading
from pathlib import Path

from pvra_viz import triage
from pvra_viz.analysis import Cell
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_document, md_text

NONE = "-"
BROKEN, EVERY = "broken by the corruption", "every sample"


def drop_mark(drop: float | None) -> str:
    """The colour of a cell, as a mark in front of its text (markdown has no cell colours)."""
    if drop is None:
        return ""
    return "🟢" if drop > -0.05 else "🟡" if drop > -0.15 else "🟠" if drop > -0.30 else "🔴"


def table_markdown(result, severity: int) -> str:
    """Methods x corruptions at ``severity``: accuracy [interval] (drop), marked by the drop."""
    head = "| corruption | " + " | ".join(md_text(m) for m in result.methods) + " |"
    lines = [head, "|---|" + "---|" * len(result.methods)]
    lines.append("| clean | " + " | ".join(_cell_text(result.cell(m, None), None) for m in result.methods) + " |")
    for name in result.corruptions:
        cells = [_cell_text(result.cell(m, name, severity), result.drop(m, name, severity)) for m in result.methods]
        lines.append(f"| {md_text(name)} | " + " | ".join(cells) + " |")
    lines.append("| **mCA** (all severities) | " + " | ".join(
        "-" if result.mean_corruption_accuracy(m) is None else f"{result.mean_corruption_accuracy(m):.3f}"
        for m in result.methods) + " |")
    lines.append(f"| **mCE** (ref. {md_text(result.reference)}) | " + " | ".join(
        "-" if result.mce(m) is None else f"{result.mce(m):.2f}" for m in result.methods) + " |")
    return "\n".join(lines)


def _cell_text(cell, drop) -> str:
    if cell is None or cell.acc is None:
        return "-"
    ci = f" [{cell.acc_ci[0]:.2f}, {cell.acc_ci[1]:.2f}]" if cell.acc_ci else ""
    return f"{drop_mark(drop)} {cell.acc:.3f}{ci}" + ("" if drop is None else f" ({drop:+.3f})")


def broken_keys(clean_rows: list, cell_rows: list, method: str) -> tuple[tuple[str, str], ...]:
    """(method, sample id) of the samples ``method`` passes clean and fails in the cell."""
    passed = {r.sample_id for r in clean_rows if r.method == method and r.passed}
    return tuple((method, r.sample_id) for r in cell_rows if r.method == method and not r.passed and r.sample_id in passed)


class RobustnessSection:
    """Built into the Evaluation view; hidden until a robustness folder is loaded."""

    def __init__(self, session) -> None:
        self.session = session
        self._lock = threading.RLock()
        self.result = None
        self.folder_path: Path | None = None
        self.choices: dict[str, tuple[Path, Cell]] = {}
        self.on_selected = None  # (folder, Cell) -> None: the Evaluation view's 3D area shows a chosen cell
        gui = session.client.gui
        self.folder = gui.add_folder("Robustness", visible=False)
        with self.folder:
            self.intro = gui.add_markdown("")
            self.severity = gui.add_slider("Table severity", min=1, max=5, step=1, initial_value=3)
            self.table = gui.add_markdown("")
            self.curves = gui.add_image(_blank(), label="Accuracy against severity", format="png")
            self.cell = gui.add_dropdown("Robustness cell", [NONE], initial_value=NONE,
                                         hint="a method on one corruption and severity: its samples in the Failures view")
            self.open_button = gui.add_button("Open cell in Failures", disabled=True)
        self.severity.on_update(lambda _e: self._draw())
        self.cell.on_update(lambda _e: self._selected())
        self.open_button.on_click(lambda _e: self.open_cell(self.cell.value))

    def show(self, folder: Path) -> bool:
        """Show a robustness folder (robustness.json and its cells); False and a message if it is not one."""
        from pvra_viz.metrics.robustness import load_robustness

        try:
            result = load_robustness(folder)
        except ValueError as e:
            self.session.notify("Cannot load robustness", str(e), error=True)
            return False
        with self._lock:
            self.result, self.folder_path = result, Path(folder).resolve()
            sev = [s for s in result.severities] or [3]
            self.severity.min, self.severity.max = min(sev), max(max(sev), min(sev) + 1)
            self.severity.value = max(sev) if self.severity.value not in sev else self.severity.value
            self.intro.content = (f"{md_code(self.folder_path)}: {len(result.cells)} cells of "
                                  f"{md_text(', '.join(result.methods))} on {md_code(result.dataset)}"
                                  + (" (stopped early: run the command again to finish)" if result.stopped else "")
                                  + ". Step Acc\u2060@0.15d, failures as misses, Wilson's 95 % interval; the mark: "
                                  "🟢 within 0.05 of clean, 🟡 0.15, 🟠 0.30, 🔴 further.")
            png = self.folder_path / "robustness_curves.png"
            if png.is_file():
                import cv2

                img = cv2.imread(str(png), cv2.IMREAD_COLOR)
                if img is not None:
                    self.curves.image = img[..., ::-1]
            self.folder.visible = True
            self._draw()
        return True

    def _draw(self) -> None:
        with self._lock:
            result = self.result
            if result is None:
                return
            severity = int(self.severity.value)
            self.table.content = md_document(f"**Severity {severity}**\n\n" + table_markdown(result, severity))
            self.choices = {}
            for name in result.corruptions:
                for s in result.severities:
                    for m in result.methods:
                        if result.cell(m, name, s) is None:
                            continue
                        label = f"{m}: {name}-{s}"
                        self.choices[f"{label}: {BROKEN}"] = (m, f"{name}-{s}", BROKEN)
                        self.choices[f"{label}: {EVERY}"] = (m, f"{name}-{s}", EVERY)
            self.cell.options = [NONE, *self.choices]
            self.cell.value = NONE

    def _selected(self) -> None:
        self.open_button.disabled = self.cell.value == NONE
        chosen = self.resolve(self.cell.value) if self.cell.value != NONE else None
        if chosen is not None and self.on_selected is not None:
            self.on_selected(*chosen)

    def resolve(self, choice: str) -> tuple[Path, Cell] | None:
        """(the cell's evaluation folder, the rows chosen) of a *Robustness cell* option; None and
        a message when it is not one or its samples.csv cannot be read."""
        with self._lock:
            chosen = self.choices.get(choice)
            base = self.folder_path
        if chosen is None or base is None:
            return None
        method, cell_name, which = chosen
        folder = base / cell_name
        try:
            rows = triage.read_samples_csv(folder / "samples.csv")
            keys = (broken_keys(triage.read_samples_csv(base / "clean" / "samples.csv"), rows, method) if which == BROKEN
                    else tuple((r.method, r.sample_id) for r in rows if r.method == method))
        except triage.TriageError as e:
            self.session.notify("Cannot open the cell", str(e), error=True)
            self.intro.content += f"  \n**Cannot open** {md_code(folder)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return None
        label = (f"{method} on {cell_name}: the {len(keys)} samples that pass clean and fail here" if which == BROKEN
                 else f"{method} on {cell_name}: its {len(keys)} samples")
        return folder, Cell(label, keys)

    def open_cell(self, choice: str) -> bool:
        """The Failures view on the chosen cell's evaluation, its rows as chosen; this tab goes there."""
        chosen = self.resolve(choice)
        if chosen is None:
            return False
        evaluation = self.session.panels.get("Evaluation")
        return evaluation.analysis.open_in_failures(*chosen)


def _blank():
    import numpy as np

    return np.full((8, 8, 3), 255, np.uint8)
