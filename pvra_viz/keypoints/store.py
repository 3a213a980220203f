"""KeypointStore: the server's one truth about keypoints, shared by every browser tab.

One :class:`KeypointAnnotation` per (kit name, part name). Every edit runs under one lock (so
edits from several tabs are serialised and none is lost), is autosaved as a draft next to the
export (``<root>/<kit>/<part>/keypoints.draft.json``, atomically, with the undo and redo
history), and then every listener hears about it, outside the lock. The draft is read back
the first time a part is opened after a restart, so unsaved edits and the history survive a
browser reload and a server restart. Without a draft, the exported files are read; without
those, K = 8 FPS keypoints are sampled with the default settings. A draft that cannot be read
is moved aside (``keypoints.draft.unreadable-<time>.json``, kept) and the part opens without it.

Two app instances on one annotations folder: every draft records its ``generation`` (how many
times it was written). A write takes an exclusive fcntl lock on the draft (:func:`file_lock`),
checks that the draft on disk is still the generation this store last read or wrote, and only
then applies the edit and writes generation + 1. A draft written by another process in between
makes the edit fail with :class:`StaleDraftError`: this store adopts what the other wrote (the
tabs show it) and the edit is not applied, instead of silently overwriting the other's work.

Kits may change under the store (the GUI can open another kit): annotations are keyed by the
kit's name, and a reloaded Part simply replaces the old one.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, TypeVar

from pvra_viz.io import UnsafePathError, atomic_write_text, file_lock
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import (KeypointAnnotation, KeypointEditError, draft_generation,
                                           initial_annotation)
from pvra_viz.keypoints.fps import DEFAULT_K, FPSSettings
from pvra_viz.kits.spec import Kit, KitError

T = TypeVar("T")


class UnsavedEditsError(RuntimeError):
    """Loading files would replace edits that were never exported; ask, then retry with replace_unsaved."""

    def __init__(self, parts: list[str]) -> None:
        self.parts = parts
        super().__init__(f"unsaved edits of {', '.join(parts)} would be replaced (they were never exported)")


class StaleDraftError(KeypointEditError):
    """Another process wrote the part's draft since this store read it: the edit was not applied,
    and the store now holds what the other process wrote."""


MAX_DRAFT_BYTES = 256 * 1024 * 1024  # 1000 undo steps of K = 256 keypoints are about 60 MB


@dataclass(frozen=True)
class Change:
    """What listeners hear after an edit (they read the current state from the store)."""

    kit_name: str
    part_name: str
    revision: int
    label: str
    client_id: int | None  # the tab that made the edit, None for the server or a test


Listener = Callable[[Change], None]


class KeypointStore:
    def __init__(self, root: str | Path, *, k: int = DEFAULT_K, settings: FPSSettings | None = None) -> None:
        self.root = Path(root)
        self.k = int(k)
        self.settings = settings or FPSSettings()
        self.lock = threading.RLock()
        self._annotations: dict[tuple[str, str], KeypointAnnotation] = {}
        self._notes: dict[tuple[str, str], list[str]] = {}
        self._export_notes: dict[tuple[str, str], list[str]] = {}  # files the last export left, and why
        self._conflicts: dict[tuple[str, str], str] = {}  # the last edit refused as stale (shown until the next edit)
        self._generation: dict[tuple[str, str], int | None] = {}  # the draft generation the annotation is based on
        self._draft_stat: dict[tuple[str, str], tuple | None] = {}  # os.stat of that draft (a cheap "unchanged")
        self._listeners: list[Listener] = []

    # -- paths ------------------------------------------------------------------------------

    def folder(self, kit_name: str, part_name: str) -> Path:
        """Where the part's files go; raises UnsafePathError for a name that would leave root."""
        return files.annotation_dir(self.root, kit_name, part_name)

    def draft_path(self, kit_name: str, part_name: str) -> Path:
        return self.folder(kit_name, part_name) / files.DRAFT_NAME

    # -- listeners --------------------------------------------------------------------------

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(change)`` after every edit; returns the function that unsubscribes."""
        with self.lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self.lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def _notify(self, change: Change) -> None:
        with self.lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(change)
            except Exception as e:  # one broken view must not stop the others
                print(f"[pvra-viz] keypoint listener failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)

    # -- access -----------------------------------------------------------------------------

    def _part(self, kit: Kit, part_name: str):
        if part_name not in kit.parts:
            raise KitError(f"kit '{kit.name}' has no part '{part_name}' (parts: {', '.join(kit.parts)})")
        return kit.parts[part_name]

    def get(self, kit: Kit, part_name: str) -> KeypointAnnotation:
        """The part's annotation, loaded (draft, then export, then FPS) the first time it is asked for."""
        part = self._part(kit, part_name)
        key = (kit.name, part_name)
        with self.lock:
            ann = self._annotations.get(key)
            if ann is None:
                ann = self._load(kit, part_name)
                self._annotations[key] = ann
            else:
                ann.rebind(part)
            return ann

    def notes(self, kit_name: str, part_name: str) -> list[str]:
        """Warnings met while loading the part (a changed mesh, an unreadable draft, ...)."""
        with self.lock:
            key = (kit_name, part_name)
            conflict = self._conflicts.get(key)
            return self._notes.get(key, []) + self._export_notes.get(key, []) + ([conflict] if conflict else [])

    def _load(self, kit: Kit, part_name: str) -> KeypointAnnotation:
        part = kit.parts[part_name]
        notes: list[str] = []
        self._notes[(kit.name, part_name)] = notes
        try:
            folder = self.folder(kit.name, part_name)
        except UnsafePathError as e:
            notes.append(f"keypoints of this part cannot be saved: {e}")
            return initial_annotation(kit.name, part, self.k, self.settings)
        key = (kit.name, part_name)
        draft = folder / files.DRAFT_NAME
        self._generation[key], self._draft_stat[key] = None, None
        if draft.is_file():
            with self._file_lock_or_note(key, draft):
                read = self._read_draft(kit, part_name, draft)
            if read is not None:
                ann, generation, st = read
                self._generation[key], self._draft_stat[key] = generation, st
                if ann.mesh_changed:
                    notes.append(f"the mesh of '{part_name}' changed since these keypoints were made: check them")
                return ann
        if folder.is_dir() and any(folder.glob("farthest*.txt")) or (folder / files.JSON_NAME).is_file():
            try:
                imported = files.read_export(folder, part)
            except files.KeypointFileError as e:
                notes.append(f"the exported keypoints could not be read: {e}")
            else:
                notes.extend(imported.warnings)
                ann = KeypointAnnotation(kit.name, part, imported.state,
                                         made_on_sha256=imported.mesh_sha256 or part.mesh_sha256)
                ann.saved = ann.state
                return ann
        return initial_annotation(kit.name, part, self.k, self.settings)

    # -- drafts shared with other processes --------------------------------------------------

    def _read_draft(self, kit: Kit, part_name: str, draft: Path) -> tuple[KeypointAnnotation, int, tuple] | None:
        """(annotation, generation, stat) of a draft; None after moving an unreadable one aside
        (with a note that names the file, the field and where it was kept). Call with the file lock."""
        try:
            with open(draft, "rb") as f:
                st = _stat_key(os.fstat(f.fileno()))
                if st[2] > MAX_DRAFT_BYTES:
                    raise ValueError(f"{st[2]} bytes is larger than a draft can be ({MAX_DRAFT_BYTES // 2**20} MiB)")
                data = json.loads(f.read().decode("utf-8"))
            ann = KeypointAnnotation.from_draft(data, kit.name, kit.parts[part_name])
            return ann, draft_generation(data), st
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:  # JSONDecodeError, UnicodeDecodeError and KeypointCountError are ValueErrors
            aside = _aside_name(draft)
            try:
                draft.replace(aside)
                kept = f"moved aside to {aside.name} (kept, not deleted)"
            except OSError as move_error:
                kept = f"and could not be moved aside ({move_error})"
            msg = f"the autosaved draft {draft} could not be read ({e}); {kept}; the part opened without it"
            self._notes.setdefault((kit.name, part_name), []).append(msg)
            print(f"[pvra-viz] {msg}", file=sys.stderr, flush=True)
            return None

    @contextlib.contextmanager
    def _draft_guard(self, kit: Kit, part_names: list[str]) -> Iterator[list[str]]:
        """Hold the parts' draft file locks (sorted: two processes never wait on each other in a
        circle) and make sure each annotation is based on the draft now on disk; yields the parts
        another process changed (adopted from disk: the caller must refuse its edit). Call with self.lock."""
        stale: list[str] = []
        with contextlib.ExitStack() as locks:
            for name in sorted(set(part_names)):
                self.get(kit, name)
                try:
                    draft = self.draft_path(kit.name, name)
                except UnsafePathError:
                    continue  # never written (noted at load time)
                locks.enter_context(self._file_lock_or_note((kit.name, name), draft))
                if self._adopt_if_newer(kit, name, draft):
                    stale.append(name)
            yield stale

    @contextlib.contextmanager
    def _file_lock_or_note(self, key: tuple[str, str], draft: Path) -> Iterator[None]:
        """file_lock(draft); on a folder the app cannot write (read-only annotations), a note and
        no lock: edits then stay in memory (the autosave fails and says so), as they always did."""
        try:
            lock = file_lock(draft)
            lock.__enter__()
        except OSError as e:
            msg = f"autosave failed: cannot lock {draft}: {e}"
            notes = self._notes.setdefault(key, [])
            if msg not in notes:
                notes.append(msg)
            yield
            return
        try:
            yield
        finally:
            lock.__exit__(None, None, None)

    def _adopt_if_newer(self, kit: Kit, part_name: str, draft: Path) -> bool:
        """Replace the annotation by the draft on disk if another process wrote it since this
        store read or wrote it; True if so. Call with self.lock and the draft's file lock."""
        key = (kit.name, part_name)
        try:
            st = _stat_key(draft.stat())
        except FileNotFoundError:
            return False  # deleted by hand: the next write starts it again
        if st == self._draft_stat.get(key):
            return False
        read = self._read_draft(kit, part_name, draft)
        if read is None:
            self._draft_stat[key] = None
            return False  # unreadable, moved aside: the next write replaces it
        ann, generation, st = read
        if generation == self._generation.get(key):
            self._draft_stat[key] = st  # rewritten with the same content (copied back, touched)
            return False
        old = self._annotations.get(key)
        if old is not None:
            ann.revision = old.revision + 1
        ann.last_label = f"edits of another pvra-viz instance (draft generation {generation})"
        self._annotations[key] = ann
        self._generation[key], self._draft_stat[key] = generation, st
        return True

    def sync(self, kit: Kit, part_name: str) -> bool:
        """Adopt the part's draft if another process wrote it since (views call it before they
        draw); True (and listeners notified) if it changed."""
        self._part(kit, part_name)
        key = (kit.name, part_name)
        with self.lock:
            if key not in self._annotations:
                return False
            try:
                if _stat_key(self.draft_path(*key).stat()) == self._draft_stat.get(key):
                    return False  # the common case, without taking the file lock
            except (OSError, UnsafePathError):
                return False
            with self._draft_guard(kit, [part_name]) as stale:
                pass
            ann = self.get(kit, part_name)
            change = Change(kit.name, part_name, ann.revision, ann.last_label, None)
        if stale:
            self._notify(change)
        return bool(stale)

    def _stale_error(self, kit: Kit, part_name: str) -> StaleDraftError:
        ann = self._annotations[(kit.name, part_name)]
        draft = self.draft_path(kit.name, part_name)
        last = f"its last edit: '{ann.undo_stack[-1][0]}'" if ann.undo_stack else "no edit history"
        msg = (f"{draft}: another pvra-viz instance changed the keypoints of '{kit.name}/{part_name}' since this one "
               f"read them. Your edit was not applied, so as not to overwrite theirs; the view now shows what it "
               f"wrote ({ann.state.k} keypoints, {last}). Make your edit again if it is still needed.")
        self._conflicts[(kit.name, part_name)] = (f"reloaded {draft.name}: another pvra-viz instance edited this part; "
                                                  "your last edit was not applied")
        return StaleDraftError(msg)

    # -- edits ------------------------------------------------------------------------------

    def edit(self, kit: Kit, part_name: str, fn: Callable[[KeypointAnnotation], T], *,
             client_id: int | None = None) -> T:
        """Run ``fn(annotation)`` under the lock; if it changed anything, autosave and notify.

        Exceptions from ``fn`` (KeypointEditError, ManualOverwriteError) propagate; the state is
        then unchanged, since every edit builds its new state before committing it. If another
        process wrote the part's draft since this store read it, StaleDraftError: ``fn`` is not
        run, and the store (and, once notified, every tab) holds what the other process wrote.
        """
        self._part(kit, part_name)
        change = None
        error: StaleDraftError | None = None
        with self.lock:
            with self._draft_guard(kit, [part_name]) as stale:
                ann = self.get(kit, part_name)
                if stale:
                    error = self._stale_error(kit, part_name)
                    change = Change(kit.name, part_name, ann.revision, ann.last_label, None)
                else:
                    before = ann.revision
                    result = fn(ann)
                    if ann.revision != before:
                        self._save_draft(ann)
                        self._conflicts.pop((kit.name, part_name), None)
                        change = Change(kit.name, part_name, ann.revision, ann.last_label, client_id)
        if change is not None:
            self._notify(change)
        if error is not None:
            raise error
        return result

    def undo(self, kit: Kit, part_name: str, client_id: int | None = None) -> str | None:
        return self.edit(kit, part_name, lambda a: a.undo(), client_id=client_id)

    def redo(self, kit: Kit, part_name: str, client_id: int | None = None) -> str | None:
        return self.edit(kit, part_name, lambda a: a.redo(), client_id=client_id)

    def _save_draft(self, ann: KeypointAnnotation) -> None:
        """Write the draft as the next generation. Call inside _draft_guard (the file lock held)."""
        key = (ann.kit_name, ann.part_name)
        try:
            path = self.draft_path(ann.kit_name, ann.part_name)
        except UnsafePathError:
            return  # noted at load time; the edit itself stays in memory
        generation = (self._generation.get(key) or 0) + 1
        try:
            atomic_write_text(path, json.dumps(ann.to_draft(generation), separators=(",", ":")))
            self._generation[key], self._draft_stat[key] = generation, _stat_key(path.stat())
        except OSError as e:
            notes = self._notes.setdefault((ann.kit_name, ann.part_name), [])
            msg = f"autosave failed: {e}"
            if msg not in notes:
                notes.append(msg)
            print(f"[pvra-viz] keypoint draft of {ann.kit_name}/{ann.part_name}: {msg}", file=sys.stderr, flush=True)

    # -- files ------------------------------------------------------------------------------

    def export_files(self, kit: Kit, part_name: str) -> dict[str, bytes]:
        with self.lock:
            ann = self.get(kit, part_name)
            return files.export_files(kit.name, ann.part, ann.state, files.kit_mesh_units(kit), ann.surface)

    def export(self, kit: Kit, part_name: str, client_id: int | None = None) -> list[Path]:
        """Write the part's files into ``<root>/<kit>/<part>/``; clears the unsaved mark."""

        def do(ann: KeypointAnnotation) -> list[Path]:
            left: list[str] = []
            paths = files.write_export(self.root, kit.name, ann.part, ann.state, files.kit_mesh_units(kit),
                                       ann.surface, notes=left)
            ann.mark_saved()
            self._export_notes[(kit.name, part_name)] = left  # the previous export's notes are moot
            return paths

        return self.edit(kit, part_name, do, client_id=client_id)

    def export_all(self, kit: Kit) -> dict[str, list[Path]]:
        return {name: self.export(kit, name) for name in kit.parts}

    def import_folder(self, kit: Kit, part_name: str, folder: str | Path | None = None,
                      client_id: int | None = None) -> list[str]:
        """Replace the part's keypoints by the files in ``folder`` (default: its export folder).

        Undoable; returns the warnings (changed mesh geometry hash, points off the surface, ...).
        """
        own = self.folder(kit.name, part_name)
        folder = own if folder is None else Path(folder).expanduser().resolve()
        imported = files.read_export(folder, self._part(kit, part_name))

        def do(ann: KeypointAnnotation) -> None:
            # Read from its own export folder, the keypoints match the files: no unsaved mark.
            ann.load(imported.state, label=f"import {folder.name}", saved=folder == own)
            ann.made_on_sha256 = imported.mesh_sha256 or ann.part.mesh_sha256

        self.edit(kit, part_name, do, client_id=client_id)
        return imported.warnings

    def import_upload(self, kit: Kit, upload, *, replace_unsaved: bool = False,
                      client_id: int | None = None) -> list[str]:
        """Load the parts of an uploaded zip (:func:`pvra_viz.keypoints.upload.read_upload`) into
        the editor, each undoable and unsaved until exported. All or nothing: a part that cannot be
        read leaves every part as it was. Parts with unsaved edits raise UnsavedEditsError unless
        ``replace_unsaved``. Returns the warnings (changed mesh, points off the surface, skipped)."""
        read = [(u, files.read_export_bytes(u.where, u.files, self._part(kit, u.part))) for u in upload.parts]
        warnings = list(upload.notes)
        changes = []
        error: Exception | None = None
        with self.lock:  # the check and the loads at once: no edit slips in between
            with self._draft_guard(kit, [u.part for u, _ in read]) as stale:
                if stale:  # all or nothing: another process changed some of these parts
                    for name in stale:
                        ann = self.get(kit, name)
                        changes.append(Change(kit.name, name, ann.revision, ann.last_label, None))
                    error = self._stale_error(kit, stale[0])
                else:
                    at_risk = [u.part for u, _ in read if self._has_unsaved_edits(kit, u.part)]
                    if at_risk and not replace_unsaved:
                        raise UnsavedEditsError(at_risk)
                    for u, imported in read:
                        ann = self.get(kit, u.part)
                        before = ann.revision
                        ann.load(imported.state, label=f"upload {u.where}", saved=False)
                        ann.made_on_sha256 = imported.mesh_sha256 or ann.part.mesh_sha256
                        if ann.revision != before:
                            self._save_draft(ann)
                            self._conflicts.pop((kit.name, u.part), None)
                            changes.append(Change(kit.name, u.part, ann.revision, ann.last_label, client_id))
                        warnings.extend(imported.warnings)
        for change in changes:  # outside the lock, as edit() does: listeners take their own locks
            self._notify(change)
        if error is not None:
            raise error
        return warnings

    def _has_unsaved_edits(self, kit: Kit, part_name: str) -> bool:
        """Edits someone made and did not export (a fresh FPS result, never edited, is not one)."""
        ann = self.get(kit, part_name)
        return ann.dirty and ann.can_undo()

    def zip_bytes(self, kit: Kit, part_names: list[str] | None = None) -> bytes:
        """The export files of the given parts (default: all) as one zip, ``<kit>/<part>/<file>``."""
        names = list(kit.parts) if part_names is None else part_names
        return files.zip_bytes([(kit.name, n, self.export_files(kit, n)) for n in names])



def _stat_key(st: os.stat_result) -> tuple:
    """What changes whenever a draft is replaced (atomic writes rename a new inode over it)."""
    return (st.st_ino, st.st_mtime_ns, st.st_size, st.st_dev)


def _aside_name(draft: Path) -> Path:
    """``keypoints.draft.unreadable-<time>.json`` next to the draft, never an existing file."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        aside = draft.with_name(f"keypoints.draft.unreadable-{stamp}{'' if n == 0 else f'-{n}'}.json")
        if not aside.exists():
            return aside
    raise OSError(f"too many unreadable drafts next to {draft}")
