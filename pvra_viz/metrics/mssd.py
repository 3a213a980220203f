"""MSSD, BOP's Maximum Symmetry-aware Surface Distance, exact over continuous symmetries.

``MSSD(T_est, T_gt) = min over symmetries S of max over model vertices x of ||T_est x - T_gt S x||``

The symmetries are the part's declared ones, combined as bop_toolkit combines them:
``S = C(theta) @ D`` for every discrete symmetry D (the identity included) and every angle theta
of the (first) continuous symmetry C, a rotation about ``axis`` through ``offset``.

bop_toolkit discretises theta into 315 steps. Here the minimum over theta is exact: with
``Delta = T_gt^-1 T_est``, ``p = Delta x``, ``y = D x`` (model frame) and ``p' = p - o``,
``q = y - o``, the squared distance of one vertex is a sinusoid in theta::

    f_x(theta) = ||p' - R_a(theta) q||^2 = A + B cos(theta) + C sin(theta)
    A = |p'|^2 + |q|^2 - 2 (a.p')(a.q),  B = -2 (p'.q - (a.p')(a.q)),  C = -2 p'.(a x q)

and the max over vertices is the upper envelope F of these sinusoids. Its minimum is found by a
certified branch and bound: F on a coarse grid gives an upper bound; each grid interval gets a
lower bound (the exact minimum over the interval of the sinusoid of the vertex that is the max at
either end: the envelope is never below any of its members); intervals that cannot beat the best
value are dropped, and each remaining one is solved exactly by an exchange method: the minimax of
a small active set of sinusoids is found in closed form (its minimum is at an interval end, at the
minimum of one sinusoid, or where two cross), then the vertex that is highest there joins the set,
until the highest vertex is already in it. That value is the envelope's exact minimum over the
interval (up to floating point), so the result is never above bop_toolkit's discretised value,
and a pose that is a declared symmetry gives 0.

Only the convex-hull vertices are used: ``x -> ||Delta x - S x||`` is a convex function of x (a
norm of an affine map), and the maximum of a convex function over a convex set is attained at one
of its extreme points, so the max over all vertices equals the max over the hull's vertices,
exactly; real parts have 10-50 times fewer hull vertices than vertices.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numpy as np

GRID_STEPS = 64  # coarse grid of the branch and bound (speed only: the result does not depend on it)
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class MssdGeometry:
    """What MSSD needs of a part, computed once per part: the points (hull vertices), the discrete
    symmetries with the identity first, and the continuous axis if any (metres, part frame)."""

    points: np.ndarray  # (N, 3)
    discrete: np.ndarray  # (K, 4, 4), identity first
    axis: np.ndarray | None  # (3,) unit
    offset: np.ndarray | None  # (3,)
    n_vertices: int  # of the mesh (for reports and benchmarks)


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """The convex-hull vertices of a point set (all points when the hull is degenerate)."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, dtype=float)
    try:
        return v[np.sort(ConvexHull(v).vertices)]
    except Exception:  # flat or fewer than 4 points: every vertex counts
        return v


def make_geometry(vertices: np.ndarray, symmetries_discrete=(), symmetries_continuous=(), use_hull: bool = True,
                  merge_redundant: bool = True) -> MssdGeometry:
    """MssdGeometry of raw vertices and BOP-style symmetries (4x4 matrices in metres, and objects
    with ``axis`` and ``offset_m``; as bop_toolkit, only the first continuous symmetry counts).

    With a continuous symmetry, two discrete ones D, D' that differ by a rotation about its axis
    (``D' D^-1`` fixes the axis line, e.g. a gear's 12-fold symmetry under a declared continuous
    one) give the same set ``{C(theta) D}``: ``merge_redundant`` keeps one of them (exact, and
    K times less work)."""
    vertices = np.asarray(vertices, dtype=float)
    points = hull_points(vertices) if use_hull else vertices
    axis = offset = None
    for sym in symmetries_continuous:
        axis = np.asarray(sym.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.offset_m, dtype=float)
        break  # BOP: one continuous axis (two would be every rotation)
    discrete = [np.eye(4)]
    for S in symmetries_discrete:
        S = np.asarray(S, dtype=float)
        if axis is None or not merge_redundant or not any(_about_axis(S @ np.linalg.inv(D), axis, offset) for D in discrete):
            discrete.append(S)
    return MssdGeometry(points, np.stack(discrete), axis, offset, len(vertices))


def _about_axis(E: np.ndarray, axis: np.ndarray, offset: np.ndarray, tol: float = 1e-9) -> bool:
    """True when the rigid transform E is a rotation about the line through ``offset`` along ``axis``
    (it leaves two points of the line where they are)."""
    line = np.stack([offset, offset + axis])
    return bool(np.abs(line @ E[:3, :3].T + E[:3, 3] - line).max() <= tol)


def part_geometry(part) -> MssdGeometry:
    """The cached MssdGeometry of a kit Part (hull vertices of its mesh, its declared symmetries)."""
    geom = _CACHE.get(part)
    if geom is None:
        geom = make_geometry(part.mesh.vertices, part.symmetries_discrete, part.symmetries_continuous)
        _CACHE[part] = geom
    return geom


def mssd_m(part_or_geometry, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """MSSD in metres of an estimated pose against the ground truth (4x4, metres, same frame)."""
    T_est, T_gt = np.asarray(T_est, dtype=float), np.asarray(T_gt, dtype=float)
    if np.array_equal(T_est, T_gt):
        return 0.0  # exactly, not the 1e-17 m that rounding in T_gt^-1 T_est would leave
    geom = part_or_geometry if isinstance(part_or_geometry, MssdGeometry) else part_geometry(part_or_geometry)
    delta = np.linalg.solve(T_gt, T_est)  # T_gt^-1 T_est
    return math.sqrt(max(_mssd_squared(geom, delta), 0.0))


def mssd_many_m(part_or_geometry, T_ests: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """:func:`mssd_m` of several estimates against one ground truth, (M,) metres: one vectorised
    pass when the part has only discrete symmetries (the what-if errors: 3 corrected estimates)."""
    T_ests = np.asarray(T_ests, dtype=float).reshape(-1, 4, 4)
    T_gt = np.asarray(T_gt, dtype=float)
    geom = part_or_geometry if isinstance(part_or_geometry, MssdGeometry) else part_geometry(part_or_geometry)
    if geom.axis is not None or len(T_ests) < 2:
        return np.array([mssd_m(geom, T, T_gt) for T in T_ests])
    deltas = np.linalg.solve(T_gt[None], T_ests)  # T_gt^-1 T_est, (M, 4, 4)
    x = geom.points
    p = np.einsum("mij,nj->mni", deltas[:, :3, :3], x) + deltas[:, None, :3, 3]  # (M, N, 3)
    y = np.einsum("kij,nj->kni", geom.discrete[:, :3, :3], x) + geom.discrete[:, None, :3, 3]  # (K, N, 3)
    diff = p[:, None] - y[None]  # (M, K, N, 3)
    sq = np.einsum("mkni,mkni->mkn", diff, diff).max(axis=2).min(axis=1)
    out = np.sqrt(np.maximum(sq, 0.0))
    out[np.all(T_ests == T_gt[None], axis=(1, 2))] = 0.0  # exactly, as mssd_m
    return out


def mssd_mm(part_or_geometry, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """MSSD in millimetres (see :func:`mssd_m`)."""
    return mssd_m(part_or_geometry, T_est, T_gt) * 1000.0


def mssd_discretised_m(part, T_est: np.ndarray, T_gt: np.ndarray, max_step_rad: float = 0.01) -> float:
    """bop_toolkit's MSSD: every vertex, the continuous symmetry in ceil(pi / max_step_rad) steps
    (``Part.symmetry_transforms``), one pass per symmetry as bop_toolkit's ``mssd``. The reference
    of the tests and the benchmark."""
    pts = np.asarray(part.mesh.vertices, dtype=float)
    pts_est = pts @ T_est[:3, :3].T + T_est[:3, 3]
    best = math.inf
    for S in part.symmetry_transforms(max_step_rad):
        T = T_gt @ S
        e = float(np.linalg.norm(pts_est - (pts @ T[:3, :3].T + T[:3, 3]), axis=1).max())
        best = min(best, e)
    return best


# ---------------------------------------------------------------------------------------------
# The exact minimum over a continuous symmetry


def _mssd_squared(geom: MssdGeometry, delta: np.ndarray) -> float:
    x = geom.points
    p = x @ delta[:3, :3].T + delta[:3, 3]  # (N, 3)
    y = np.einsum("kij,nj->kni", geom.discrete[:, :3, :3], x) + geom.discrete[:, None, :3, 3]  # (K, N, 3)
    if geom.axis is None:
        return float(np.einsum("kni,kni->kn", p - y, p - y).max(axis=1).min())
    a, o = geom.axis, geom.offset
    pp = p - o
    q = y - o
    ap = pp @ a  # (N,)
    aq = q @ a  # (K, N)
    A = np.einsum("ni,ni->n", pp, pp)[None] + np.einsum("kni,kni->kn", q, q) - 2.0 * ap[None] * aq
    B = -2.0 * (np.einsum("ni,kni->kn", pp, q) - ap[None] * aq)
    a_cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])  # a x v = a_cross @ v
    C = -2.0 * np.einsum("ni,kni->kn", pp, q @ a_cross.T)
    k, theta = _envelope_minimum(A, B, C)
    # The reported value is measured directly at the angle found (no cancellation in A + B cos + C sin).
    c, s = math.cos(theta), math.sin(theta)
    R = _axis_rotation(a, c, s)
    d = pp - q[k] @ R.T
    return float(np.einsum("ni,ni->n", d, d).max())


def _axis_rotation(a: np.ndarray, c: float, s: float) -> np.ndarray:
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + s * K + (1.0 - c) * np.outer(a, a)


def _sinusoid_min_on(A, B, C, lo, hi):
    """Exact minimum of A + B cos + C sin over [lo, hi] (arrays broadcast), hi - lo <= 2 pi."""
    R = np.hypot(B, C)
    at_min = np.arctan2(C, B) + math.pi  # A + R cos(theta - phi) is lowest at phi + pi
    inside = lo + np.mod(at_min - lo, _TWO_PI) <= hi
    ends = np.minimum(A + B * np.cos(lo) + C * np.sin(lo), A + B * np.cos(hi) + C * np.sin(hi))
    return np.where(inside, A - R, ends)


def _envelope_minimum(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[int, float]:
    """(k, theta) minimising max over n of A[k, n] + B[k, n] cos(theta) + C[k, n] sin(theta)."""
    n_k, n = A.shape
    grid = np.linspace(0.0, _TWO_PI, GRID_STEPS + 1)
    cos_g, sin_g = np.cos(grid), np.sin(grid)
    vals = A[:, :, None] + B[:, :, None] * cos_g + C[:, :, None] * sin_g  # (K, N, M+1)
    arg = vals.argmax(axis=1)  # (K, M+1)
    F = np.take_along_axis(vals, arg[:, None, :], axis=1)[:, 0]  # (K, M+1)
    best_k, best_j = np.unravel_index(np.argmin(F), F.shape)
    best, best_theta = float(F[best_k, best_j]), float(grid[best_j])
    # Lower bound per interval [grid[j], grid[j+1]]: the envelope is above each of its members,
    # in particular above the vertices that are the max at either end.
    lo, hi = grid[:-1], grid[1:]
    kk = np.arange(n_k)[:, None]
    lb = np.full((n_k, GRID_STEPS), -np.inf)
    for ends in (arg[:, :-1], arg[:, 1:]):
        lb = np.maximum(lb, _sinusoid_min_on(A[kk, ends], B[kk, ends], C[kk, ends], lo, hi))
    scale = float(np.abs(A).max()) or 1.0
    order = np.argsort(lb, axis=None)
    for flat in order:
        k, j = divmod(int(flat), GRID_STEPS)
        if lb[k, j] >= best - 1e-15 * scale:
            break  # sorted: no later interval can do better
        theta, value = _solve_interval(A[k], B[k], C[k], lo[j], hi[j], [int(arg[k, j]), int(arg[k, j + 1])], best, scale)
        if value < best:
            best, best_theta, best_k = value, theta, k
    return int(best_k), best_theta


def _solve_interval(A, B, C, lo: float, hi: float, active: list[int], best: float, scale: float) -> tuple[float, float]:
    """Exchange method on one interval: (theta, envelope value there) at the envelope's minimum
    over [lo, hi], or an early (theta, value >= best) once the interval cannot beat ``best``."""
    active = list(dict.fromkeys(active))
    theta, value = lo, math.inf
    for _ in range(4 * len(A) + 8):
        theta, low = _minimax_small(A[active], B[active], C[active], lo, hi)
        env = A + B * math.cos(theta) + C * math.sin(theta)
        top = int(env.argmax())
        value = float(env[top])
        # Stop when the active set's minimax is the envelope's (the highest vertex is in the set,
        # or no higher than rounding), or when even the set's minimum cannot beat the best so far.
        if top in active or value <= low + 1e-15 * scale or low >= best:
            break
        active.append(top)
    return theta, value


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, 1)


def _minimax_small(A, B, C, lo: float, hi: float) -> tuple[float, float]:
    """Exact min over [lo, hi] of max_s A_s + B_s cos + C_s sin, for a few s (closed form).

    The minimum of an upper envelope of smooth functions lies at an end of the interval, at the
    minimum of one member, or where two members cross: every such angle is a candidate."""
    cands = [np.array([lo, hi]), np.arctan2(C, B) + math.pi]
    if len(A) > 1:
        i, j = _pairs(len(A))
        alpha, beta, gamma = A[i] - A[j], B[i] - B[j], C[i] - C[j]
        rho = np.hypot(beta, gamma)
        ok = (rho > 0) & (np.abs(alpha) <= rho)
        psi = np.arctan2(gamma[ok], beta[ok])
        delta = np.arccos(np.clip(-alpha[ok] / rho[ok], -1.0, 1.0))  # alpha + rho cos(theta - psi) = 0
        cands += [psi + delta, psi - delta]
    th = np.concatenate(cands)
    th = lo + np.mod(th - lo, _TWO_PI)
    th = th[th <= hi]
    th = np.concatenate([th, [lo, hi]])
    env = (A[:, None] + B[:, None] * np.cos(th) + C[:, None] * np.sin(th)).max(axis=0)
    i = int(env.argmin())
    return float(th[i]), float(env[i])
