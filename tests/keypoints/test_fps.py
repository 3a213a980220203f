"""Farthest-point sampling: determinism, spread, constrained FPS, the candidate sets."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from pvra_viz.keypoints.fps import (FPSSettings, bbox_center, fps_indices, fps_indices_reference, sample_keypoints,
                                    sample_surface, vertex_candidates)
from pvra_viz.keypoints.surface import MeshSurface


def test_same_seed_same_keypoints_other_seed_others(demo):
    mesh = demo.parts["housing"].mesh
    for source in ("surface", "vertices"):
        a = sample_keypoints(mesh, 8, FPSSettings(source=source, seed=7)).points
        b = sample_keypoints(mesh, 8, FPSSettings(source=source, seed=7)).points
        c = sample_keypoints(mesh, 8, FPSSettings(source=source, seed=8)).points
        assert a.shape == (8, 3)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c), source


def test_fast_fps_equals_the_textbook_loop(demo):
    pts = sample_surface(demo.parts["Nema17"].mesh, 30_000, seed=3).points
    for seed in (0, 1, 2):
        np.testing.assert_array_equal(fps_indices(pts, 8, seed=seed), fps_indices_reference(pts, 8, seed=seed))


def test_fps_spreads_far_wider_than_random_points(demo, nema17):
    for part in [demo.parts["carrier"], demo.parts["cover"], *nema17.parts.values()]:
        rng = np.random.default_rng(0)
        cand = sample_surface(part.mesh, 30_000, seed=0)
        fps_min = pdist(cand.points[fps_indices(cand.points, 8, seed=0)]).min()
        random_min = np.array([pdist(cand.points[rng.choice(len(cand.points), 8, replace=False)]).min()
                               for _ in range(200)])
        # 8 random surface points typically have a pair 3x closer than FPS's closest pair, and
        # FPS beats every one of 200 random draws.
        assert fps_min > 2.5 * np.median(random_min), (part.name, fps_min, np.median(random_min))
        assert fps_min > random_min.max(), (part.name, fps_min, random_min.max())
        assert fps_min > 0.25 * part.diameter_m, part.name


def test_constrained_fps_keeps_the_fixed_points_and_continues_the_greedy_order(demo):
    pts = sample_surface(demo.parts["sun_gear"].mesh, 5_000, seed=1).points
    full = fps_indices(pts, 8, seed=4)
    # With the first two FPS points fixed, constrained FPS picks exactly the other six.
    rest = fps_indices(pts, 6, start_points=pts[full[:2]])
    np.testing.assert_array_equal(rest, full[2:])


def test_constrained_sample_keypoints_avoids_fixed_points(demo):
    part = demo.parts["cover"]
    fixed = np.array([[0.0, 0.021, 0.008], [0.0, -0.021, 0.0]])  # two points the user placed
    s = sample_keypoints(part.mesh, 6, FPSSettings(seed=2), fixed_points=fixed)
    assert s.points.shape == (6, 3)
    d = np.linalg.norm(s.points[:, None] - fixed[None], axis=2)
    assert d.min() > 0.15 * part.diameter_m  # new points keep away from the fixed ones
    # The fixed points themselves are never output.
    assert not any(np.allclose(p, f) for p in s.points for f in fixed)


def test_init_center_starts_from_the_point_farthest_from_the_bbox_centre(demo):
    mesh = demo.parts["Nema17"].mesh
    settings = FPSSettings(source="vertices", init_center=True)
    s = sample_keypoints(mesh, 8, settings)
    cand = vertex_candidates(mesh).points
    d = np.linalg.norm(cand - bbox_center(mesh), axis=1)
    np.testing.assert_array_equal(s.points[0], cand[np.argmax(d)])
    # Independent of the seed: nothing random is left.
    np.testing.assert_array_equal(s.points, sample_keypoints(mesh, 8, FPSSettings(source="vertices", init_center=True, seed=9)).points)


def test_vertex_source_returns_mesh_vertices_with_their_face(nema17):
    mesh = nema17.parts["carrier"].mesh
    s = sample_keypoints(mesh, 8, FPSSettings(source="vertices"))
    V = np.asarray(mesh.vertices)
    for p, face, bary in zip(s.points, s.faces, s.barycentric):
        assert np.min(np.linalg.norm(V - p, axis=1)) == 0.0
        np.testing.assert_array_equal(bary @ V[mesh.faces[face]], p)


def test_surface_samples_lie_on_the_mesh_with_exact_face_and_barycentrics(nema17):
    mesh = nema17.parts["sun_gear"].mesh
    c = sample_surface(mesh, 2000, seed=0)
    assert np.all(c.barycentric >= 0) and np.allclose(c.barycentric.sum(1), 1)
    surface = MeshSurface(mesh)
    np.testing.assert_allclose(surface.point_at(c.faces, c.barycentric), c.points, atol=1e-15)
    assert surface.distance(c.points).max() < 1e-9
    # Area weighting: the share of samples per face follows its area.
    tri = np.asarray(mesh.vertices)[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    big = np.argsort(area)[-20:]
    c = sample_surface(mesh, 200_000, seed=1)
    share = np.isin(c.faces, big).mean()
    assert abs(share - area[big].sum() / area.sum()) < 0.01


def test_bad_requests_say_what_is_wrong():
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError, match="cannot sample 6 distinct points from 5"):
        fps_indices(pts, 6)
    with pytest.raises(ValueError, match="source must be one of surface, vertices"):
        FPSSettings(source="poisson")


def test_settings_from_a_file_that_overflow_or_ask_for_billions_of_samples_are_value_errors():
    """A keypoints.json or a draft from elsewhere: int(1e999) raised OverflowError past every
    handler, and n_samples 2e9 would have allocated tens of GB at the next Add."""
    for bad, message in (({"seed": 1e999}, "malformed FPS settings"),
                         ({"n_samples": 2_000_000_000}, "FPS takes 1 to 1,000,000 surface samples"),
                         ({"n_samples": 1e999}, "malformed FPS settings")):
        with pytest.raises(ValueError, match=message):
            FPSSettings.from_dict({"source": "surface", **bad})
    assert FPSSettings.from_dict({"source": "surface", "n_samples": 1_000_000}).n_samples == 1_000_000
