"""Assembly-aware placement: once the base of a step is placed, the parts assembled before the
step stand on it at the kit's relations; they are snapped as one rigid group (their union, a
model of its own) and then each by a small correction. Only the step's target is placed freely.

The group is one body because it is one in the cell: the parts assembled already do not move
against each other, so fitting them together uses every one's points for the pose of all (a
cover seen only at its rim still pins the housing under it). The per-part corrections are bounded
(``part_max_move`` x the part's d): what they fix is a real part's slack, not a wrong step.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import trimesh

from pvra_viz import geometry
from pvra_viz.annotation.snap import SnapResult, Snapper, SnapSettings
from pvra_viz.kits.spec import ContinuousSymmetry, Part


@dataclass
class GroupSnap:
    poses: dict[str, np.ndarray]     # every part assembled at the step (the base included) -> its pose
    group: SnapResult                # the snap of the group as one body
    corrections: dict[str, SnapResult]


def placed_on_base(kit, step: int, T_cam_base: np.ndarray) -> dict[str, np.ndarray]:
    """The pose of every part assembled at ``step`` (before its target goes on; the base included)
    from the base's pose and the kit's assembled relations."""
    st = kit.step(step)
    base = kit.parts[st.base]
    T_cam_root = np.asarray(T_cam_base, float) @ geometry.invert_T(base.T_root_part)
    return {name: T_cam_root @ kit.parts[name].T_root_part for name in st.assembled}


_GROUPS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # kit -> {step: its group Part}


def group_part(kit, step: int) -> Part:
    """The parts assembled at ``step`` as one Part in the base's frame (cached per kit and step).
    Its symmetry: a continuous one where every member has one about the same axis (the Nema17
    stack about its shaft), else none."""
    cached = _GROUPS.setdefault(kit, {})
    if step in cached:
        return cached[step]
    st = kit.step(step)
    base = kit.parts[st.base]
    T_base_root = geometry.invert_T(base.T_root_part)
    meshes, axes = [], []
    for name in st.assembled:
        part = kit.parts[name]
        T_base_part = T_base_root @ part.T_root_part
        mesh = part.mesh.copy()
        mesh.apply_transform(T_base_part)
        meshes.append(mesh)
        if part.symmetries_continuous:
            s = part.symmetries_continuous[0]
            axis = T_base_part[:3, :3] @ (np.asarray(s.axis, float) / np.linalg.norm(s.axis))
            axes.append((axis, geometry.transform_points(T_base_part, np.asarray(s.offset_m, float)[None])[0]))
        else:
            axes.append(None)
    symmetric = all(a is not None for a in axes) and all(
        abs(abs(a[0] @ axes[0][0]) - 1) < 1e-6 and np.linalg.norm(np.cross(a[1] - axes[0][1], axes[0][0])) < 1e-4
        for a in axes)
    group = Part(name=f"{kit.name}:assembled@{step}", mesh=trimesh.util.concatenate(meshes),
                 symmetries_continuous=[ContinuousSymmetry(axes[0][0], axes[0][1])] if symmetric else [])
    cached[step] = group
    return group


class _GroupKit:
    """The sample's kit with the group as one more part (the snapper looks parts up by name)."""

    def __init__(self, kit, group: Part) -> None:
        self._kit, self.parts = kit, {**kit.parts, group.name: group}

    def __getattr__(self, name):
        return getattr(self._kit, name)


class _GroupSample:
    def __init__(self, sample, kit) -> None:
        self._sample, self.kit = sample, kit

    def __getattr__(self, name):
        return getattr(self._sample, name)


def snap_assembled(snapper: Snapper, sample, step: int, T_cam_base: np.ndarray,
                   part_max_move: float = 0.05) -> GroupSnap:
    """Place the step's assembled parts on the base at ``T_cam_base``, snap them as one body, then
    each within ``part_max_move`` x its d."""
    kit = sample.kit
    group = group_part(kit, step)
    grouped = _GroupSample(sample, _GroupKit(kit, group))
    result = snapper.snap(grouped, group.name, T_cam_base)
    poses = placed_on_base(kit, step, result.T_cam_part)
    fine = Snapper(SnapSettings(near_m=0.0, near_d=0.08, max_move=part_max_move, max_move_m=0.0))
    fine.refiner = snapper.refiner  # the model samples already built
    corrections = {}
    for name, T in poses.items():
        corrections[name] = fine.snap(sample, name, T, search=False)  # a correction, not a search
        poses[name] = corrections[name].T_cam_part
    return GroupSnap(poses, result, corrections)
