"""Quality checks of a keypoint set, shown live beside the list in the Keypoints panel.

None of them forbids anything: each returns a message that says what is wrong and why it
matters for PVN3D/PVRA (mean-shift voting per keypoint, then a least-squares rigid fit of the
model keypoints to the voted ones). Keypoints are numbered from 0, as in farthest.txt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Defaults, relative to the part's diameter where a length is involved.
MIN_DISTANCE_RATIO = 0.05  # two keypoints closer than 5 % of the diameter
SURFACE_TOL_M = 1e-5  # 0.01 mm: farther than this from the mesh is "off the surface"
FLAT_RATIO = 0.05  # second (third) principal spread below 5 % of the first: collinear (coplanar)
SYMMETRY_TOL_RATIO = 0.01  # moves by more than 1 % of the diameter under a symmetry


@dataclass(frozen=True)
class Check:
    kind: str  # "too_few", "too_close", "off_surface", "collinear", "coplanar", "symmetry"
    indices: tuple[int, ...]
    message: str
    severity: str = "warning"  # "warning" or "note" (allowed, but worth knowing)


def _fmt(indices) -> str:
    return ", ".join(f"#{i}" for i in indices)


def check_keypoints(points: np.ndarray, diameter_m: float, *, surface_distances: np.ndarray | None = None,
                    symmetry_transforms: np.ndarray | None = None,
                    min_distance_ratio: float = MIN_DISTANCE_RATIO, surface_tol_m: float = SURFACE_TOL_M,
                    flat_ratio: float = FLAT_RATIO, symmetry_tol_ratio: float = SYMMETRY_TOL_RATIO) -> list[Check]:
    """All checks of (K, 3) keypoints (metres, part frame).

    ``surface_distances`` (K,) are the distances to the mesh (see MeshSurface.distance);
    ``symmetry_transforms`` (S, 4, 4) the part's symmetries (identity included or not).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    k = len(p)
    d = float(diameter_m) if diameter_m and diameter_m > 0 else 1.0
    out: list[Check] = []
    if k < 3:
        out.append(Check("too_few", tuple(range(k)),
                         f"only {k} keypoint{'s' if k != 1 else ''}: a rigid fit needs at least 3 that are not collinear"))

    if k >= 2:
        diff = p[:, None] - p[None]
        dist = np.linalg.norm(diff, axis=2)
        iu = np.triu_indices(k, 1)
        close = dist[iu] < min_distance_ratio * d
        for i, j in zip(iu[0][close], iu[1][close]):
            out.append(Check("too_close", (int(i), int(j)),
                             f"#{i} and #{j} are {dist[i, j] * 1000:.2f} mm apart (< {min_distance_ratio:.0%} of the "
                             f"diameter, {min_distance_ratio * d * 1000:.2f} mm): their votes blur into one another"))

    if surface_distances is not None and k:
        sd = np.asarray(surface_distances, dtype=np.float64).reshape(-1)
        off = np.where(sd > surface_tol_m)[0]
        if len(off):
            worst = ", ".join(f"#{i} {sd[i] * 1000:.3f} mm" for i in off)
            out.append(Check("off_surface", tuple(int(i) for i in off),
                             f"off the surface (more than {surface_tol_m * 1000:g} mm from the mesh): {worst}"))

    if k >= 3:
        s = np.linalg.svd(p - p.mean(0), compute_uv=False)
        s = np.concatenate([s, np.zeros(3 - len(s))])
        if s[0] > 0 and s[1] / s[0] < flat_ratio:
            out.append(Check("collinear", tuple(range(k)),
                             f"the keypoints are nearly collinear (spread across the line {s[1] / s[0]:.1%} of along it): "
                             "rotation about that line is undetermined by the least-squares fit"))
        elif k >= 4 and s[0] > 0 and s[2] / s[0] < flat_ratio:
            out.append(Check("coplanar", tuple(range(k)),
                             f"the keypoints are nearly coplanar (out-of-plane spread {s[2] / s[0]:.1%} of the in-plane "
                             "spread): the fit tilts easily with noise in the voted keypoints; prefer points off that plane"))

    if symmetry_transforms is not None and k and len(symmetry_transforms):
        S = np.asarray(symmetry_transforms, dtype=np.float64).reshape(-1, 4, 4)
        moved = np.einsum("sij,kj->ski", S[:, :3, :3], p) + S[:, None, :3, 3]
        shift = np.linalg.norm(moved - p[None], axis=2).max(0)  # (K,) largest displacement
        amb = np.where(shift > symmetry_tol_ratio * d)[0]
        if len(amb):
            out.append(Check("symmetry", tuple(int(i) for i in amb),
                             f"{_fmt(amb)} move under the part's declared symmetry (by up to {shift[amb].max() * 1000:.1f} mm): "
                             "their offset targets are ambiguous across symmetric views. Allowed; keypoints on the "
                             "symmetry axis avoid it", severity="note"))
    return out
