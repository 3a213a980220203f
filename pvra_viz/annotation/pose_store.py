"""PoseStore: the server's one truth about the part poses being annotated in a BOP scene, shared
by every browser tab (the keypoint store's design, for poses).

One :class:`SceneAnnotation` per scene folder: per image, per part, a pose (metres, optical camera
frame) and where it came from (``manual``, ``snapped``, ``placed`` on its base, ``propagated``,
``loaded`` from scene_gt.json) with the snap's figures. Every edit runs under one lock (edits from
several tabs are serialised, none lost), goes on the undo history, and is autosaved as a draft in
the scene (``.pvra-viz-annotate.draft.json``, atomically, history included) before the listeners
hear of it; the draft is read back after a reload or a restart. Two app processes on one scene:
the draft carries a ``generation``; a write takes the draft's file lock and checks that the
generation on disk is the one this store last read or wrote, else it adopts the other process's
draft and refuses the edit (:class:`StaleDraftError`) instead of overwriting that work.

:meth:`PoseStore.save` writes the poses as BOP's ``scene_gt.json`` (mm) and the provenance as
``scene_annotation.json``. A scene_gt.json that neither this store nor import-frames wrote (as it
is now) is never replaced: the poses go to ``scene_gt.annotated.json`` beside it, and the result
says so.
"""

from __future__ import annotations

import contextlib
import json
import threading
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from pvra_viz import geometry, manifest
from pvra_viz.io import atomic_write_text, file_lock

DRAFT_NAME = ".pvra-viz-annotate.draft.json"
DRAFT_FORMAT = "pvra-viz-pose-draft"
SOURCES = ("manual", "snapped", "placed", "propagated", "loaded")
MAX_HISTORY = 500
COMMAND = "annotate"


class PoseEditError(ValueError):
    """An edit the store refuses; the message says why."""


class StaleDraftError(PoseEditError):
    """Another process wrote the scene's draft since this store read it: the edit was not applied,
    and the store now holds what the other process wrote."""


@dataclass
class PoseEntry:
    T_cam_part: list          # 4x4, metres, row-major nested lists (JSON as it is)
    source: str
    when: str
    residual_mm: float | None = None
    agreement: float | None = None
    note: str = ""

    @property
    def T(self) -> np.ndarray:
        return np.asarray(self.T_cam_part, float)


@dataclass
class Edit:
    image: int
    part: str
    before: PoseEntry | None
    after: PoseEntry | None
    group: int = 0  # edits of one group (a propagation) are undone and redone together; 0: alone


def _trimmed(history: list[Edit]) -> list[Edit]:
    """The last MAX_HISTORY steps of ``history`` (a group is one step, as undo takes it back)."""
    steps, keep = 0, 0
    for k in range(len(history) - 1, -1, -1):
        if k == len(history) - 1 or not history[k].group or history[k].group != history[k + 1].group:
            steps += 1
            if steps > MAX_HISTORY:
                break
        keep += 1
    return history[len(history) - keep:]


@dataclass
class SceneAnnotation:
    scene: Path
    frames: dict[int, dict[str, PoseEntry]] = field(default_factory=dict)
    undo: list[Edit] = field(default_factory=list)
    redo: list[Edit] = field(default_factory=list)
    generation: int = 0

    def pose(self, image: int, part: str) -> PoseEntry | None:
        return self.frames.get(image, {}).get(part)

    def _apply(self, image: int, part: str, entry: PoseEntry | None) -> None:
        frame = self.frames.setdefault(image, {})
        if entry is None:
            frame.pop(part, None)
        else:
            frame[part] = entry


def _now() -> str:
    return datetime.now().astimezone().isoformat(timespec="seconds")


def _new_entry(image: int, part: str, T_cam_part: np.ndarray, source: str, residual_mm: float | None = None,
               agreement: float | None = None, note: str = "") -> PoseEntry:
    """A checked PoseEntry made now; PoseEditError for a pose that is not rigid or an unknown source."""
    T = np.asarray(T_cam_part, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or geometry.rotation_error(T[:3, :3]) > 1e-3:
        raise PoseEditError(f"{part} in image {image}: not a rigid pose (a finite 4x4 with a rotation)")
    if source not in SOURCES:
        raise PoseEditError(f"source must be one of {SOURCES}, got {source!r}")
    return PoseEntry(T.tolist(), source, _now(), residual_mm, agreement, note)


def _entry(obj: dict) -> PoseEntry:
    T = np.asarray(obj["T_cam_part"], float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_cam_part must be a finite 4x4 matrix")
    if obj.get("source") not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {obj.get('source')!r}")
    return PoseEntry(T.tolist(), obj["source"], str(obj.get("when", "")), obj.get("residual_mm"), obj.get("agreement"),
                     str(obj.get("note", "")))


def _edit_json(e: Edit) -> dict:
    return {"image": e.image, "part": e.part, "before": None if e.before is None else asdict(e.before),
            "after": None if e.after is None else asdict(e.after), **({"group": e.group} if e.group else {})}


def _edit(obj: dict) -> Edit:
    return Edit(int(obj["image"]), str(obj["part"]), None if obj["before"] is None else _entry(obj["before"]),
                None if obj["after"] is None else _entry(obj["after"]), int(obj.get("group", 0)))


class PoseStore:
    def __init__(self) -> None:
        self.lock = threading.RLock()
        self._scenes: dict[Path, SceneAnnotation] = {}
        self._listeners: list[Callable[[Path, int, str], None]] = []
        self.notes: dict[Path, list[str]] = {}  # scene -> what loading it met (an unreadable draft kept aside)

    def subscribe(self, listener: Callable[[Path, int, str], None]) -> Callable[[], None]:
        """``listener(scene, image, part)`` after every edit; returns the function that unsubscribes."""
        with self.lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self.lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    # -- loading -----------------------------------------------------------------------------------
    def get(self, scene: str | Path, kit=None) -> SceneAnnotation:
        """The scene's annotation: its draft, else the poses of its scene_gt.json (``kit`` names the
        obj ids), else none yet."""
        scene = Path(scene).resolve()
        with self.lock:
            if scene not in self._scenes:
                self._scenes[scene] = self._load(scene, kit)
            return self._scenes[scene]

    def _load(self, scene: Path, kit) -> SceneAnnotation:
        draft = scene / DRAFT_NAME
        if draft.is_file():
            read = self._read_draft(scene)
            if read is not None:
                return read
        annotation = SceneAnnotation(scene)
        gt_path = scene / "scene_gt.json"
        if kit is not None and gt_path.is_file():
            from pvra_viz.datasets.bop import bop_obj_ids

            part_of = {oid: name for name, oid in bop_obj_ids(kit).items()}
            try:
                gt = json.loads(gt_path.read_text(encoding="utf-8"))
                for im, poses in gt.items():
                    for p in poses:
                        name = part_of.get(int(p["obj_id"]))
                        if name is not None:
                            T = geometry.T_from_bop(p["cam_R_m2c"], p["cam_t_m2c"])
                            annotation._apply(int(im), name, PoseEntry(T.tolist(), "loaded", _now()))
            except (ValueError, KeyError, TypeError, AttributeError) as e:
                self.notes.setdefault(scene, []).append(f"{gt_path}: its poses could not be read "
                                                        f"({type(e).__name__}: {e}); the scene opens without them")
                annotation.frames = {}
        return annotation

    def _read_draft(self, scene: Path) -> SceneAnnotation | None:
        draft = scene / DRAFT_NAME
        try:
            doc = json.loads(draft.read_text(encoding="utf-8"))
            if doc.get("format") != DRAFT_FORMAT:
                raise ValueError(f"field 'format' is not {DRAFT_FORMAT!r}")
            frames = {int(im): {str(part): _entry(e) for part, e in poses.items()} for im, poses in doc["frames"].items()}
            return SceneAnnotation(scene, frames, [_edit(e) for e in doc.get("undo", [])],
                                   [_edit(e) for e in doc.get("redo", [])], int(doc.get("generation", 0)))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            kept = draft.with_name(f"{DRAFT_NAME}.unreadable-{datetime.now():%Y%m%d-%H%M%S}")
            try:
                draft.rename(kept)
            except OSError:
                kept = draft
            self.notes.setdefault(scene, []).append(f"{draft}: the draft could not be read ({type(e).__name__}: {e}); "
                                                    f"kept as {kept.name}, the scene opens without it")
            return None

    # -- edits -------------------------------------------------------------------------------------
    def set_pose(self, scene: str | Path, image: int, part: str, T_cam_part: np.ndarray, source: str = "manual",
                 residual_mm: float | None = None, agreement: float | None = None, note: str = "",
                 only_if_absent: bool = False) -> PoseEntry | None:
        """Put ``part`` of ``image`` at ``T_cam_part`` (one undoable edit, autosaved). With
        ``only_if_absent``, only where the image has no pose of the part yet, checked under the
        store's lock (a propagation never replaces a pose placed meanwhile in this app; one placed
        by another app makes the edit stale, refused); None where it had one."""
        entry = _new_entry(image, part, T_cam_part, source, residual_mm, agreement, note)
        return entry if self._change(Path(scene), image, part, entry, only_if_absent) else None

    def set_poses(self, scene: str | Path, poses: list[tuple[int, str, np.ndarray, str]], source: str,
                  only_if_absent: bool = False) -> int:
        """Several poses ((image, part, T_cam_part, note) each) as one edit: one step of the undo
        history (a propagation over a hundred images is taken back at once, and keeps the manual
        history before it), one draft written, the listeners told once per image. With
        ``only_if_absent``, a pose whose part the image has already is left out. Returns how many
        were set. Every pose is checked before any is applied."""
        entries = [(int(im), part, _new_entry(im, part, T, source, note=note)) for im, part, T, note in poses]
        scene = Path(scene).resolve()
        images: dict[int, str] = {}
        with self.lock:
            if only_if_absent:
                known = self.get(scene)
                entries = [(im, part, e) for im, part, e in entries if known.pose(im, part) is None]
            if not entries:
                return 0
            with self._draft_guard(scene) as annotation:
                group = max([e.group for e in annotation.undo + annotation.redo] + [0]) + 1
                for im, part, entry in entries:
                    annotation.undo.append(Edit(im, part, annotation.pose(im, part), entry, group))
                    annotation._apply(im, part, entry)
                    images.setdefault(im, part)
                annotation.undo = _trimmed(annotation.undo)
                annotation.redo = []
        for im, part in images.items():
            self._notify(scene, im, part)
        return len(entries)

    def remove_pose(self, scene: str | Path, image: int, part: str) -> None:
        self._change(Path(scene), image, part, None)

    def _change(self, scene: Path, image: int, part: str, entry: PoseEntry | None, only_if_absent: bool = False) -> bool:
        scene = scene.resolve()
        with self.lock:
            if only_if_absent and self.get(scene).pose(int(image), part) is not None:
                return False
            with self._draft_guard(scene) as annotation:
                edit = Edit(int(image), part, annotation.pose(int(image), part), entry)
                annotation._apply(edit.image, part, entry)
                annotation.undo = _trimmed(annotation.undo + [edit])
                annotation.redo = []
        self._notify(scene, int(image), part)
        return True

    def undo(self, scene: str | Path) -> Edit | None:
        """Take back the last edit, or the last group of them (a propagation), and return the edit
        taken back last (None if there is none)."""
        return self._step(Path(scene), back=True)

    def redo(self, scene: str | Path) -> Edit | None:
        return self._step(Path(scene), back=False)

    def _step(self, scene: Path, back: bool) -> Edit | None:
        scene = scene.resolve()
        with self.lock:
            known = self.get(scene)
            if not (known.undo if back else known.redo):
                return None  # nothing to take back: no new draft (it would make the other app's edit stale)
            with self._draft_guard(scene) as annotation:
                source, target = (annotation.undo, annotation.redo) if back else (annotation.redo, annotation.undo)
                images: dict[int, str] = {}
                while True:  # the whole group: popped last first, so undo and redo apply it in order
                    edit = source.pop()
                    annotation._apply(edit.image, edit.part, edit.before if back else edit.after)
                    target.append(edit)
                    images.setdefault(edit.image, edit.part)
                    if not edit.group or not source or source[-1].group != edit.group:
                        break
        for image, part in images.items():
            self._notify(scene, image, part)
        return edit

    @contextlib.contextmanager
    def _draft_guard(self, scene: Path) -> Iterator[SceneAnnotation]:
        """The scene's annotation under its draft's file lock, written as generation + 1 on
        leaving; StaleDraftError (the other process's draft adopted) if it changed on disk."""
        annotation = self.get(scene)
        with file_lock(scene / DRAFT_NAME):
            self._refuse_if_stale(scene, annotation, "this edit was not applied")
            yield annotation
            annotation.generation += 1
            self._write_draft(annotation)

    def _refuse_if_stale(self, scene: Path, annotation: SceneAnnotation, what_not_done: str) -> None:
        """StaleDraftError if another app wrote the scene's draft since this one read it (call under
        the draft's file lock); its draft is adopted first, so that its poses are what is shown."""
        draft = scene / DRAFT_NAME
        on_disk = self._disk_generation(draft)
        if on_disk is not None and on_disk != annotation.generation:
            adopted = self._read_draft(scene)
            if adopted is not None:
                self._scenes[scene] = adopted
            raise StaleDraftError(f"{draft}: another app changed this scene's annotation since this one read "
                                  f"it; its poses are shown now and {what_not_done}")

    @staticmethod
    def _disk_generation(draft: Path) -> int | None:
        try:
            return int(json.loads(draft.read_text(encoding="utf-8")).get("generation", 0))
        except (OSError, ValueError, AttributeError):
            return None

    def _write_draft(self, annotation: SceneAnnotation) -> None:
        doc = {"format": DRAFT_FORMAT, "version": 1, "generation": annotation.generation,
               "frames": {str(im): {part: asdict(e) for part, e in poses.items()}
                          for im, poses in sorted(annotation.frames.items()) if poses},
               "undo": [_edit_json(e) for e in annotation.undo], "redo": [_edit_json(e) for e in annotation.redo]}
        atomic_write_text(annotation.scene / DRAFT_NAME, json.dumps(doc) + "\n")

    def _notify(self, scene: Path, image: int, part: str) -> None:
        with self.lock:
            listeners = list(self._listeners)
        for listener in listeners:
            listener(scene, image, part)

    # -- saving ------------------------------------------------------------------------------------
    def save(self, scene: str | Path, kit) -> Path:
        """Write the poses as BOP's scene_gt.json (or scene_gt.annotated.json beside a scene_gt.json
        this app did not write) and their provenance as scene_annotation.json. Returns the poses' file."""
        from pvra_viz.datasets.bop import bop_obj_ids, save_bop_json

        scene = Path(scene).resolve()
        ids = bop_obj_ids(kit)
        with self.lock, file_lock(scene / DRAFT_NAME):
            annotation = self.get(scene, kit)
            # Another app's edits since this one read the scene: saving this state would write over
            # the poses it saved.
            self._refuse_if_stale(scene, annotation, "nothing was saved")
            gt, provenance = {}, {}
            for im, poses in sorted(annotation.frames.items()):
                gt[str(im)] = []
                for name in kit.order:  # BOP lists a frame's objects; ours in the kit's order
                    entry = poses.get(name)
                    if entry is None:
                        continue
                    R, t = geometry.T_to_bop(entry.T)
                    gt[str(im)].append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": ids[name]})
                    provenance.setdefault(str(im), {})[name] = {k: v for k, v in asdict(entry).items() if k != "T_cam_part"}
            target = scene / "scene_gt.json"
            if target.exists() and not self._ours(scene, target):
                target = scene / "scene_gt.annotated.json"
            save_bop_json(target, gt)
            atomic_write_text(scene / "scene_annotation.json", json.dumps(provenance, indent=1) + "\n")
            manifest.record_files(scene, COMMAND, [target.name, "scene_annotation.json"])
        return target

    @staticmethod
    def _ours(scene: Path, path: Path) -> bool:
        """This app wrote ``path`` as it is: the annotator's own, or import-frames' empty one."""
        if not manifest.foreign_files(scene, COMMAND, [path.name]):
            return True
        root = scene.parents[1]  # <root>/<split>/<scene>
        rel = path.relative_to(root).as_posix()
        return not manifest.foreign_files(root, "import-frames", [rel])
