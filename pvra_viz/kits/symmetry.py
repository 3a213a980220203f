"""A part's rotational symmetry as an axis and an order, from the kit's declared symmetries.

The kit declares symmetries as bop_toolkit does (continuous: an axis and a point on it;
discrete: 4x4 transforms). Refinement searches one period about the axis and the network's twist
code (``models/twist.py``) measures the angle about it; both need the axis, a point on it and the
order n, which this module derives.
"""

from __future__ import annotations

import math

import numpy as np


def symmetry_axis(part) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(axis, a point on it (m), order n) of the part's rotational symmetry in the part frame:
    n = 0 for a continuous symmetry, n >= 2 for an n-fold one (the smallest declared rotation
    angle sets n); None without symmetry."""
    if part.symmetries_continuous:
        s = part.symmetries_continuous[0]
        return np.asarray(s.axis, float) / np.linalg.norm(s.axis), np.asarray(s.offset_m, float), 0
    best = None
    for S in part.symmetries_discrete:
        R, t = np.asarray(S, float)[:3, :3], np.asarray(S, float)[:3, 3]
        angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
        if angle < 1e-6:
            continue
        w, v = np.linalg.eig(R)
        axis = np.real(v[:, np.argmin(np.abs(w - 1))])
        point = np.linalg.lstsq(np.eye(3) - R, t, rcond=None)[0]
        if best is None or angle < best[0]:
            best = (angle, axis / np.linalg.norm(axis), point)
    if best is None:
        return None
    return best[1], best[2], max(2, int(round(2 * math.pi / best[0])))
