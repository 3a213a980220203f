"""Exact ray hits and nearest surface points, against independent float64 references."""

from __future__ import annotations

import numpy as np
import trimesh

from pvra_viz.keypoints.surface import MeshSurface, closest_on_triangles


def test_ray_hits_a_box_face_exactly_with_face_and_barycentrics():
    box = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    s = MeshSurface(box)
    hit = s.cast_ray([0.003, -0.004, 1.0], [0, 0, -1])
    np.testing.assert_allclose(hit.point, [0.003, -0.004, 0.02], atol=1e-15)
    assert abs(hit.distance - 0.98) < 1e-15
    np.testing.assert_allclose(s.point_at(hit.face, hit.barycentric), hit.point, atol=1e-15)
    assert np.all(hit.barycentric >= 0) and abs(hit.barycentric.sum() - 1) < 1e-15
    # An unnormalised direction gives the same point; a ray pointing away, or past, misses.
    np.testing.assert_allclose(s.cast_ray([0.003, -0.004, 1.0], [0, 0, -7]).point, hit.point, atol=1e-15)
    assert s.cast_ray([0.003, -0.004, 1.0], [0, 0, 1]) is None
    assert s.cast_ray([0.5, 0.5, 1.0], [0, 0, -1]) is None
    assert s.cast_ray([0, 0, 1.0], [0, 0, 0]) is None


def test_ray_hits_match_open3d_on_a_real_part(nema17):
    import open3d as o3d

    mesh = nema17.parts["housing"].mesh
    s = MeshSurface(mesh)
    rng = np.random.default_rng(0)
    centre = mesh.bounds.mean(0)
    origins = centre + rng.choice([-1, 1], (60, 3)) * 0.1
    dirs = centre + rng.uniform(-0.02, 0.02, (60, 3)) - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Independent reference: open3d's BVH ray caster (float32).
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    t_ref = scene.cast_rays(o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32)))["t_hit"].numpy()
    n_hits = 0
    for i in range(len(origins)):
        hit = s.cast_ray(origins[i], dirs[i])
        if not np.isfinite(t_ref[i]):
            assert hit is None
            continue
        assert hit is not None
        assert abs(hit.distance - t_ref[i]) < 1e-6
        # Exact: on the ray and on its triangle.
        assert np.linalg.norm(np.cross(hit.point - origins[i], dirs[i])) < 1e-15
        np.testing.assert_allclose(s.point_at(hit.face, hit.barycentric), hit.point, atol=1e-15)
        n_hits += 1
    assert n_hits > 30


def test_closest_points_match_brute_force_also_on_sliver_triangles(nema17):
    # The sun gear has 18 mm long, 0.05 mm wide triangles, where float32 search picks a neighbour.
    mesh = nema17.parts["sun_gear"].mesh
    s = MeshSurface(mesh)
    rng = np.random.default_rng(1)
    q = mesh.bounds[0] + rng.uniform(-0.1, 1.1, (300, 3)) * (mesh.bounds[1] - mesh.bounds[0])
    tri = np.asarray(mesh.vertices)[mesh.faces]
    pts, faces, bary, dist = s.closest(q)
    for i in range(len(q)):
        cp, _ = closest_on_triangles(np.broadcast_to(q[i], (len(tri), 3)), tri)
        best = np.linalg.norm(cp - q[i], axis=1).min()
        assert abs(dist[i] - best) < 1e-12, (i, dist[i], best)
    np.testing.assert_allclose(s.point_at(faces, bary), pts, atol=1e-15)
    # Points sampled on faces are at distance zero.
    on = s.point_at(np.arange(0, len(tri), 7), np.tile([0.2, 0.3, 0.5], (len(range(0, len(tri), 7)), 1)))
    assert s.distance(on).max() < 1e-12


def test_closest_points_are_the_first_nearest_triangle_everywhere(nema17):
    """On the housing (4,708 faces), for queries on the surface, near it and far outside its box,
    closest() gives brute force's point, distance and face: the first of equally near triangles
    (a point on an edge names the lower face index)."""
    mesh = nema17.parts["housing"].mesh
    s = MeshSurface(mesh)
    rng = np.random.default_rng(2)
    tri = np.asarray(mesh.vertices)[mesh.faces]
    lo, hi = mesh.bounds
    on_faces = rng.integers(0, len(tri), 40)
    on = s.point_at(on_faces, rng.dirichlet([1, 1, 1], 40))
    edges = 0.5 * (tri[on_faces, 0] + tri[on_faces, 1])  # on an edge: two faces are equally near
    q = np.concatenate([on, on + rng.normal(0, 0.0005, on.shape), edges, np.asarray(mesh.vertices)[:20],
                        lo + rng.uniform(-2.0, 3.0, (40, 3)) * (hi - lo)])
    pts, faces, bary, dist = s.closest(q)
    for i in range(len(q)):
        cp, _ = closest_on_triangles(np.broadcast_to(q[i], (len(tri), 3)), tri)
        d = np.linalg.norm(cp - q[i], axis=1)
        assert dist[i] == d.min() and faces[i] == int(np.argmin(d)), (i, dist[i], d.min(), faces[i])
        np.testing.assert_array_equal(pts[i], cp[faces[i]])
    np.testing.assert_allclose(s.point_at(faces, bary), pts, atol=1e-15)
    assert dist[:40].max() < 1e-12


def test_reading_keypoint_files_imports_no_open3d(tmp_path):
    """A training machine's image has no open3d, and its import costs 0.8 s at every start:
    reading a kit's keypoint files (which attaches each point to its mesh) must not import it."""
    import subprocess
    import sys
    from pathlib import Path

    annotations = Path(__file__).resolve().parents[2] / "annotations"
    code = (
        "import sys\n"
        "from pvra_viz.kits.catalog import load_kit\n"
        "from pvra_viz.models.targets import load_kit_keypoints\n"
        f"kp = load_kit_keypoints(load_kit('demo'), {str(annotations)!r}, 8)\n"
        "print(len(kp.points), 'open3d' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["5", "False"], out.stdout


def test_closest_on_triangle_regions():
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]] * 4)
    q = np.array([[0.2, 0.2, 1.0],  # above the interior
                  [-1.0, -1.0, 0.0],  # beyond vertex a
                  [0.5, -2.0, 0.3],  # beyond edge ab
                  [1.0, 1.0, 0.0]])  # beyond edge bc
    p, b = closest_on_triangles(q, tri)
    np.testing.assert_allclose(p, [[0.2, 0.2, 0], [0, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0]], atol=1e-15)
    np.testing.assert_allclose(b.sum(1), 1)


def test_closest_points_on_large_triangles_and_with_stray_vertices():
    """A mesh left in mm (triangles of 10-1000 units) with queries on its vertices, and a mesh
    holding a vertex no face uses (trimesh keeps it with process=False): still brute force's answer."""
    rng = np.random.default_rng(5)
    for scale in (10.0, 100.0, 1000.0):
        for _ in range(50):
            tri = rng.normal(0, scale, (1, 3, 3))
            s = MeshSurface(trimesh.Trimesh(tri[0], [[0, 1, 2]], process=False))
            pts, faces, _, dist = s.closest(tri[0])  # each vertex
            assert np.all(faces == 0) and dist.max() <= 1e-9 * scale
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 1], [3, 1, 1], [0.5, 0, 0.2]])
    mesh = trimesh.Trimesh(vertices, [[0, 1, 2], [1, 3, 4]], process=False)  # vertex 5: stray
    s = MeshSurface(mesh)
    q = np.array([[0.5, 0.0, 0.25], [0.5, 0.1, 0.2], [2.0, 0.5, 2.0]])
    pts, faces, _, dist = s.closest(q)
    tri = vertices[mesh.faces]
    for i in range(len(q)):
        cp, _ = closest_on_triangles(np.broadcast_to(q[i], (2, 3)), tri)
        d = np.linalg.norm(cp - q[i], axis=1)
        assert dist[i] == d.min() and faces[i] == int(np.argmin(d))
