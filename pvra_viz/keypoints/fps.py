"""Farthest-point sampling (FPS) of keypoints on a CAD model, plain and constrained. Metres.

Two candidate sets, as the issue asks:

- ``"surface"`` (default): a uniform, area-weighted sample of the surface (30k points, seeded);
- ``"vertices"``: the mesh vertices, which is what upstream PVN3D samples.

FPS itself is greedy: each new point is the candidate farthest from every point chosen so far.
Upstream PVN3D starts from a random vertex, or (``init_center``) initialises the distances from
the bounding-box centre, so that the first keypoint is the candidate farthest from the centre
(the centre itself is never output). Constrained FPS keeps points fixed by the user: they
initialise the distances like the centre does, and only the remaining keypoints are sampled.

Every candidate carries its surface location (face index and barycentric coordinates), so a
sampled keypoint knows exactly where on the mesh it lies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

SOURCES = ("surface", "vertices")
DEFAULT_K = 8
DEFAULT_N_SAMPLES = 30_000
MAX_N_SAMPLES = 1_000_000  # surface samples (24 MB of points): the Keypoints view's maximum too
DEFAULT_SEED = 0


@dataclass(frozen=True)
class FPSSettings:
    """How keypoints are sampled; recorded in keypoints.json next to the result."""

    source: str = "surface"
    n_samples: int = DEFAULT_N_SAMPLES
    seed: int = DEFAULT_SEED
    init_center: bool = False

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"FPS source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if not 1 <= int(self.n_samples) <= MAX_N_SAMPLES:  # a file's 2e9 would allocate tens of GB
            raise ValueError(f"FPS takes 1 to {MAX_N_SAMPLES:,} surface samples, got n_samples={self.n_samples}")
        if int(self.seed) < 0:
            raise ValueError(f"FPS seed must be a non-negative integer, got {self.seed}")

    def to_dict(self) -> dict:
        return {"algorithm": "fps", "source": self.source, "n_samples": int(self.n_samples) if self.source == "surface" else None,
                "seed": int(self.seed), "init_center": bool(self.init_center)}

    @classmethod
    def from_dict(cls, d: dict) -> "FPSSettings":
        """ValueError (never another exception) for anything that is not settings to_dict wrote."""
        if not isinstance(d, dict):
            raise ValueError(f"expected an object {{source, n_samples, seed, init_center}}, got {d!r}"[:200])
        try:
            return cls._from_dict(d)
        except (TypeError, OverflowError) as e:  # OverflowError: int(1e999) of a JSON number
            raise ValueError(f"malformed FPS settings {d!r}: {e}"[:300]) from None

    @classmethod
    def _from_dict(cls, d: dict) -> "FPSSettings":
        return cls(source=d.get("source", "surface"), n_samples=int(d.get("n_samples") or DEFAULT_N_SAMPLES),
                   seed=int(d.get("seed", DEFAULT_SEED)), init_center=bool(d.get("init_center", False)))


@dataclass(frozen=True)
class Candidates:
    """Points on a mesh with their exact surface location: point = sum(bary[j] * V[faces[face, j]])."""

    points: np.ndarray  # (N, 3) float64, metres
    faces: np.ndarray  # (N,) int64 face index
    barycentric: np.ndarray  # (N, 3) float64, rows sum to 1


@dataclass(frozen=True)
class Sampled:
    """The keypoints FPS added (fixed points are not repeated), in order of selection."""

    points: np.ndarray  # (M, 3)
    faces: np.ndarray  # (M,)
    barycentric: np.ndarray  # (M, 3)
    indices: np.ndarray  # (M,) indices into the candidates


def fps_indices(points: np.ndarray, n: int, *, seed: int = DEFAULT_SEED,
                start_points: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of ``points`` (N, 3).

    ``start_points`` (F, 3) are points already chosen (fixed keypoints, the bbox centre): the
    distances start from them and none of them is returned. Without them the first index is
    drawn from ``numpy.random.default_rng(seed)`` (upstream's random first vertex). Ties go to
    the lowest index, so the result is a pure function of the inputs.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"FPS needs (N, 3) points, got shape {pts.shape}")
    n = int(n)
    if n < 0:
        raise ValueError(f"cannot sample {n} points")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n > len(pts):
        raise ValueError(f"cannot sample {n} distinct points from {len(pts)} candidates")
    out = np.empty(n, dtype=np.int64)
    # Coordinates as three contiguous columns and in-place arithmetic: about 4x faster than
    # ((pts - p) ** 2).sum(1) and exact (no |a|^2 - 2ab + |b|^2 cancellation).
    cols = [np.ascontiguousarray(pts[:, c]) for c in range(3)]
    buf = np.empty(len(pts))
    tmp = np.empty(len(pts))

    def sq_dist(p: np.ndarray) -> np.ndarray:
        np.subtract(cols[0], p[0], out=buf)
        np.multiply(buf, buf, out=buf)
        for c in (1, 2):
            np.subtract(cols[c], p[c], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            np.add(buf, tmp, out=buf)
        return buf

    starts = None if start_points is None else np.asarray(start_points, dtype=np.float64).reshape(-1, 3)
    if starts is None or len(starts) == 0:
        first = int(np.random.default_rng(seed).integers(len(pts)))
        out[0] = first
        d = sq_dist(pts[first]).copy()
        done = 1
    else:
        d = np.full(len(pts), np.inf)
        for s in starts:
            np.minimum(d, sq_dist(s), out=d)
        done = 0
    for i in range(done, n):
        j = int(np.argmax(d))
        out[i] = j
        np.minimum(d, sq_dist(pts[j]), out=d)
    return out


def fps_indices_reference(points: np.ndarray, n: int, seed: int = DEFAULT_SEED) -> np.ndarray:
    """The textbook vectorised loop, ``((pts - p) ** 2).sum(1)`` per step: the tests' and the
    benchmark's reference (same result as :func:`fps_indices`, slower)."""
    pts = np.asarray(points, dtype=np.float64)
    out = [int(np.random.default_rng(seed).integers(len(pts)))]
    d = ((pts - pts[out[0]]) ** 2).sum(1)
    for _ in range(1, n):
        out.append(int(np.argmax(d)))
        d = np.minimum(d, ((pts - pts[out[-1]]) ** 2).sum(1))
    return np.array(out, dtype=np.int64)


def sample_surface(mesh: trimesh.Trimesh, n: int = DEFAULT_N_SAMPLES, seed: int = DEFAULT_SEED) -> Candidates:
    """Uniform area-weighted surface sample with exact face indices and barycentrics (seeded)."""
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    tri = V[F]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot sample the surface of a mesh with zero area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    faces = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    faces = np.minimum(faces, len(F) - 1)
    r = rng.random((n, 2))
    flip = r.sum(1) > 1.0
    r[flip] = 1.0 - r[flip]
    bary = np.column_stack([1.0 - r[:, 0] - r[:, 1], r[:, 0], r[:, 1]])
    points = np.einsum("nj,njk->nk", bary, tri[faces])
    return Candidates(points, faces.astype(np.int64), bary)


def vertex_candidates(mesh: trimesh.Trimesh) -> Candidates:
    """The mesh vertices that belong to a face, each located at a corner of one of its faces."""
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    flat = F.reshape(-1)
    used, first = np.unique(flat, return_index=True)  # first occurrence: face first // 3, corner first % 3
    bary = np.zeros((len(used), 3))
    bary[np.arange(len(used)), first % 3] = 1.0
    return Candidates(V[used], (first // 3).astype(np.int64), bary)


def candidates(mesh: trimesh.Trimesh, settings: FPSSettings) -> Candidates:
    if settings.source == "vertices":
        return vertex_candidates(mesh)
    return sample_surface(mesh, settings.n_samples, settings.seed)


def bbox_center(mesh: trimesh.Trimesh) -> np.ndarray:
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    return (lo + hi) / 2.0


def sample_keypoints(mesh: trimesh.Trimesh, n: int, settings: FPSSettings = FPSSettings(),
                     fixed_points: np.ndarray | None = None, cands: Candidates | None = None) -> Sampled:
    """Sample ``n`` new keypoints on ``mesh`` by FPS, keeping ``fixed_points`` (F, 3) as they are.

    The fixed points (and the bbox centre with ``init_center``) only initialise the distances;
    with neither, the first keypoint is a seeded random candidate.
    """
    c = cands if cands is not None else candidates(mesh, settings)
    starts = [] if fixed_points is None else [np.asarray(fixed_points, dtype=np.float64).reshape(-1, 3)]
    if settings.init_center:
        starts.append(bbox_center(mesh)[None])
    start = np.concatenate(starts) if starts else None
    idx = fps_indices(c.points, n, seed=settings.seed, start_points=start)
    return Sampled(c.points[idx], c.faces[idx], c.barycentric[idx], idx)
