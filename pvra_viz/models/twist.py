"""The twist code: an n-fold symmetric part's angle about its axis as ``(cos n phi, sin n phi)``.

Keypoint offsets carry a symmetric part's twist only implicitly, and the measured demo networks
learned none for the small parts (issue 16). The twist code asks for it directly, per target
point, in a form with no ties: turning the part by one symmetry step (2 pi / n) turns ``n phi``
by 2 pi, so every equivalent pose has the same code, and the code is continuous in the pose.

The angle phi of a pose ``T_cam_part`` (part frame: axis ``a`` through point ``p``, order n):

- the axis in the camera frame is ``a_c = R a``;
- the reference direction is the image's +x made perpendicular to ``a_c`` (``e``), with
  ``f = a_c x e``: what the camera sees, so the network can read phi from the view;
- phi is the angle, in the (e, f) plane, of the part's reference direction ``u`` (its x-axis
  made perpendicular to ``a``) carried into the camera (``R u``).

The reference is undefined when the axis points along the image's x; such views (the axis within
``DEGENERATE_DEG`` of it) get no twist target and keep the keypoints' twist at inference.
Parts with a continuous symmetry (the angle is not observable) or none (the keypoints fix it)
have no code either.
"""

from __future__ import annotations

import math

import numpy as np

from pvra_viz.geometry import rotation_about_axis
from pvra_viz.kits.symmetry import symmetry_axis

DEGENERATE_DEG = 15.0
_IMAGE_X = np.array([1.0, 0.0, 0.0])


def twist_symmetry(part) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(axis, point on it (m), n) of the part when it has a twist code (n-fold, n >= 2), else None."""
    sym = symmetry_axis(part)
    return sym if sym is not None and sym[2] >= 2 else None


def _part_reference(axis: np.ndarray) -> np.ndarray:
    """The part frame's x (its y if x is the axis) made perpendicular to ``axis``, unit."""
    for v in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        u = v - (v @ axis) * axis
        if np.linalg.norm(u) > 0.5:
            return u / np.linalg.norm(u)
    raise AssertionError("unreachable: x or y is far from any unit axis")


def _camera_reference(axis_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(e, f): the image's +x perpendicular to ``axis_cam`` and ``axis_cam x e``; None when the axis
    is within DEGENERATE_DEG of the image's x."""
    if abs(float(axis_cam @ _IMAGE_X)) > math.cos(math.radians(DEGENERATE_DEG)):
        return None
    e = _IMAGE_X - (axis_cam @ _IMAGE_X) * axis_cam
    e /= np.linalg.norm(e)
    return e, np.cross(axis_cam, e)


def twist_angle(R_cam_part: np.ndarray, axis: np.ndarray) -> float | None:
    """phi (radians, in (-pi, pi]) of the rotation ``R_cam_part`` about the part-frame ``axis``;
    None where the reference is degenerate."""
    R = np.asarray(R_cam_part, np.float64)
    ref = _camera_reference(R @ axis)
    if ref is None:
        return None
    u_c = R @ _part_reference(axis)
    return math.atan2(float(u_c @ ref[1]), float(u_c @ ref[0]))


def twist_code(part, T_cam_part: np.ndarray) -> tuple[np.ndarray, float]:
    """The training target of a view: ``((cos n phi, sin n phi), weight)``; weight 0 (and a zero
    code) where the part has no twist code or the view's reference is degenerate."""
    sym = twist_symmetry(part)
    if sym is None:
        return np.zeros(2, np.float32), 0.0
    axis, _, n = sym
    phi = twist_angle(np.asarray(T_cam_part)[:3, :3], axis)
    if phi is None:
        return np.zeros(2, np.float32), 0.0
    return np.array([math.cos(n * phi), math.sin(n * phi)], np.float32), 1.0


def apply_twist(part, T_cam_part: np.ndarray, code: np.ndarray) -> tuple[np.ndarray, dict]:
    """``T_cam_part`` turned about the part's axis (through its axis point, which stays put) to the
    twist that ``code`` (cos n phi, sin n phi) says, at the equivalent nearest the given pose.
    Returns (pose, info); the pose is the given one where the part has no twist code or the
    reference is degenerate (``info["applied"]`` False, with the reason)."""
    T = np.asarray(T_cam_part, np.float64)
    sym = twist_symmetry(part)
    if sym is None:
        return T, {"applied": False, "reason": "the part has no n-fold symmetry"}
    axis, point, n = sym
    phi_now = twist_angle(T[:3, :3], axis)
    if phi_now is None:
        return T, {"applied": False, "reason": "the axis points along the image's x"}
    period = 2 * math.pi / n
    phi_code = math.atan2(float(code[1]), float(code[0])) / n
    delta = (phi_code - phi_now + period / 2) % period - period / 2   # nearest equivalent
    # A turn about the part's own axis through its axis point: in the camera, the same turn about
    # the axis as seen there, with the axis point kept where it was.
    out = T @ rotation_about_axis(axis, delta, point)
    return out, {"applied": True, "turn_deg": math.degrees(delta)}
