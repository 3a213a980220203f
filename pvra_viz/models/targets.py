"""Training targets: the kit's keypoints, symmetry canonicalisation, per-point offsets.

Offsets follow PVN3D: ``offset = point - keypoint`` (a vote is ``point - offset``), divided by
the target's diameter d (``ModelConfig.offset_normalisation = "target_diameter"``) so every part's
offsets have the same scale.

A symmetric part makes keypoint targets ambiguous: two views that look the same would ask for
different offsets. So the pose is first replaced by its symmetry-equivalent whose x-axis, seen
in the image, points closest to the image's +x (:func:`canonical_pose`): the target becomes a
function of the view. MSSD does not see the choice (it minimises over the same symmetries).
"""

from __future__ import annotations

import hashlib
import warnings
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
        mesh_sha[name] = (imported.meta or {}).get("mesh", {}).get("sha256")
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


_SYMMETRY_CACHE: dict[tuple[int, str], np.ndarray] = {}


def part_symmetries(kit: Kit, part: str) -> np.ndarray:
    key = (id(kit), part)
    if key not in _SYMMETRY_CACHE:
        _SYMMETRY_CACHE[key] = kit.parts[part].symmetry_transforms()
    return _SYMMETRY_CACHE[key]


def keypoint_targets(kit: Kit, keypoints: KitKeypoints, target: str, T_cam_target: np.ndarray,
                     T_cam_assembled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) keypoints of the target at its canonical current pose and at its canonical
    assembled pose, camera frame, metres."""
    S = part_symmetries(kit, target)
    kp = keypoints.points[target]
    out = []
    for T in (T_cam_target, T_cam_assembled):
        Tc = canonical_pose(T, S)
        out.append(kp @ Tc[:3, :3].T + Tc[:3, 3])
    return out[0], out[1]
