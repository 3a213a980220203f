"""Training targets: the kit's keypoints, symmetry-equivalent keypoint sets, per-point offsets.

Offsets follow PVN3D: ``offset = point - keypoint`` (a vote is ``point - offset``), divided by
the target's diameter d (``ModelConfig.offset_normalisation = "target_diameter"``) so every part's
offsets have the same scale.

A symmetric part makes keypoint targets ambiguous: two views that look the same ask for
different keypoints. Two ways out (``ModelConfig.offset_targets``):

- ``"symmetric_min"`` (default): every symmetry-equivalent keypoint set is a correct answer
  (:func:`equivalent_keypoints`); the loss takes, per view, the minimum over them, so a
  prediction is never punished for choosing another equivalent pose, and the network is free to
  put its own choice's seams where they cost least. MSSD minimises over the same set.
- ``"canonical"`` (the first demo checkpoint's): one equivalent per view, the one whose x-axis,
  seen in the image, points closest to the image's +x (:func:`canonical_pose`). Its targets jump
  at the ties between equivalents, and an L1 loss averages across the jump.

The assembled pose is seen through the base: two views of the base that look the same (the base's
own symmetry) ask for assembled targets that differ by the base's symmetry, not the target's. So
its equivalents are ``T_cam_base @ S_base @ T_base_target @ S_target`` and its canonical pose is
the base's canonical pose carried to the target (:func:`assembled_canonical_pose`).
"""

from __future__ import annotations

import hashlib
import math
import warnings
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvra_viz.kits.spec import Kit


class KeypointsMissingError(FileNotFoundError):
    pass


@dataclass
class KitKeypoints:
    """The K model keypoints (metres, part frame) of every part, and where they came from."""

    k: int
    points: dict[str, np.ndarray]        # part -> (K, 3)
    file_sha256: dict[str, str]          # part -> sha256 of the farthest file read
    mesh_sha256: dict[str, str | None]   # part -> the mesh hash keypoints.json records
    warnings: list[str]

    def to_config(self) -> dict:
        return {"k": self.k, "points": {p: v.tolist() for p, v in self.points.items()},
                "file_sha256": dict(self.file_sha256), "mesh_sha256": dict(self.mesh_sha256)}

    @classmethod
    def from_config(cls, d: dict) -> "KitKeypoints":
        return cls(int(d["k"]), {p: np.asarray(v, np.float64) for p, v in d["points"].items()},
                   dict(d.get("file_sha256", {})), dict(d.get("mesh_sha256", {})), [])


def load_kit_keypoints(kit: Kit, annotations_root: str | Path, k: int = 8) -> KitKeypoints:
    """Read ``<root>/<kit>/<part>/farthest_<K>.txt`` for every part of the kit.

    Missing files: an error that says how to make them. A ``keypoints.json`` that records another
    mesh than the kit's: a warning (returned, and issued with :mod:`warnings`).
    """
    from pvra_viz.keypoints.files import KeypointFileError, annotation_dir, read_export

    points, file_sha, mesh_sha, notes = {}, {}, {}, []
    for name, part in kit.parts.items():
        folder = annotation_dir(annotations_root, kit.name, name)
        try:
            imported = read_export(folder, part, k)
        except KeypointFileError as e:
            raise KeypointsMissingError(
                f"no {k} keypoints for part {name!r} of kit {kit.name!r} in {folder} ({e}); make them with "
                f"`pvra-viz keypoints --kit <the kit> --k {k} --out {annotations_root}` or in the app's Keypoints view") from e
        pts = imported.state.points
        if len(pts) != k:
            raise KeypointsMissingError(f"{imported.source}: {len(pts)} keypoints, expected K = {k}")
        points[name] = pts
        file_sha[name] = hashlib.sha256(Path(imported.source).read_bytes()).hexdigest()
        mesh_sha[name] = imported.mesh_sha256  # the geometry hash (either name in keypoints.json)
        for w in imported.warnings:
            notes.append(w)
            warnings.warn(w, stacklevel=2)
    return KitKeypoints(k, points, file_sha, mesh_sha, notes)


def canonical_pose(T_cam_part: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """Among ``T_cam_part @ S`` for the part's symmetry transforms S (S, 4, 4; identity included),
    the one whose x-axis projected onto the image plane is closest in angle to the image's +x."""
    if len(symmetries) <= 1:
        return np.asarray(T_cam_part, np.float64)
    cands = np.einsum("ij,sjk->sik", np.asarray(T_cam_part, np.float64), symmetries)
    x = cands[:, :3, 0]
    score = x[:, 0] / (np.hypot(x[:, 0], x[:, 1]) + 1e-12)
    # Ties (exactly equal angles) would flip with rounding: prefer the lowest index within 1e-9.
    best = int(np.flatnonzero(score >= score.max() - 1e-9)[0])
    return cands[best]


# Symmetry groups per (kit, part, continuous step): computed once per kit object. A weak
# reference to the kit checks the entry (Python reuses ids of collected objects).
_SYMMETRY_CACHE: dict[tuple[int, str, float], tuple[weakref.ref, np.ndarray]] = {}

# Continuous symmetries are discretised this finely for the training targets (10 degrees: the
# nearest equivalent is at most 5 degrees away, and the loss's minimum stays cheap).
CONTINUOUS_STEP_DEG = 10.0


def part_symmetries(kit: Kit, part: str, continuous_step_deg: float | None = None) -> np.ndarray:
    """(S, 4, 4) symmetry transforms of ``part`` (identity first): discrete ones exactly, a
    continuous one in steps of ``continuous_step_deg`` (default: the metrics' 0.01 rad)."""
    step = 0.0 if continuous_step_deg is None else float(continuous_step_deg)
    key = (id(kit), part, step)
    entry = _SYMMETRY_CACHE.get(key)
    if entry is None or entry[0]() is not kit:
        p = kit.parts[part]
        S = p.symmetry_transforms() if step == 0.0 else p.symmetry_transforms(max_step_rad=math.radians(step) / 2)
        entry = (weakref.ref(kit), S)
        _SYMMETRY_CACHE[key] = entry
    return entry[1]


def assembled_canonical_pose(kit: Kit, target: str, base: str, T_cam_base: np.ndarray) -> np.ndarray:
    """The canonical assembled pose of ``target``: the base's canonical pose (under the base's
    symmetry group) carried to the target by the kit's ``T_base_target``."""
    S_base = part_symmetries(kit, base)
    return canonical_pose(T_cam_base, S_base) @ kit.T_base_target(target)


def _unique_sets(sets: np.ndarray, tol_m: float = 1e-6) -> np.ndarray:
    """``sets`` (G, K, 3) without repeats (equal within ``tol_m``), first occurrences kept in order."""
    keys = np.round(sets.reshape(len(sets), -1) / tol_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return sets[np.sort(first)]


def equivalent_keypoints(kit: Kit, keypoints: KitKeypoints, target: str, base: str, T_cam_target: np.ndarray,
                         T_cam_base: np.ndarray, continuous_step_deg: float = CONTINUOUS_STEP_DEG
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Every correct keypoint set, camera frame, metres: (G, K, 3) of the target at its current
    pose (``T_cam_target @ S_target``) and (G', K, 3) at its assembled pose
    (``T_cam_base @ S_base @ T_base_target @ S_target``), each without repeats, the
    identity's first."""
    kp = keypoints.points[target]
    S_t = part_symmetries(kit, target, continuous_step_deg)
    S_b = part_symmetries(kit, base, continuous_step_deg)
    T_cur = np.einsum("ij,sjk->sik", np.asarray(T_cam_target, np.float64), S_t)
    T_base_eq = np.einsum("ij,sjk->sik", np.asarray(T_cam_base, np.float64), S_b) @ kit.T_base_target(target)
    T_asm = np.einsum("bij,sjk->bsik", T_base_eq, S_t).reshape(-1, 4, 4)
    def sets(T):
        return np.einsum("kj,sij->ski", kp, T[:, :3, :3]) + T[:, None, :3, 3]
    return _unique_sets(sets(T_cur)), _unique_sets(sets(T_asm))


def keypoint_targets(kit: Kit, keypoints: KitKeypoints, target: str, T_cam_target: np.ndarray,
                     T_cam_base: np.ndarray, base: str) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) keypoints of the target at its canonical current pose (the target's group) and at
    its canonical assembled pose (the base's group, :func:`assembled_canonical_pose`), camera
    frame, metres."""
    kp = keypoints.points[target]
    Tc = canonical_pose(T_cam_target, part_symmetries(kit, target))
    Ta = assembled_canonical_pose(kit, target, base, T_cam_base)
    return kp @ Tc[:3, :3].T + Tc[:3, 3], kp @ Ta[:3, :3].T + Ta[:3, 3]
