"""A pose error in the assembly's own terms: depth, lateral offset, tilt and twist about the part's
insertion axis, and the same estimate with one of them corrected (the what-if figures).

The error of an estimate is ``E = inv(T_gt) @ T_est``, a rigid motion of the part's own frame. It is
taken about the part's centre ``c`` (its bounding-box centre, moved onto its symmetry axis when it
has one, so that a symmetric equivalent of the estimate reads the same) and split along the unit
insertion axis ``a`` (:attr:`pvra_viz.kits.spec.Part.insertion_axis`)::

    E(x) = c + d + R (x - c),   d = E(c) - c,   R = R_swing @ R_twist  (R_twist about a, R_swing's axis _|_ a)

- ``depth_mm`` = a . d (signed: positive = moved along +a), ``lateral_mm`` = |d - (a . d) a|;
- ``tilt_deg`` = the angle between a and R a (the swing's angle);
- ``twist_deg`` = the twist's signed angle about a, in (-180, 180]; None when the part has a continuous
  symmetry about a (a twist is not observable there).

Under the part's discrete symmetries S (``T_est`` and ``T_est @ S`` are the same estimate), the
equivalent with the smallest rotation (for a continuous symmetry: the smallest tilt) is decomposed,
so a twist of one symmetry step reads 0 and a flipped symmetric part reads no tilt.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

COMPONENTS = ("translation", "tilt", "twist")  # what corrected_pose can remove


@dataclass(frozen=True)
class PoseErrorParts:
    """One pose error split along the insertion axis (mm and degrees)."""

    depth_mm: float
    lateral_mm: float
    tilt_deg: float
    twist_deg: float | None  # None: continuous symmetry about the axis (not observable)


@dataclass(frozen=True)
class _Split:
    E: np.ndarray          # the chosen symmetric equivalent of inv(T_gt) @ T_est (4x4)
    c: np.ndarray          # the centre (part frame, m)
    a: np.ndarray          # the insertion axis (unit)
    d: np.ndarray          # E(c) - c (m)
    R_swing: np.ndarray
    R_twist: np.ndarray
    twist_rad: float


_I3 = np.eye(3)


def _cross(u, v) -> np.ndarray:
    """u x v of two 3-vectors (np.cross costs more than the arithmetic for one pair)."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def axis_rotation(a: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about the unit axis ``a`` (right hand)."""
    x, y, z = (float(v) for v in a)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return _I3 + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def _rotation_line(S: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(point, unit direction) of the axis line of a rigid rotation S; None for no rotation."""
    from scipy.spatial.transform import Rotation

    rotvec = Rotation.from_matrix(S[:3, :3]).as_rotvec()
    if np.linalg.norm(rotvec) < 1e-9:
        return None
    u = rotvec / np.linalg.norm(rotvec)
    point = np.linalg.lstsq(np.eye(3) - S[:3, :3], S[:3, 3] - (u @ S[:3, 3]) * u, rcond=None)[0]
    return point, u


@dataclass(frozen=True)
class _PartFrame:
    """What the split needs of a part, computed once per part."""

    centre: np.ndarray
    axis: np.ndarray
    observable: bool             # the twist (no continuous symmetry about the axis)
    symmetries: np.ndarray       # (K, 4, 4), identity first


_FRAMES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _frame(part) -> _PartFrame:
    f = _FRAMES.get(part)
    if f is None:
        sym = np.stack([np.eye(4)] + [np.asarray(S, dtype=float) for S in part.symmetries_discrete])
        f = _PartFrame(error_centre(part), np.asarray(part.insertion_axis, dtype=float), twist_observable(part), sym)
        _FRAMES[part] = f
    return f


def error_centre(part) -> np.ndarray:
    """The point (part frame, m) errors are taken about: the bounding-box centre, projected onto the
    continuous symmetry's axis line (else the first discrete rotation symmetry's) where there is one."""
    c = (np.asarray(part.bbox_min, dtype=float) + np.asarray(part.bbox_max, dtype=float)) / 2.0
    line = None
    for sym in part.symmetries_continuous:
        u = np.asarray(sym.axis, dtype=float)
        line = (np.asarray(sym.offset_m, dtype=float), u / np.linalg.norm(u))
        break
    if line is None:
        for S in part.symmetries_discrete:
            line = _rotation_line(np.asarray(S, dtype=float))
            if line is not None:
                break
    if line is None:
        return c
    o, u = line
    return o + ((c - o) @ u) * u


def twist_observable(part) -> bool:
    """False when the part has a continuous symmetry about its insertion axis."""
    a = part.insertion_axis
    return not any(abs(abs(np.asarray(s.axis, float) @ a) / np.linalg.norm(s.axis) - 1.0) < 1e-9
                   for s in part.symmetries_continuous)


def _across(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to a."""
    v = _cross(a, (1.0, 0.0, 0.0) if abs(a[0]) < 0.9 else (0.0, 1.0, 0.0))
    return v / np.linalg.norm(v)


def _swing_twist(R: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R_swing, R_twist, twist angle in (-pi, pi]) with R = R_swing @ R_twist, R_twist about a.

    The swing is the smallest rotation taking a to R a (its axis is across a: the swing-twist
    split); the twist is what is left, R_swing^T R, which keeps a. For a tilt of exactly 180
    degrees the swing's axis is not unique: any axis across a is taken."""
    Ra = R @ a
    n = _cross(a, Ra)
    sin_tilt, cos_tilt = float(np.linalg.norm(n)), float(a @ Ra)
    axis = n / sin_tilt if sin_tilt > 1e-15 else _across(a)
    R_swing = axis_rotation(axis, math.atan2(sin_tilt, cos_tilt))
    R_twist = R_swing.T @ R
    u = _across(a)
    v = R_twist @ u
    twist = math.atan2(float(_cross(u, v) @ a), float(u @ v))
    return R_swing, R_twist, twist


def _tilt_rad(R: np.ndarray, a: np.ndarray) -> float:
    Ra = R @ a
    return math.atan2(float(np.linalg.norm(_cross(a, Ra))), float(a @ Ra))


def _rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))


def _split(T_gt: np.ndarray, T_est: np.ndarray, part) -> _Split:
    T_gt, T_est = np.asarray(T_gt, dtype=float), np.asarray(T_est, dtype=float)
    f = _frame(part)
    a = f.axis
    # The exact estimate (the gt oracle) gives exactly no error, not the 1e-17 that solve would leave.
    E0 = np.eye(4) if np.array_equal(T_gt, T_est) else np.linalg.solve(T_gt, T_est)
    Es = E0[None] @ f.symmetries  # every symmetric equivalent (K, 4, 4)
    Rs = Es[:, :3, :3]
    if f.observable:  # the smallest rotation: the largest trace
        k = int(np.argmax(np.trace(Rs, axis1=1, axis2=2) - 1e-12 * np.arange(len(Rs))))
    else:  # the smallest tilt: R a closest to a
        k = int(np.argmax(Rs @ a @ a - 1e-12 * np.arange(len(Rs))))
    best = Es[k]
    c = f.centre
    d = best[:3, :3] @ c + best[:3, 3] - c
    R_swing, R_twist, twist = _swing_twist(best[:3, :3], a)
    return _Split(best, c, a, d, R_swing, R_twist, twist if f.observable else 0.0)


def decompose_pose_error(T_gt: np.ndarray, T_est: np.ndarray, part) -> PoseErrorParts:
    """Depth, lateral offset, tilt and twist of ``inv(T_gt) @ T_est`` (4x4, metres, same frame) along
    ``part``'s insertion axis, about its centre (see the module docstring)."""
    return _parts(_split(T_gt, T_est, part), _frame(part).observable)


def _parts(s: _Split, observable: bool) -> PoseErrorParts:
    depth = float(s.a @ s.d)
    lateral = float(np.linalg.norm(s.d - depth * s.a))
    tilt = math.degrees(_tilt_rad(s.E[:3, :3], s.a))
    return PoseErrorParts(depth * 1000.0, lateral * 1000.0, tilt, math.degrees(s.twist_rad) if observable else None)


def decompose_and_correct(T_gt: np.ndarray, T_est: np.ndarray, part) -> tuple[PoseErrorParts, dict[str, np.ndarray]]:
    """:func:`decompose_pose_error` and :func:`corrected_pose` for every component, from one split."""
    s = _split(T_gt, T_est, part)
    return _parts(s, _frame(part).observable), {c: _corrected(T_gt, s, c) for c in COMPONENTS}


def perturbed_pose(T_gt: np.ndarray, part, depth_mm: float = 0.0, lateral_mm: float = 0.0,
                   lateral_direction: np.ndarray | None = None, tilt_deg: float = 0.0,
                   tilt_direction: np.ndarray | None = None, twist_deg: float = 0.0) -> np.ndarray:
    """``T_gt`` moved in the part's frame by a known depth, lateral offset, tilt and twist about its
    centre (the inverse of :func:`decompose_pose_error`; for tests and synthetic errors).
    ``lateral_direction`` / ``tilt_direction``: a direction across the axis (the swing's axis), any
    component along the axis is removed (default: the first of x, y not parallel to the axis)."""
    a = np.asarray(part.insertion_axis, dtype=float)

    def across(v) -> np.ndarray:
        if v is None:
            v = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        v = np.asarray(v, dtype=float) - (np.asarray(v, dtype=float) @ a) * a
        return v / np.linalg.norm(v)

    R = axis_rotation(across(tilt_direction), math.radians(tilt_deg)) @ axis_rotation(a, math.radians(twist_deg))
    c = error_centre(part)
    d = (depth_mm * a + lateral_mm * across(lateral_direction)) / 1000.0
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = c + d - R @ c
    return np.asarray(T_gt, dtype=float) @ E


def corrected_pose(T_gt: np.ndarray, T_est: np.ndarray, part, remove: str) -> np.ndarray:
    """The estimate with one error component replaced by the ground truth's: ``remove`` is
    'translation' (the centre put where it belongs, rotation kept), 'tilt' (the swing undone) or
    'twist' (the twist about the axis undone; the estimate itself under a continuous symmetry)."""
    if remove not in COMPONENTS:
        raise ValueError(f"unknown error component {remove!r} (choose from {', '.join(COMPONENTS)})")
    return _corrected(T_gt, _split(T_gt, T_est, part), remove)


def _corrected(T_gt: np.ndarray, s: _Split, remove: str) -> np.ndarray:
    R = s.E[:3, :3]
    d = s.d
    if remove == "translation":
        d = np.zeros(3)
    elif remove == "tilt":
        R = s.R_twist
    else:
        R = s.R_swing
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = s.c + d - R @ s.c
    return np.asarray(T_gt, dtype=float) @ E
