"""The editable keypoint set of one part: edits as commands with multi-level undo and redo.

State is immutable (:class:`KeypointSet`: keypoints + the FPS settings they were made with);
every edit builds a new state and pushes the old one on the undo stack, so undo and redo are
exact and the whole history serialises into the draft file. Keypoints carry a stable ``uid``
so that an edit addressed to a keypoint still reaches it after another tab reordered or
deleted others. Not thread-safe on its own: :class:`~pvra_viz.keypoints.store.KeypointStore`
serialises edits with its lock.

Rules:
- a manual edit (click, drag, typed coordinates) marks the keypoint ``origin="manual"`` and
  fixes it;
- FPS never replaces a keypoint that is fixed, manual or imported unless asked with
  ``force=True``; without it, :class:`ManualOverwriteError` says which keypoints are in the way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from pvra_viz.keypoints import checks as checks_mod
from pvra_viz.keypoints.fps import DEFAULT_K, FPSSettings, sample_keypoints
from pvra_viz.keypoints.limits import K_MAX, KeypointCountError, check_k
from pvra_viz.keypoints.surface import MeshSurface, SurfacePoint
from pvra_viz.kits.spec import Part

ORIGIN_FPS = "fps"
ORIGIN_MANUAL = "manual"
ORIGIN_IMPORTED = "imported"  # from a plain PVN3D folder: provenance unknown
ORIGINS = (ORIGIN_FPS, ORIGIN_MANUAL, ORIGIN_IMPORTED)
MAX_UNDO = 1000
DRAFT_FORMAT = "pvra-viz-keypoints-draft"
DRAFT_VERSION = 1


class KeypointEditError(ValueError):
    """An edit that cannot be applied (unknown keypoint, bad coordinates); the state is unchanged."""


class ManualOverwriteError(KeypointEditError):
    """FPS would replace manual, imported or fixed keypoints; retry with force=True to allow it."""

    def __init__(self, message: str, indices: tuple[int, ...]) -> None:
        super().__init__(message)
        self.indices = indices


@dataclass(frozen=True)
class Keypoint:
    """One keypoint in the part frame (metres) with where on the mesh it lies (face -1: unknown)."""

    uid: int
    position: tuple[float, float, float]
    origin: str = ORIGIN_FPS
    fixed: bool = False
    face: int = -1
    barycentric: tuple[float, float, float] | None = None

    @property
    def xyz(self) -> np.ndarray:
        return np.array(self.position, dtype=np.float64)

    @property
    def protected(self) -> bool:
        """True when FPS must not replace it without being told to."""
        return self.fixed or self.origin != ORIGIN_FPS

    def to_dict(self) -> dict:
        return {"uid": self.uid, "position": list(self.position), "origin": self.origin, "fixed": self.fixed,
                "face": self.face, "barycentric": None if self.barycentric is None else list(self.barycentric)}

    @classmethod
    def from_dict(cls, d: dict) -> "Keypoint":
        """ValueError (never another exception) for anything to_dict would not have written."""
        if not isinstance(d, dict):
            raise ValueError(f"a keypoint must be an object {{uid, position, origin, fixed, face, barycentric}}, got {d!r}"[:200])
        origin = d.get("origin", ORIGIN_FPS)
        if origin not in ORIGINS:
            raise ValueError(f"unknown keypoint origin {origin!r} (expected one of {', '.join(ORIGINS)})")
        pos, bary, uid, face = d.get("position"), d.get("barycentric"), d.get("uid"), d.get("face", -1)
        if not _numbers(pos, 3):
            raise ValueError(f"keypoint position must be 3 finite numbers, got {pos!r}"[:200])
        if bary is not None and not _numbers(bary, 3):
            raise ValueError(f"keypoint barycentric must be 3 finite numbers or null, got {bary!r}"[:200])
        for name, v in (("uid", uid), ("face", face)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"keypoint {name} must be a whole number, got {v!r}"[:200])
        return cls(uid, tuple(float(x) for x in pos), origin, bool(d.get("fixed", False)), face,
                   None if bary is None else tuple(float(x) for x in bary))


@dataclass(frozen=True)
class KeypointSet:
    """An immutable snapshot: the keypoints in order and the settings FPS used."""

    keypoints: tuple[Keypoint, ...] = ()
    settings: FPSSettings = field(default_factory=FPSSettings)

    @property
    def k(self) -> int:
        return len(self.keypoints)

    @property
    def points(self) -> np.ndarray:
        return np.array([kp.position for kp in self.keypoints], dtype=np.float64).reshape(-1, 3)

    def index_of(self, uid: int) -> int:
        for i, kp in enumerate(self.keypoints):
            if kp.uid == uid:
                return i
        raise KeypointEditError(f"keypoint {uid} no longer exists (deleted in another tab or undone)")

    def to_dict(self) -> dict:
        return {"settings": self.settings.to_dict(), "keypoints": [kp.to_dict() for kp in self.keypoints]}

    @classmethod
    def from_dict(cls, d: dict) -> "KeypointSet":
        """ValueError naming the field for anything to_dict would not have written (K out of bounds too)."""
        if not isinstance(d, dict):
            raise ValueError(f"must be an object {{settings, keypoints}}, got {d!r}"[:200])
        kps = d.get("keypoints", [])
        if not isinstance(kps, list):
            raise ValueError(f"field 'keypoints' must be a list, got {kps!r}"[:200])
        if len(kps) > K_MAX:
            raise KeypointCountError(f"{len(kps)} keypoints is out of bounds: pvra-viz allows 1 to {K_MAX} per part")
        out = []
        for i, k in enumerate(kps):
            try:
                out.append(Keypoint.from_dict(k))
            except ValueError as e:
                raise ValueError(f"field 'keypoints[{i}]': {e}") from None
        try:
            settings = FPSSettings.from_dict(d.get("settings", {}))
        except ValueError as e:
            raise ValueError(f"field 'settings': {e}") from None
        return cls(tuple(out), settings)


def _on_surface(uid: int, sp: SurfacePoint, origin: str, fixed: bool) -> Keypoint:
    return Keypoint(uid, tuple(float(x) for x in sp.point), origin, fixed, int(sp.face),
                    tuple(float(x) for x in sp.barycentric))


class KeypointAnnotation:
    """The keypoints of one part of one kit, with undo/redo history and the last saved state."""

    def __init__(self, kit_name: str, part: Part, state: KeypointSet | None = None, *,
                 undo: list[tuple[str, KeypointSet]] | None = None, redo: list[tuple[str, KeypointSet]] | None = None,
                 saved: KeypointSet | None = None, made_on_sha256: str | None = None) -> None:
        self.kit_name = kit_name
        self.part = part
        self.state = state if state is not None else KeypointSet()
        self.undo_stack: list[tuple[str, KeypointSet]] = list(undo or [])
        self.redo_stack: list[tuple[str, KeypointSet]] = list(redo or [])
        self.saved = saved  # the state last exported or imported (None: never)
        self.made_on_sha256 = made_on_sha256 or part.mesh_sha256
        self.revision = 0
        self.last_label = ""
        uids = [kp.uid for s in [self.state, *(s for _, s in self.undo_stack), *(s for _, s in self.redo_stack)]
                for kp in s.keypoints]
        self._next_uid = max(uids, default=-1) + 1

    # -- derived ---------------------------------------------------------------------------

    @property
    def part_name(self) -> str:
        return self.part.name

    @cached_property
    def surface(self) -> MeshSurface:
        return MeshSurface(self.part.mesh)

    @cached_property
    def _symmetries(self) -> np.ndarray | None:
        if not self.part.is_symmetric:
            return None
        return self.part.symmetry_transforms(max_step_rad=0.05)[1:]  # identity first

    def rebind(self, part: Part) -> None:
        """Use another Part object (the kit was reloaded); keypoints stay where they are."""
        if part is self.part:
            return
        self.part = part
        for name in ("surface", "_symmetries"):
            self.__dict__.pop(name, None)

    @property
    def dirty(self) -> bool:
        """Unsaved changes: the state differs from the last export (or nothing was ever saved)."""
        return self.saved != self.state

    @property
    def mesh_changed(self) -> bool:
        return self.made_on_sha256 != self.part.mesh_sha256

    def checks(self) -> list[checks_mod.Check]:
        pts = self.state.points
        dist = self.surface.distance(pts) if len(pts) else np.zeros(0)
        return checks_mod.check_keypoints(pts, self.part.diameter_m, surface_distances=dist,
                                          symmetry_transforms=self._symmetries)

    def can_undo(self) -> bool:
        return bool(self.undo_stack)

    def can_redo(self) -> bool:
        return bool(self.redo_stack)

    # -- history ---------------------------------------------------------------------------

    def _commit(self, label: str, new_state: KeypointSet) -> bool:
        if new_state == self.state:
            return False
        self.undo_stack.append((label, self.state))
        del self.undo_stack[:-MAX_UNDO]
        self.redo_stack.clear()
        self.state = new_state
        self.revision += 1
        self.last_label = label
        return True

    def undo(self) -> str | None:
        """Undo the last edit; returns its label, or None when there is nothing to undo."""
        if not self.undo_stack:
            return None
        label, before = self.undo_stack.pop()
        self.redo_stack.append((label, self.state))
        self.state = before
        self.revision += 1
        self.last_label = f"undo {label}"
        return label

    def redo(self) -> str | None:
        if not self.redo_stack:
            return None
        label, after = self.redo_stack.pop()
        self.undo_stack.append((label, self.state))
        self.state = after
        self.revision += 1
        self.last_label = f"redo {label}"
        return label

    def mark_saved(self) -> None:
        self.saved = self.state
        self.made_on_sha256 = self.part.mesh_sha256
        self.revision += 1  # the unsaved mark changes: views redraw

    def _uid(self) -> int:
        uid = self._next_uid
        self._next_uid += 1
        return uid

    def _replace_kp(self, uid: int, kp: Keypoint, label: str) -> bool:
        i = self.state.index_of(uid)
        kps = list(self.state.keypoints)
        kps[i] = kp
        return self._commit(label, replace(self.state, keypoints=tuple(kps)))

    # -- edits -----------------------------------------------------------------------------

    def move_to_surface(self, uid: int, sp: SurfacePoint, label: str | None = None) -> bool:
        """Move a keypoint to a surface point (a click on the mesh): manual and fixed."""
        i = self.state.index_of(uid)
        if sp is None:
            raise KeypointEditError("the click did not hit the part")
        return self._replace_kp(uid, _on_surface(uid, sp, ORIGIN_MANUAL, True), label or f"move #{i}")

    def snap(self, uid: int, position, label: str | None = None) -> bool:
        """Move a keypoint to the surface point nearest ``position`` (end of a gizmo drag)."""
        pos = _finite3(position)
        i = self.state.index_of(uid)
        return self.move_to_surface(uid, self.surface.closest_point(pos), label or f"drag #{i}")

    def set_position(self, uid: int, position, label: str | None = None) -> bool:
        """Put a keypoint exactly at ``position`` (typed coordinates); it may end off the surface."""
        pos = _finite3(position)
        i = self.state.index_of(uid)
        sp = self.surface.closest_point(pos)
        kp = Keypoint(uid, tuple(float(x) for x in pos), ORIGIN_MANUAL, True, sp.face, tuple(float(x) for x in sp.barycentric))
        return self._replace_kp(uid, kp, label or f"set #{i}")

    def set_fixed(self, uid: int, fixed: bool) -> bool:
        i = self.state.index_of(uid)
        kp = self.state.keypoints[i]
        return self._replace_kp(uid, replace(kp, fixed=bool(fixed)), f"{'fix' if fixed else 'unfix'} #{i}")

    def add(self, position=None) -> int:
        """Append a keypoint; returns its uid.

        Without a position it goes where FPS would put the next one (the surface point farthest
        from all the others); with one, at the surface point nearest to it (a manual keypoint).
        """
        if self.state.k >= K_MAX:
            raise KeypointEditError(f"part '{self.part_name}' has {self.state.k} keypoints, the most pvra-viz allows "
                                    f"({K_MAX}): delete one first")
        uid = self._uid()
        if position is None:
            s = sample_keypoints(self.part.mesh, 1, self.state.settings, fixed_points=self.state.points if self.state.k else None)
            sp = SurfacePoint(s.points[0], int(s.faces[0]), s.barycentric[0], 0.0)
            kp = _on_surface(uid, sp, ORIGIN_FPS, False)
        else:
            kp = _on_surface(uid, self.surface.closest_point(_finite3(position)), ORIGIN_MANUAL, True)
        self._commit(f"add #{self.state.k}", replace(self.state, keypoints=self.state.keypoints + (kp,)))
        return uid

    def delete(self, uid: int) -> bool:
        i = self.state.index_of(uid)
        kps = self.state.keypoints[:i] + self.state.keypoints[i + 1:]
        return self._commit(f"delete #{i}", replace(self.state, keypoints=kps))

    def reorder(self, uid: int, new_index: int) -> bool:
        """Move a keypoint to position ``new_index`` (0-based; clamped to the list)."""
        i = self.state.index_of(uid)
        kps = list(self.state.keypoints)
        kp = kps.pop(i)
        j = max(0, min(int(new_index), len(kps)))
        kps.insert(j, kp)
        return self._commit(f"move #{i} to #{j}", replace(self.state, keypoints=tuple(kps)))

    def rerun_fps(self, mode: str = "all", k: int | None = None, settings: FPSSettings | None = None,
                  force: bool = False) -> bool:
        """Re-sample keypoints by FPS.

        ``mode="all"`` replaces every keypoint by ``k`` new ones (default: as many as now);
        ``mode="unfixed"`` keeps the fixed keypoints at their places and samples the others
        around them (constrained FPS), growing or shrinking the list to ``k``. Either raises
        ManualOverwriteError rather than replace a manual, imported or fixed keypoint,
        unless ``force``.
        """
        if mode not in ("all", "unfixed"):
            raise KeypointEditError(f"FPS mode must be 'all' or 'unfixed', got {mode!r}")
        settings = settings or self.state.settings
        k = self.state.k if k is None else k
        try:
            k = check_k(k, "FPS")
        except KeypointCountError as e:
            raise KeypointEditError(str(e)) from None
        old = self.state.keypoints
        keep = [False] * len(old) if mode == "all" else [kp.fixed for kp in old]
        if sum(keep) > k:
            raise KeypointEditError(f"{sum(keep)} keypoints are fixed, more than K = {k}: unfix some or raise K")
        # Everything not kept is replaced; shrinking drops unfixed keypoints from the end.
        replaced = [i for i, kp in enumerate(old) if not keep[i] and kp.protected]
        kps, kps_keep = list(old), list(keep)
        drop = len(kps) - k
        for i in range(len(kps) - 1, -1, -1):
            if drop <= 0:
                break
            if not kps_keep[i]:
                kps.pop(i)
                kps_keep.pop(i)
                drop -= 1
        keep = kps_keep
        if replaced and not force:
            what = "manual, imported or fixed"
            raise ManualOverwriteError(
                f"FPS would overwrite {what} keypoint{'s' if len(replaced) > 1 else ''} "
                f"{', '.join(f'#{i}' for i in replaced)}: re-run for the unfixed keypoints only, or confirm to overwrite",
                tuple(replaced))
        if mode == "all":
            kps, keep = [], []
        fixed_pts = np.array([kp.position for kp, kpk in zip(kps, keep) if kpk], dtype=np.float64).reshape(-1, 3)
        n_new = k - len(fixed_pts)
        s = sample_keypoints(self.part.mesh, n_new, settings, fixed_points=fixed_pts if len(fixed_pts) else None)
        new = iter(_on_surface(self._uid(), SurfacePoint(s.points[j], int(s.faces[j]), s.barycentric[j], 0.0), ORIGIN_FPS, False)
                   for j in range(n_new))
        out = [kp if kpk else next(new) for kp, kpk in zip(kps, keep)]
        out.extend(new)
        label = "FPS all" if mode == "all" else "FPS unfixed"
        return self._commit(f"{label} (K={k}, {settings.source}, seed {settings.seed})",
                            KeypointSet(tuple(out), settings))

    def load(self, state: KeypointSet, label: str = "import", saved: bool = True) -> bool:
        """Replace the keypoints (an import); undoable. ``saved``: they match files on disk."""
        try:
            check_k(state.k, f"keypoints for part '{self.part_name}'")
        except KeypointCountError as e:
            raise KeypointEditError(str(e)) from None
        fresh = KeypointSet(tuple(replace(kp, uid=self._uid()) for kp in state.keypoints), state.settings)
        changed = self._commit(label, fresh)
        if saved:
            self.saved = self.state
            self.revision += 1
        return changed

    # -- persistence (the draft) ------------------------------------------------------------

    def to_draft(self, generation: int = 0) -> dict:
        """The draft file's content; ``generation`` counts the writes of this draft file, so that a
        writer can tell that another process wrote it since it last read it (KeypointStore)."""
        return {
            "format": DRAFT_FORMAT, "version": DRAFT_VERSION, "generation": int(generation),
            "kit": self.kit_name, "part": self.part_name, "mesh_sha256": self.made_on_sha256,
            "state": self.state.to_dict(),
            "saved": None if self.saved is None else self.saved.to_dict(),
            "undo": [{"label": lbl, "state": s.to_dict()} for lbl, s in self.undo_stack],
            "redo": [{"label": lbl, "state": s.to_dict()} for lbl, s in self.redo_stack],
        }

    @classmethod
    def from_draft(cls, d: dict, kit_name: str, part: Part) -> "KeypointAnnotation":
        """ValueError naming the field (never another exception) for a draft to_draft did not write."""
        if not isinstance(d, dict):
            raise ValueError(f"a draft must be an object {{format, version, state, ...}}, got {type(d).__name__} {d!r}"[:200])
        if d.get("format") != DRAFT_FORMAT:
            raise ValueError(f"not a pvra-viz keypoint draft (field 'format' must be {DRAFT_FORMAT!r})")
        version = d.get("version")
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= DRAFT_VERSION:
            raise ValueError(f"field 'version' must be {DRAFT_VERSION} (the draft format), got {version!r}"[:200])
        draft_generation(d)
        if d.get("part") not in (None, part.name):
            raise ValueError(f"the draft is for part {d.get('part')!r}, not {part.name!r} (field 'part')")
        sha = d.get("mesh_sha256")
        if sha is not None and not isinstance(sha, str):
            raise ValueError(f"field 'mesh_sha256' must be a string or null, got {sha!r}"[:200])

        n_faces = len(part.mesh.faces)

        def state(value, where: str) -> KeypointSet:
            try:
                out = KeypointSet.from_dict(value)
            except ValueError as e:
                raise type(e)(f"field '{where}': {e}") from None
            for i, kp in enumerate(out.keypoints):
                if kp.face >= n_faces:  # an export would index the mesh with it
                    raise ValueError(f"field '{where}.keypoints[{i}].face': {kp.face} is not a face of the mesh "
                                     f"({n_faces} faces)")
            return out

        def history(name: str) -> list[tuple[str, KeypointSet]]:
            entries = d.get(name, [])
            if not isinstance(entries, list):
                raise ValueError(f"field '{name}' must be a list, got {entries!r}"[:200])
            out = []
            for i, e in enumerate(entries):
                if not isinstance(e, dict) or not isinstance(e.get("label"), str):
                    raise ValueError(f"field '{name}[{i}]' must be an object {{label, state}}, got {e!r}"[:200])
                out.append((e["label"], state(e.get("state"), f"{name}[{i}].state")))
            return out

        if "state" not in d:
            raise ValueError("field 'state' is missing")
        current = state(d["state"], "state")
        if current.k == 0 and not d.get("undo"):
            raise ValueError("field 'state' holds no keypoints")
        saved = d.get("saved")
        return cls(kit_name, part, current, undo=history("undo"), redo=history("redo"),
                   saved=None if saved is None else state(saved, "saved"), made_on_sha256=sha)


def draft_generation(d: dict) -> int:
    """The draft's write count (0 for drafts written before it was recorded); ValueError if malformed."""
    generation = d.get("generation", 0) if isinstance(d, dict) else None
    if isinstance(generation, bool) or not isinstance(generation, int) or generation < 0:
        raise ValueError(f"field 'generation' must be a whole number, 0 or more, got {generation!r}"[:200])
    return generation


def _numbers(value, n: int) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value))


def _finite3(position) -> np.ndarray:
    try:
        p = np.asarray(position, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise KeypointEditError(f"a position needs 3 numbers, got {position!r}") from None
    if not np.all(np.isfinite(p)):
        raise KeypointEditError(f"a position needs 3 finite numbers, got {position!r}")
    return p


def initial_annotation(kit_name: str, part: Part, k: int = DEFAULT_K, settings: FPSSettings | None = None) -> KeypointAnnotation:
    """A fresh annotation: K FPS keypoints with the default settings (no history, never saved)."""
    ann = KeypointAnnotation(kit_name, part, KeypointSet(settings=settings or FPSSettings()))
    ann.rerun_fps("all", k=k)
    ann.undo_stack.clear()
    return ann
