"""KeypointStore: the server's one truth about keypoints, shared by every browser tab.

One :class:`KeypointAnnotation` per (kit name, part name). Every edit runs under one lock (so
edits from several tabs are serialised and none is lost), is autosaved as a draft next to the
export (``<root>/<kit>/<part>/keypoints.draft.json``, atomically, with the undo and redo
history), and then every listener hears about it, outside the lock. The draft is read back
the first time a part is opened after a restart, so unsaved edits and the history survive a
browser reload and a server restart. Without a draft, the exported files are read; without
those, K = 8 FPS keypoints are sampled with the default settings.

Kits may change under the store (the GUI can open another kit): annotations are keyed by the
kit's name, and a reloaded Part simply replaces the old one.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from pvra_viz.io import UnsafePathError, atomic_write_text
from pvra_viz.keypoints import files
from pvra_viz.keypoints.annotation import KeypointAnnotation, initial_annotation
from pvra_viz.keypoints.fps import DEFAULT_K, FPSSettings
from pvra_viz.kits.spec import Kit, KitError

T = TypeVar("T")


class UnsavedEditsError(RuntimeError):
    """Loading files would replace edits that were never exported; ask, then retry with replace_unsaved."""

    def __init__(self, parts: list[str]) -> None:
        self.parts = parts
        super().__init__(f"unsaved edits of {', '.join(parts)} would be replaced (they were never exported)")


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
            return list(self._notes.get((kit_name, part_name), []))

    def _load(self, kit: Kit, part_name: str) -> KeypointAnnotation:
        part = kit.parts[part_name]
        notes: list[str] = []
        self._notes[(kit.name, part_name)] = notes
        try:
            folder = self.folder(kit.name, part_name)
        except UnsafePathError as e:
            notes.append(f"keypoints of this part cannot be saved: {e}")
            return initial_annotation(kit.name, part, self.k, self.settings)
        draft = folder / files.DRAFT_NAME
        if draft.is_file():
            try:
                ann = KeypointAnnotation.from_draft(json.loads(draft.read_text()), kit.name, part)
            except (OSError, ValueError, KeyError, TypeError) as e:
                broken = draft.with_name(f"keypoints.draft.broken-{time.strftime('%Y%m%d-%H%M%S')}.json")
                try:
                    draft.replace(broken)
                    kept = f"; kept as {broken.name}"
                except OSError:
                    kept = ""
                notes.append(f"the autosaved draft {draft} could not be read ({type(e).__name__}: {e}){kept}")
            else:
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
                                         made_on_sha256=(imported.meta or {}).get("mesh", {}).get("sha256") or part.mesh_sha256)
                ann.saved = ann.state
                return ann
        return initial_annotation(kit.name, part, self.k, self.settings)

    # -- edits ------------------------------------------------------------------------------

    def edit(self, kit: Kit, part_name: str, fn: Callable[[KeypointAnnotation], T], *,
             client_id: int | None = None) -> T:
        """Run ``fn(annotation)`` under the lock; if it changed anything, autosave and notify.

        Exceptions from ``fn`` (KeypointEditError, ManualOverwriteError) propagate; the state is
        then unchanged, since every edit builds its new state before committing it.
        """
        with self.lock:
            ann = self.get(kit, part_name)
            before = ann.revision
            result = fn(ann)
            changed = ann.revision != before
            if changed:
                self._save_draft(ann)
                change = Change(kit.name, part_name, ann.revision, ann.last_label, client_id)
        if changed:
            self._notify(change)
        return result

    def undo(self, kit: Kit, part_name: str, client_id: int | None = None) -> str | None:
        return self.edit(kit, part_name, lambda a: a.undo(), client_id=client_id)

    def redo(self, kit: Kit, part_name: str, client_id: int | None = None) -> str | None:
        return self.edit(kit, part_name, lambda a: a.redo(), client_id=client_id)

    def _save_draft(self, ann: KeypointAnnotation) -> None:
        try:
            path = self.draft_path(ann.kit_name, ann.part_name)
        except UnsafePathError:
            return  # noted at load time; the edit itself stays in memory
        try:
            atomic_write_text(path, json.dumps(ann.to_draft(), separators=(",", ":")))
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
            paths = files.write_export(self.root, kit.name, ann.part, ann.state, files.kit_mesh_units(kit), ann.surface)
            ann.mark_saved()
            return paths

        return self.edit(kit, part_name, do, client_id=client_id)

    def export_all(self, kit: Kit) -> dict[str, list[Path]]:
        return {name: self.export(kit, name) for name in kit.parts}

    def import_folder(self, kit: Kit, part_name: str, folder: str | Path | None = None,
                      client_id: int | None = None) -> list[str]:
        """Replace the part's keypoints by the files in ``folder`` (default: its export folder).

        Undoable; returns the warnings (changed mesh sha256, points off the surface, ...).
        """
        own = self.folder(kit.name, part_name)
        folder = own if folder is None else Path(folder).expanduser().resolve()
        imported = files.read_export(folder, self._part(kit, part_name))

        def do(ann: KeypointAnnotation) -> None:
            # Read from its own export folder, the keypoints match the files: no unsaved mark.
            ann.load(imported.state, label=f"import {folder.name}", saved=folder == own)
            sha = (imported.meta or {}).get("mesh", {}).get("sha256")
            ann.made_on_sha256 = sha or ann.part.mesh_sha256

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
        with self.lock:  # the check and the loads at once: no edit slips in between
            at_risk = [u.part for u, _ in read if self._has_unsaved_edits(kit, u.part)]
            if at_risk and not replace_unsaved:
                raise UnsavedEditsError(at_risk)
            for u, imported in read:
                ann = self.get(kit, u.part)
                before = ann.revision
                ann.load(imported.state, label=f"upload {u.where}", saved=False)
                ann.made_on_sha256 = (imported.meta or {}).get("mesh", {}).get("sha256") or ann.part.mesh_sha256
                if ann.revision != before:
                    self._save_draft(ann)
                    changes.append(Change(kit.name, u.part, ann.revision, ann.last_label, client_id))
                warnings.extend(imported.warnings)
        for change in changes:  # outside the lock, as edit() does: listeners take their own locks
            self._notify(change)
        return warnings

    def _has_unsaved_edits(self, kit: Kit, part_name: str) -> bool:
        """Edits someone made and did not export (a fresh FPS result, never edited, is not one)."""
        ann = self.get(kit, part_name)
        return ann.dirty and ann.can_undo()

    def zip_bytes(self, kit: Kit, part_names: list[str] | None = None) -> bytes:
        """The export files of the given parts (default: all) as one zip, ``<kit>/<part>/<file>``."""
        names = list(kit.parts) if part_names is None else part_names
        return files.zip_bytes([(kit.name, n, self.export_files(kit, n)) for n in names])

