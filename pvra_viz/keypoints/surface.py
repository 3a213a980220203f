"""Exact surface queries on a triangle mesh: ray hits and nearest surface points. Metres.

Rays are intersected with every triangle in float64 (Moller-Trumbore, vectorised). For closest
points, the nearest vertex bounds the distance and KD-trees of the vertices and face centroids
(scipy's) find the triangles within that bound, which are tested exactly in float64. Every result lies on the mesh to float64 precision and
carries its face index and barycentric coordinates. No open3d: a training machine reads the
keypoint files without it, and without the 0.8 s its import costs at every start.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import trimesh



@dataclass(frozen=True)
class SurfacePoint:
    """A point on the mesh: ``point = bary @ V[faces[face]]``; ``distance`` from the query."""

    point: np.ndarray  # (3,) float64
    face: int
    barycentric: np.ndarray  # (3,)
    distance: float  # ray parameter t (for a unit direction: metres) or the query's distance


class MeshSurface:
    """Ray casting and closest points on one mesh; safe to call from several threads."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        if len(self.faces) == 0:
            raise ValueError("a surface needs at least one triangle")
        self._tri = self.vertices[self.faces]  # (F, 3, 3)
        self._lo = self._tri.min(axis=1)  # per-face bounding boxes, for exact closest points
        self._hi = self._tri.max(axis=1)
        self._lock = threading.Lock()  # guards the lazily built search trees
        self._search = None

    # -- points from surface locations ---------------------------------------------------------

    def point_at(self, face: int | np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        """The point(s) at face index and barycentric coordinates (no normalisation)."""
        face = np.asarray(face, dtype=np.int64)
        bary = np.asarray(barycentric, dtype=np.float64)
        if np.any(face < 0) or np.any(face >= len(self.faces)):
            raise ValueError(f"face index out of range 0..{len(self.faces) - 1}: {face}")
        return np.einsum("...j,...jk->...k", bary, self._tri[face])

    # -- rays ----------------------------------------------------------------------------------

    def cast_ray(self, origin, direction) -> SurfacePoint | None:
        """First intersection of the ray ``origin + t * direction`` (t > 0) with the mesh, or None.

        Moller-Trumbore in float64 against every triangle at once (a few ms for 40k faces, one
        ray per click): exact, and it cannot pick the wrong one of two sliver triangles.
        """
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        direction = np.asarray(direction, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(direction)
        if not np.isfinite(norm) or norm == 0 or not np.all(np.isfinite(origin)):
            return None
        direction = direction / norm
        a = self._tri[:, 0]
        e1 = self._tri[:, 1] - a
        e2 = self._tri[:, 2] - a
        pvec = np.cross(direction, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-300
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = origin - a
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ direction) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        eps = 1e-12
        hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1.0 + eps) & (t > 0)
        if not np.any(hit):
            return None
        idx = np.where(hit)[0]
        face = int(idx[np.argmin(t[idx])])
        bary = _clamp_bary(np.array([1.0 - u[face] - v[face], u[face], v[face]]))
        point = bary @ self._tri[face]
        return SurfacePoint(point, face, bary, float(t[face]))

    # -- closest points ------------------------------------------------------------------------

    def _trees(self):
        """KD-trees of the vertices and of the face centroids, and the largest centroid-to-vertex
        distance (built on the first query; scipy's KD-tree, a few ms for 40k faces)."""
        if self._search is None:
            from scipy.spatial import cKDTree

            with self._lock:
                if self._search is None:
                    centroids = self._tri.mean(axis=1)
                    reach = float(np.linalg.norm(self._tri - centroids[:, None], axis=2).max())
                    # Only the vertices of faces lie on the surface (a mesh built with
                    # process=False may keep stray ones, which would bound the distance wrongly).
                    on_surface = self.vertices[np.unique(self.faces)]
                    self._search = (cKDTree(on_surface), cKDTree(centroids), reach)
        return self._search

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface points of (N, 3) queries: (points, faces, barycentrics, distances).

        Exact in float64, and the first of equally near triangles. The nearest vertex bounds the
        distance (vertices lie on the surface); a triangle that comes nearer has its centroid
        within that bound plus the largest centroid-to-vertex distance, and its bounding box
        within the bound. Those few triangles are tested exactly. No BVH to build and no open3d:
        the keypoint files are read this way at every training start, on machines without it.
        """
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(q) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
        if not np.all(np.isfinite(q)):
            raise ValueError("cannot find the surface point nearest to a NaN or infinite coordinate")
        vertex_tree, centroid_tree, reach = self._trees()
        bound, _ = vertex_tree.query(q)
        # Rounding (the trees', the norms') must not drop the nearest triangle: generous margins,
        # which cost a few more candidates and never a wrong answer.
        scale = np.abs(q).max(axis=1) + float(np.abs(self.vertices).max())
        bound = bound * (1.0 + 1e-9) + 1e-12 * scale
        near = centroid_tree.query_ball_point(q, (bound + reach) * (1.0 + 1e-9) + 1e-12 * scale)
        pts, faces = np.empty((len(q), 3)), np.empty(len(q), np.int64)
        bary, dist = np.empty((len(q), 3)), np.empty(len(q))
        for i in range(len(q)):
            cand = np.sort(np.asarray(near[i], dtype=np.int64))
            lower = np.linalg.norm(np.maximum(np.maximum(self._lo[cand] - q[i], q[i] - self._hi[cand]), 0.0), axis=1)
            cand = cand[lower <= bound[i]]
            if not len(cand):  # cannot happen but by rounding beyond the margins: every triangle
                cand = np.arange(len(self._tri))
            cp, cb = closest_on_triangles(np.broadcast_to(q[i], (len(cand), 3)), self._tri[cand])
            cd = np.linalg.norm(cp - q[i], axis=1)
            j = int(np.argmin(cd))
            pts[i], bary[i], faces[i], dist[i] = cp[j], cb[j], cand[j], cd[j]
        return pts, faces, bary, dist

    def closest_point(self, point) -> SurfacePoint:
        pts, faces, bary, dist = self.closest(np.asarray(point, dtype=np.float64).reshape(1, 3))
        return SurfacePoint(pts[0], int(faces[0]), bary[0], float(dist[0]))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of (N, 3) points to the surface (metres)."""
        return self.closest(points)[3]


def _clamp_bary(bary: np.ndarray) -> np.ndarray:
    """Barycentrics a rounding error outside the triangle, brought back onto it."""
    b = np.clip(bary, 0.0, None)
    s = b.sum()
    return b / s if s > 0 else np.array([1.0, 0.0, 0.0])


def closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest points of queries p (N, 3) on triangles tri (N, 3, 3), with barycentrics.

    Projects onto the plane; where the projection falls outside the triangle (or the triangle
    is degenerate) the closest point lies on an edge, so the best of the three clamped edge
    projections is taken.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-300
    safe = np.where(ok, nn, 1.0)
    # Barycentrics of the projection onto the plane (Cramer's rule on the normal).
    w = p - a
    u_b = np.einsum("ij,ij->i", np.cross(w, c - a), n) / safe  # weight of b
    u_c = np.einsum("ij,ij->i", np.cross(b - a, w), n) / safe  # weight of c
    bary = np.column_stack([1.0 - u_b - u_c, u_b, u_c])
    inside = ok & np.all(bary >= 0.0, axis=1)
    out_pts = np.einsum("nj,njk->nk", bary, tri)
    if not np.all(inside):
        idx = np.where(~inside)[0]
        best_d = np.full(len(idx), np.inf)
        best_b = np.zeros((len(idx), 3))
        for i0, i1 in ((0, 1), (1, 2), (2, 0)):
            s0, s1 = tri[idx, i0], tri[idx, i1]
            e = s1 - s0
            ee = np.einsum("ij,ij->i", e, e)
            t = np.where(ee > 0, np.einsum("ij,ij->i", p[idx] - s0, e) / np.where(ee > 0, ee, 1.0), 0.0)
            t = np.clip(t, 0.0, 1.0)
            q = s0 + t[:, None] * e
            d = np.einsum("ij,ij->i", q - p[idx], q - p[idx])
            better = d < best_d
            bb = np.zeros((len(idx), 3))
            bb[:, i0] = 1.0 - t
            bb[:, i1] = t
            best_d = np.where(better, d, best_d)
            best_b = np.where(better[:, None], bb, best_b)
        bary[idx] = best_b
        out_pts[idx] = np.einsum("nj,njk->nk", best_b, tri[idx])
    return out_pts, bary
