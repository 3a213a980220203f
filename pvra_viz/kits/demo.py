"""The built-in procedural gear-reducer kit: 5 parts, 4 steps, stacked along Z like the Nema17 reducer.

Every part is a swept profile: for each of ``n_theta`` angles, the same closed (r, z) polyline,
whose radii may depend on the angle (gear teeth, chamfered squares, lobes). The result is a
closed, consistently wound surface (watertight by construction), and it is exactly n-fold
symmetric about Z whenever ``n_theta`` is a multiple of n and the radius functions have period
2 pi / n: the rotation then permutes the vertices. Dimensions are in mm here (the kit's file
boundary is this module) and the meshes are in metres.

Part frames: origin on the rotation axis at the part's bottom face, Z up.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np
import trimesh

from pvra_viz import geometry
from pvra_viz.kits.spec import Kit, Part, build_kit

# Bump when the geometry changes: caches (e.g. the demo dataset) key on it.
DEMO_KIT_VERSION = 1

Radius = float | Callable[[np.ndarray], np.ndarray]


def _polygon_radius(normals_deg: np.ndarray, dists_mm: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Radial function r(theta) of the convex polygon {x : n_k . x <= d_k}."""
    n = np.stack([np.cos(np.radians(normals_deg)), np.sin(np.radians(normals_deg))], 1)

    def r(theta: np.ndarray) -> np.ndarray:
        u = np.stack([np.cos(theta), np.sin(theta)], 1)
        c = u @ n.T  # (n_theta, n_edges)
        with np.errstate(divide="ignore"):
            ratio = np.where(c > 1e-12, dists_mm[None] / c, np.inf)
        return ratio.min(1)

    return r


def chamfered_square(half_side_mm: float, chamfer_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    """A square of the given half side with its corners cut by chamfer_mm along the diagonal."""
    normals = np.arange(8) * 45.0
    dists = np.where(np.arange(8) % 2 == 0, half_side_mm, half_side_mm * np.sqrt(2) - chamfer_mm)
    return _polygon_radius(normals, dists)


def _trapezoid_wave(theta: np.ndarray, n_teeth: int) -> np.ndarray:
    """1 on a tooth, 0 in a gap, linear flanks: an involute-looking spur gear outline."""
    phase = (theta * n_teeth / (2 * np.pi)) % 1.0
    rise, top, fall = 0.15, 0.45, 0.6
    return np.interp(phase, [0.0, rise, top, fall, 1.0], [0.0, 1.0, 1.0, 0.0, 0.0])


def spur_gear(n_teeth: int, root_mm: float, tip_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda theta: root_mm + (tip_mm - root_mm) * _trapezoid_wave(theta, n_teeth)


def lobes(n: int, r_min_mm: float, r_max_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda theta: r_min_mm + (r_max_mm - r_min_mm) * ((1 + np.cos(n * theta)) / 2) ** 1.5


def swept_solid(profile: list[tuple[Radius, float]], n_theta: int) -> trimesh.Trimesh:
    """Sweep a closed (r, z) profile (mm) around Z; points with r == 0 are poles on the axis.

    The profile is closed implicitly (last point connects to the first). Returns a mesh in metres.
    """
    theta = 2 * np.pi * np.arange(n_theta) / n_theta
    vertices: list[np.ndarray] = []
    rings: list[np.ndarray | int] = []  # per profile point: vertex indices (ring) or one pole index
    count = 0
    for radius, z in profile:
        if not callable(radius) and radius == 0:
            vertices.append(np.array([[0.0, 0.0, z]]))
            rings.append(count)
            count += 1
            continue
        r = radius(theta) if callable(radius) else np.full(n_theta, float(radius))
        vertices.append(np.stack([r * np.cos(theta), r * np.sin(theta), np.full(n_theta, float(z))], 1))
        rings.append(np.arange(count, count + n_theta))
        count += n_theta
    faces = []
    nxt = np.roll(np.arange(n_theta), -1)
    for m in range(len(profile)):
        a, b = rings[m], rings[(m + 1) % len(profile)]
        if isinstance(a, int) and isinstance(b, int):
            continue  # the closing segment along the axis of a solid profile has no surface
        if isinstance(a, int):
            faces.append(np.stack([np.full(n_theta, a), b[nxt], b], 1))
        elif isinstance(b, int):
            faces.append(np.stack([a, a[nxt], np.full(n_theta, b)], 1))
        else:
            faces.append(np.stack([a, a[nxt], b[nxt]], 1))
            faces.append(np.stack([a, b[nxt], b], 1))
    # Rounding to 10 nm keeps the bytes identical across libm / SIMD variants of sin and cos.
    v = np.round(np.concatenate(vertices) / 1000.0, 8)
    mesh = trimesh.Trimesh(v, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _z_rotations(n: int) -> list[np.ndarray]:
    """The n-1 non-identity rotations of an n-fold symmetry about the part's Z axis."""
    return [geometry.rotation_about_axis([0, 0, 1], 2 * np.pi * k / n) for k in range(1, n)]


# Heights (mm) of the stack, following the real reducer: the motor face at 50.32, the housing
# sitting on it, the carrier inside the housing's top, the cover on the housing rim.
MOTOR_FACE_Z = 50.32
SUN_Z = 52.32
HOUSING_Z = 50.32
CARRIER_Z = 75.32
COVER_Z = 81.32


def _parts_mm() -> list[tuple[str, int, list[tuple[Radius, float]], int, float]]:
    """(name, obj_id, profile, n_theta, assembled z in mm) for each part."""
    motor_body = chamfered_square(21.15, 5.0)
    motor_top = chamfered_square(20.4, 5.5)
    housing_outer = chamfered_square(21.0, 3.0)
    ring_gear = spur_gear(36, 19.0, 17.0)  # internal teeth: the tip is the smaller radius
    return [
        ("Nema17", 1, [(0, 0.0), (motor_body, 0.0), (motor_body, 49.3), (motor_top, MOTOR_FACE_Z),
                       (11.0, MOTOR_FACE_Z), (11.0, 52.32), (2.5, 52.32), (2.5, 74.32), (0, 74.32)], 192, 0.0),
        ("sun_gear", 2, [(2.5, 0.0), (7.0, 0.0), (7.0, 4.0), (spur_gear(12, 8.0, 10.0), 4.0),
                         (spur_gear(12, 8.0, 10.0), 21.0), (2.5, 21.0)], 192, SUN_Z),
        ("housing", 3, [(12.0, 0.0), (housing_outer, 0.0), (housing_outer, 31.0), (ring_gear, 31.0),
                        (ring_gear, 2.0), (12.0, 2.0)], 288, HOUSING_Z),
        ("carrier", 4, [(0, 0.0), (lobes(4, 10.0, 15.5), 0.0), (lobes(4, 10.0, 15.5), 6.0), (5.0, 6.0),
                        (5.0, 14.0), (0, 14.0)], 192, CARRIER_Z),
        ("cover", 5, [(6.0, 0.0), (housing_outer, 0.0), (housing_outer, 8.0), (15.0, 8.0), (15.0, 7.0),
                      (6.0, 7.0)], 192, COVER_Z),
    ]


# The exact rotational symmetry of each part about its Z axis (the teeth decide it). Every
# target's symmetry group contains its base's (the carrier has 4 planets, like the housing's
# square): otherwise the base's appearance could not decide the target's assembled orientation
# (a 3-lobed carrier in a square housing is ambiguous by 30 degrees, about 0.28 d of MSSD).
DEMO_SYMMETRY_ORDER = {"Nema17": 4, "sun_gear": 12, "housing": 4, "carrier": 4, "cover": 4}


@lru_cache(maxsize=1)
def _demo_meshes() -> dict[str, trimesh.Trimesh]:
    return {name: swept_solid(profile, n_theta) for name, _, profile, n_theta, _ in _parts_mm()}


def demo_kit() -> Kit:
    """The built-in kit (named 'demo'); deterministic: the same bytes on every machine."""
    meshes = _demo_meshes()
    parts = {}
    for name, obj_id, _, _, z_mm in _parts_mm():
        parts[name] = Part(
            name,
            meshes[name].copy(),
            T_root_part=geometry.make_T(np.eye(3), [0.0, 0.0, z_mm / 1000.0]),
            obj_id=obj_id,
            symmetries_discrete=_z_rotations(DEMO_SYMMETRY_ORDER[name]),
        )
    order = ["Nema17", "sun_gear", "housing", "carrier", "cover"]
    # The sun gear sits on the motor shaft, the housing on the motor face, the carrier inside the
    # housing and the cover on the housing rim.
    base = {"sun_gear": "Nema17", "housing": "Nema17", "carrier": "housing", "cover": "housing"}
    return build_kit("demo", parts, order, base)
