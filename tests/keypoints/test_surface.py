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


def test_closest_points_without_open3d_are_the_same(nema17, monkeypatch):
    """Where open3d cannot be imported (a training machine's image), every triangle is tested:
    the same points and distances (a point on an edge may name the neighbouring face)."""
    import builtins

    mesh = nema17.parts["housing"].mesh
    s = MeshSurface(mesh)
    rng = np.random.default_rng(2)
    q = mesh.bounds[0] + rng.uniform(-0.1, 1.1, (60, 3)) * (mesh.bounds[1] - mesh.bounds[0])
    with_open3d = s.closest(q)
    real_import = builtins.__import__

    def no_open3d(name, *args, **kwargs):
        if name.split(".")[0] == "open3d":
            raise ImportError("No module named 'open3d' (blocked by the test)")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_open3d)
    pts, faces, bary, dist = s.closest(q)
    np.testing.assert_array_equal(dist, with_open3d[3])
    np.testing.assert_allclose(pts, with_open3d[0], atol=1e-15)
    np.testing.assert_allclose(s.point_at(faces, bary), pts, atol=1e-15)


def test_closest_on_triangle_regions():
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]] * 4)
    q = np.array([[0.2, 0.2, 1.0],  # above the interior
                  [-1.0, -1.0, 0.0],  # beyond vertex a
                  [0.5, -2.0, 0.3],  # beyond edge ab
                  [1.0, 1.0, 0.0]])  # beyond edge bc
    p, b = closest_on_triangles(q, tri)
    np.testing.assert_allclose(p, [[0.2, 0.2, 0], [0, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0]], atol=1e-15)
    np.testing.assert_allclose(b.sum(1), 1)
