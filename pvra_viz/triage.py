"""Failure triage: the per-sample table of an evaluation, filtered and ranked worst first, the
samples where one method passes and another fails, and the tags and notes a person writes about
samples. Plain Python (no viewer import), so the Failures view, tests and benchmarks share it.

Rows come from ``samples.csv`` written by ``pvra-viz evaluate`` (issue 8): one row per sample and
method. A sample where the method gave no pose has no ``e_step``; it ranks as the worst (a
missing pose is a miss at every threshold), its failure reason shown instead of a number.

Tags and notes are about a sample, whichever method looked at it ("bad label" is a fact of the
sample; "symmetry flip" tells what a method did there, and the note can say which). They live in
``triage.json`` beside the evaluation output, written atomically under a file lock
(``triage.json.lock``), merged with what another tab or process wrote (never overwriting another
sample's edit).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import threading
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

TRIAGE_FILE = "triage.json"
TRIAGE_VERSION = 1
SUGGESTED_TAGS = ("occluded", "symmetry flip", "bad label", "truncated", "wrong base", "clutter")
OUTCOMES = ("all", "pass", "fail", "no pose")
MAX_TAG_CHARS = 40
MAX_NOTE_CHARS = 4000


class TriageError(ValueError):
    """A samples.csv or triage.json that cannot be read; the message names the file and line."""


@dataclass
class Row:
    """One sample scored for one method (a line of samples.csv)."""

    method: str
    sample_id: str
    step: int
    target: str
    base: str
    e_step: float | None          # None: no pose (see ``failure``)
    passed: bool                  # e_step < the pass threshold (0.15 d); False without a pose
    e_target: float | None = None
    e_assembly: float | None = None
    mssd_target_mm: float | None = None
    mssd_assembly_mm: float | None = None
    iou_target: float | None = None
    iou_base: float | None = None
    time_s: float | None = None
    failure: str = ""             # empty when the method gave a pose
    # The pose errors along the target's insertion axis (pvra_viz.metrics.decompose; None: no pose,
    # or a twist about a continuous symmetry), the what-if e_steps and the role confusion counts:
    # samples.csv's columns of the same names (EXTRA_COLUMNS).
    target_depth_mm: float | None = None
    target_lateral_mm: float | None = None
    target_tilt_deg: float | None = None
    target_twist_deg: float | None = None
    assembly_depth_mm: float | None = None
    assembly_lateral_mm: float | None = None
    assembly_tilt_deg: float | None = None
    assembly_twist_deg: float | None = None
    e_step_without_target_translation: float | None = None
    e_step_without_target_tilt: float | None = None
    e_step_without_target_twist: float | None = None
    e_step_without_assembly_translation: float | None = None
    e_step_without_assembly_tilt: float | None = None
    e_step_without_assembly_twist: float | None = None
    e_step_without_both_translation: float | None = None
    e_step_without_both_tilt: float | None = None
    e_step_without_both_twist: float | None = None
    roles_target_as_target: float | None = None
    roles_target_as_base: float | None = None
    roles_target_as_background: float | None = None
    roles_base_as_target: float | None = None
    roles_base_as_base: float | None = None
    roles_base_as_background: float | None = None
    roles_background_as_target: float | None = None
    roles_background_as_base: float | None = None
    roles_background_as_background: float | None = None

    @property
    def rank_key(self) -> float:
        """Larger = worse: a missing pose is worse than any error."""
        return math.inf if self.e_step is None else self.e_step

    @property
    def outcome(self) -> str:
        return "no pose" if self.e_step is None else "pass" if self.passed else "fail"


# samples.csv columns, by what they mean; the first name is the one ``pvra-viz evaluate`` writes,
# the others are accepted so that a hand-made or older table still reads.
_COLUMNS = {
    "method": ("method",),
    "sample_id": ("sample_id", "id", "sample"),
    "step": ("step",),
    "target": ("target",),
    "base": ("base",),
    "e_step": ("e_step",),
    "passed": ("pass", "passed", "pass_0.15", "pass@0.15"),
    "e_target": ("e_target",),
    "e_assembly": ("e_assembly",),
    "mssd_target_mm": ("mssd_target_mm", "target_mssd_mm"),
    "mssd_assembly_mm": ("mssd_assembly_mm", "assembly_mssd_mm"),
    "iou_target": ("iou_target", "IoU_target"),
    "iou_base": ("iou_base", "IoU_base"),
    "time_s": ("time_s", "time"),
    "failure": ("failure", "failure_reason", "reason"),
}
_REQUIRED = ("method", "sample_id", "step", "e_step")
# Numeric columns read as they are named (metrics.errors' decomposition, what-if and role counts).
EXTRA_COLUMNS = ("target_depth_mm", "target_lateral_mm", "target_tilt_deg", "target_twist_deg", "assembly_depth_mm",
                 "assembly_lateral_mm", "assembly_tilt_deg", "assembly_twist_deg",
                 *(f"e_step_without_{s}_{c}" for s in ("target", "assembly", "both") for c in ("translation", "tilt", "twist")),
                 *(f"roles_{t}_as_{p}" for t in ("target", "base", "background") for p in ("target", "base", "background")))
_TRUE = {"1", "true", "yes", "pass", "True"}


def _float(text: str, where, column: str) -> float | None:
    """A number cell; '' (and none / null) = missing. ``where()`` names the line, built only on error.
    NaN or inf is refused with the line: evaluate writes an empty cell for a missing figure, so a
    non-finite one is a hand edit that would otherwise skew every figure of its column."""
    if not text or text in ("none", "None", "null"):
        return None
    try:
        value = float(text)
    except ValueError:
        if text.strip() == "":
            return None
        raise TriageError(f"{where()}: column {column!r} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise TriageError(f"{where()}: column {column!r} is {text!r}; leave the cell empty where there is no figure "
                          "(a sample without a pose)")
    return value


def read_samples_csv(path: str | Path) -> list[Row]:
    """Every row of an evaluation's samples.csv. Raises TriageError naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise TriageError(f"{path}: cannot read the evaluation table ({e})") from None
    reader = csv.reader(io.StringIO(text))
    try:
        return _rows_of(path, reader)
    except csv.Error as e:  # a cell over the csv module's limit (128 KiB), a stray NUL
        raise TriageError(f"{path}: line {reader.line_num}: not a readable table ({e})") from None


def _rows_of(path: Path, reader) -> list[Row]:
    from pvra_viz.metrics.accuracy import HEADLINE_THRESHOLD

    header = next(reader, [])
    column: dict[str, int] = {}
    for key, names in _COLUMNS.items():
        found = next((n for n in names if n in header), None)
        if found is not None:
            column[key] = header.index(found)
    missing = [k for k in _REQUIRED if k not in column]
    if missing:
        raise TriageError(f"{path}: line 1: no column {', '.join(repr(_COLUMNS[k][0]) for k in missing)} "
                          f"(the header is {', '.join(header) or 'empty'}); expected pvra-viz evaluate's samples.csv")
    # Column positions (-1: the table has no such column; the cell reads as empty).
    at = {key: column.get(key, -1) for key in _COLUMNS}
    extra_at = {c: header.index(c) for c in EXTRA_COLUMNS if c in header}
    rows = []
    for line_no, rec in enumerate(reader, start=2):
        if not rec:
            continue
        rec.append("")  # index -1 (a missing column) reads this empty cell
        where = lambda: f"{path}: line {line_no}"  # noqa: E731
        cell = lambda key: rec[at[key]] if at[key] < len(rec) else ""  # noqa: E731
        try:
            step = int(cell("step"))
        except ValueError:
            raise TriageError(f"{where()}: column 'step' must be an integer, got {cell('step')!r}") from None
        sample_id = cell("sample_id").strip()
        if not sample_id:
            raise TriageError(f"{where()}: empty sample id")
        e_step = _float(cell("e_step"), where, "e_step")
        passed_text = cell("passed").strip()
        passed = (passed_text in _TRUE) if passed_text else (e_step is not None and e_step < HEADLINE_THRESHOLD)
        rows.append(Row(
            method=cell("method").strip(), sample_id=sample_id, step=step, target=cell("target").strip(),
            base=cell("base").strip(), e_step=e_step, passed=bool(passed and e_step is not None),
            e_target=_float(cell("e_target"), where, "e_target"),
            e_assembly=_float(cell("e_assembly"), where, "e_assembly"),
            mssd_target_mm=_float(cell("mssd_target_mm"), where, "mssd_target_mm"),
            mssd_assembly_mm=_float(cell("mssd_assembly_mm"), where, "mssd_assembly_mm"),
            iou_target=_float(cell("iou_target"), where, "iou_target"),
            iou_base=_float(cell("iou_base"), where, "iou_base"),
            time_s=_float(cell("time_s"), where, "time_s"), failure=cell("failure").strip(),
            **{c: _float(rec[i] if i < len(rec) else "", where, c) for c, i in extra_at.items()}))
    return rows


def methods_of(rows: Iterable[Row]) -> list[str]:
    """Method names in the order they first appear."""
    return list(dict.fromkeys(r.method for r in rows))


@dataclass
class Filter:
    """What the Failures view shows; every field's default lets everything through."""

    method: str | None = None
    steps: frozenset[int] | None = None     # None = every step
    outcome: str = "all"                    # one of OUTCOMES
    failure: str | None = None              # a failure reason, exactly; None = any
    target: str | None = None               # a target part; None = any
    e_min: float | None = None              # e_step range, inclusive; rows without a pose pass a
    e_max: float | None = None              # range only when it is open above (e_max None)
    tag: str | None = None                  # only samples carrying this tag

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome {self.outcome!r}: choose from {', '.join(OUTCOMES)}")


def filter_rows(rows: Sequence[Row], f: Filter, tags: dict[str, Sequence[str]] | None = None) -> list[Row]:
    """The rows ``f`` lets through, ranked worst first (no pose, then e_step descending; ties by id)."""
    out = []
    for r in rows:
        if f.method is not None and r.method != f.method:
            continue
        if f.steps is not None and r.step not in f.steps:
            continue
        if f.outcome != "all" and r.outcome != f.outcome:
            continue
        if f.failure is not None and r.failure != f.failure:
            continue
        if f.target is not None and r.target != f.target:
            continue
        if f.e_min is not None or f.e_max is not None:
            e = r.rank_key
            if (f.e_min is not None and e < f.e_min) or (f.e_max is not None and e > f.e_max):
                continue
        if f.tag is not None and (tags is None or f.tag not in tags.get(r.sample_id, ())):
            continue
        out.append(r)
    return rank(out)


def in_column_range(rows: Sequence[Row], column: str, lo: float | None, hi: float | None) -> list[Row]:
    """The rows whose numeric ``column`` (a samples.csv name, e.g. target_twist_deg) lies in
    [lo, hi] (None = open), in their order; an empty cell (no pose, not observable) is outside
    any range that is set."""
    if lo is None and hi is None:
        return list(rows)
    out = []
    for r in rows:
        v = getattr(r, column, None)
        if v is None or (lo is not None and v < lo) or (hi is not None and v > hi):
            continue
        out.append(r)
    return out


def rank(rows: Iterable[Row]) -> list[Row]:
    """Worst first: missing poses, then e_step from high to low; ties by sample id."""
    return sorted(rows, key=lambda r: (-r.rank_key, r.sample_id))


def failure_reasons(rows: Iterable[Row]) -> list[str]:
    """The distinct failure reasons, most frequent first."""
    counts: dict[str, int] = {}
    for r in rows:
        if r.failure:
            counts[r.failure] = counts.get(r.failure, 0) + 1
    return sorted(counts, key=lambda k: (-counts[k], k))


@dataclass
class Disagreement:
    sample_id: str
    step: int
    passes: Row     # the method that passes here
    fails: Row      # the one that fails (or gave no pose)


def disagreements(rows: Sequence[Row], method_a: str, method_b: str) -> tuple[list[Disagreement], list[Disagreement]]:
    """(samples where A passes and B fails, samples where B passes and A fails), each ranked by the
    failing method's error, worst first. Samples only one of them scored are left out."""
    by_a = {r.sample_id: r for r in rows if r.method == method_a}
    by_b = {r.sample_id: r for r in rows if r.method == method_b}
    a_only, b_only = [], []
    for sid, ra in by_a.items():
        rb = by_b.get(sid)
        if rb is None or ra.passed == rb.passed:
            continue
        if ra.passed:
            a_only.append(Disagreement(sid, ra.step, ra, rb))
        else:
            b_only.append(Disagreement(sid, ra.step, rb, ra))
    key = lambda d: (-d.fails.rank_key, d.sample_id)  # noqa: E731
    return sorted(a_only, key=key), sorted(b_only, key=key)


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")  # what a spreadsheet reads as a formula (OWASP CSV injection)


def spreadsheet_safe(cell: object) -> str:
    """A text cell that a spreadsheet shows as text: one starting like a formula (``=HYPERLINK(...)``)
    gets a leading ``'``, as OWASP's CSV-injection guidance says."""
    text = "" if cell is None else str(cell)
    return "'" + text if text.startswith(FORMULA_STARTS) else text


def ids_csv(rows: Sequence[Row], tags: dict[str, Sequence[str]] | None = None) -> str:
    """The rows as CSV, sample ids first (one per line, in the shown order), for retraining or sharing.
    Text cells from files (ids, methods, parts, failures, tags) are spreadsheet-safe."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["sample_id", "method", "step", "target", "e_step", "outcome", "failure", "tags"])
    safe = spreadsheet_safe
    for r in rows:
        w.writerow([safe(r.sample_id), safe(r.method), r.step, safe(r.target),
                    "" if r.e_step is None else f"{r.e_step:.6f}", r.outcome, safe(r.failure),
                    safe(";".join((tags or {}).get(r.sample_id, ())))])
    return buf.getvalue()


# -- tags and notes ---------------------------------------------------------------------------------

@dataclass
class SampleNotes:
    tags: list[str] = field(default_factory=list)
    note: str = ""


def clean_tag(tag: str) -> str:
    """A tag as stored: trimmed, single-spaced, lower case; ValueError if empty or too long."""
    t = " ".join(str(tag).split()).lower()
    if not t:
        raise ValueError("a tag cannot be empty")
    if len(t) > MAX_TAG_CHARS or any(c in t for c in ";,\n"):
        raise ValueError(f"tag {tag!r}: at most {MAX_TAG_CHARS} characters, no ';' or ','")
    return t


class TriageNotes:
    """Tags and notes of the samples of one evaluation folder (``<dir>/triage.json``).

    One object per folder per process (:func:`notes_for`): every tab edits the same one. Each
    edit re-reads the file if something else wrote it since, changes only that sample, and
    writes atomically, so edits of other samples (another process, a hand edit) are kept.
    """

    def __init__(self, folder: str | Path) -> None:
        self.path = Path(folder) / TRIAGE_FILE
        self._lock = threading.RLock()
        self._stamp: tuple | None = None
        self._notes: dict[str, SampleNotes] = {}
        self.listeners: list = []  # called with the sample id after each saved edit (every tab redraws)
        self.error: str | None = None  # why the file could not be read last time (its notes as last read are kept)
        self._refresh()

    def _file_stamp(self) -> tuple | None:
        try:
            st = self.path.stat()
            # The inode too: every atomic write makes a new one, so two writes within one clock
            # tick with the same size still look different.
            return (st.st_ino, st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            return None

    def load(self) -> None:
        """Read the file (a missing file is no notes). Raises TriageError for a malformed one."""
        with self._lock:
            stamp = self._file_stamp()
            if stamp is None:
                self._notes, self._stamp = {}, None
                return
            try:
                data = json.loads(self.path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                raise TriageError(f"{self.path}: cannot read the tags and notes ({e})") from None
            samples = data.get("samples") if isinstance(data, dict) else None
            if not isinstance(samples, dict):
                raise TriageError(f"{self.path}: expected {{\"version\": {TRIAGE_VERSION}, \"samples\": {{id: {{tags, note}}}}}}")
            notes = {}
            for sid, entry in samples.items():
                if not isinstance(entry, dict):
                    raise TriageError(f"{self.path}: sample {sid!r}: expected an object with 'tags' and 'note'")
                tags = entry.get("tags", [])
                if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
                    raise TriageError(f"{self.path}: sample {sid!r}: 'tags' must be a list of strings")
                notes[str(sid)] = SampleNotes(list(tags), str(entry.get("note", "")))
            self._notes, self._stamp = notes, stamp

    def _refresh(self) -> None:
        """Read the file again if it changed. A file that cannot be read (a hand edit with a stray
        comma) keeps the notes as last read, and says why in :attr:`error`: every view that shows
        tags goes on working, and an edit is refused (:meth:`_edit` reads strictly) rather than
        writing over the user's file."""
        stamp = self._file_stamp()
        if stamp == self._stamp:
            return
        try:
            self.load()
            self.error = None
        except TriageError as e:
            self._stamp, self.error = stamp, str(e)

    def get(self, sample_id: str) -> SampleNotes:
        with self._lock:
            self._refresh()
            n = self._notes.get(sample_id)
            return SampleNotes(list(n.tags), n.note) if n else SampleNotes()

    def tags(self) -> dict[str, list[str]]:
        """sample id -> its tags (a copy)."""
        with self._lock:
            self._refresh()
            return {sid: list(n.tags) for sid, n in self._notes.items() if n.tags}

    def all_tags(self) -> list[str]:
        """Every tag in use, then the suggested ones, without repeats."""
        used = sorted({t for n in self.tags().values() for t in n})
        return list(dict.fromkeys([*used, *SUGGESTED_TAGS]))

    def set(self, sample_id: str, tags: Sequence[str] | None = None, note: str | None = None) -> SampleNotes:
        """Replace a sample's tags and/or note and save. Returns what is stored."""
        if note is not None and len(note) > MAX_NOTE_CHARS:
            raise ValueError(f"a note is at most {MAX_NOTE_CHARS} characters (this one has {len(note)})")
        clean = None if tags is None else list(dict.fromkeys(clean_tag(t) for t in tags))
        return self._edit(sample_id, lambda current: SampleNotes(current.tags if clean is None else clean,
                                                                 current.note if note is None else note))

    def add_tag(self, sample_id: str, tag: str) -> SampleNotes:
        t = clean_tag(tag)
        return self._edit(sample_id, lambda current: SampleNotes(list(dict.fromkeys([*current.tags, t])), current.note))

    def remove_tag(self, sample_id: str, tag: str) -> SampleNotes:
        t = clean_tag(tag)
        return self._edit(sample_id, lambda current: SampleNotes([x for x in current.tags if x != t], current.note))

    def _edit(self, sample_id: str, change) -> SampleNotes:
        """Read the file, apply ``change`` (stored SampleNotes -> new) to one sample, write it back,
        all under the file's lock: another process editing another sample at the same moment
        waits for this write and then merges with it, so neither edit is lost. The file is re-read
        every time (a modification-time stamp can miss a write made within the same clock tick)."""
        from pvra_viz.io import atomic_write_text, file_lock

        with self._lock, file_lock(self.path):
            try:
                self.load()
            except TriageError as e:
                self.error = str(e)
                raise TriageError(f"{e}; nothing was saved: mend the file (or move it aside) and save again") from None
            self.error = None
            entry = change(self._notes.get(sample_id, SampleNotes()))
            if entry.tags or entry.note:
                self._notes[sample_id] = entry
            else:
                self._notes.pop(sample_id, None)
            data = {"version": TRIAGE_VERSION,
                    "samples": {sid: {"tags": n.tags, "note": n.note} for sid, n in sorted(self._notes.items())}}
            atomic_write_text(self.path, json.dumps(data, indent=1) + "\n")
            self._stamp = self._file_stamp()
            saved = SampleNotes(list(entry.tags), entry.note)
        # Outside the locks: a listener (a tab redrawing) may take its own lock.
        for listener in list(self.listeners):
            try:
                listener(sample_id)
            except Exception:  # one closed tab must not stop the others hearing
                pass
        return saved


_NOTES: "weakref.WeakKeyDictionary[object, dict[str, TriageNotes]]" = weakref.WeakKeyDictionary()
_NOTES_LOCK = threading.Lock()


def notes_for(folder: str | Path, owner: object) -> TriageNotes:
    """The TriageNotes of an evaluation folder shared by everything of ``owner`` (the running app:
    every tab edits the same object; a new app reads the file afresh)."""
    key = os.path.realpath(folder)
    with _NOTES_LOCK:
        per_owner = _NOTES.setdefault(owner, {})
        notes = per_owner.get(key)
        if notes is None:
            notes = per_owner[key] = TriageNotes(key)
        return notes
