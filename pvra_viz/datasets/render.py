"""Exact CPU rendering of a table-top scene by ray casting (open3d's RaycastingScene).

One :class:`Renderer` holds the scene of one table layout (parts and distractors already placed in
the world frame, metres) and renders any number of pinhole cameras of it:

- depth is the exact hit distance along the optical axis (rays are built with optical z = 1, so
  the ray parameter *is* the depth), 0 where a ray meets nothing;
- labels come from the geometry hit (``1 + index into kit.order``, 0 for distractors, table, floor);
- colour is Blinn-Phong shading of per-object materials under one directional light plus ambient,
  with cast shadows.

Only the pixels whose rays can meet an object (the union of the objects' projected bounding boxes)
are cast through the scene; the table top and the floor are planes intersected analytically. That
keeps a 640x480 frame at a few milliseconds of casting when the objects cover part of the view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from pvra_viz import geometry

_INVALID = np.uint32(o3d.t.geometry.RaycastingScene.INVALID_ID)

HIT_MISS, HIT_FLOOR, HIT_TABLE = -3, -2, -1  # values of Frame.hit that are not object indices


@dataclass(frozen=True)
class Material:
    albedo: tuple[float, float, float]  # linear-ish RGB in 0..1
    specular: float = 0.1  # strength of the Blinn-Phong highlight
    shininess: float = 8.0


@dataclass
class SceneObject:
    name: str  # part name, or "distractor_<k>"
    label: int  # 1 + index into kit.order, 0 for a distractor
    vertices: np.ndarray  # (V, 3) world frame, metres
    faces: np.ndarray  # (F, 3)
    material: Material


@dataclass
class Table:
    """A table top (horizontal rectangle at height z) over a floor at z = 0 (world frame)."""

    z: float = 0.838
    centre: tuple[float, float] = (0.0, 0.0)
    half_size: tuple[float, float] = (0.4, 0.6)
    colour: tuple[float, float, float] = (0.55, 0.42, 0.30)
    texture: np.ndarray | None = None  # (Ht, Wt) float32 multiplier around 1, tiled over the table
    texel_m: float = 0.002
    floor_colour: tuple[float, float, float] = (0.25, 0.25, 0.27)


@dataclass
class Lighting:
    direction: np.ndarray  # (3,) world frame, unit, from the surface towards the light
    ambient: float = 0.35
    diffuse: float = 0.75
    shadows: bool = True


@dataclass
class Camera:
    K: np.ndarray  # (3, 3)
    width: int
    height: int
    T_world_cam: np.ndarray  # optical frame -> world

    @property
    def T_cam_world(self) -> np.ndarray:
        return geometry.invert_T(self.T_world_cam)


@dataclass
class Frame:
    depth: np.ndarray  # (H, W) float32 metres, exact, 0 = nothing hit
    labels: np.ndarray  # (H, W) uint8
    rgb: np.ndarray  # (H, W, 3) float32 0..1 (before sensor noise)
    cos_view: np.ndarray  # (H, W) float32 |normal . view direction| (1 = facing the camera)
    hit: np.ndarray  # (H, W) int16: object index, or HIT_TABLE / HIT_FLOOR / HIT_MISS
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)  # pixels cast through the scene (count, objects)
    extras: dict = field(default_factory=dict)


_GRID_CACHE: dict[tuple, np.ndarray] = {}


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) float32 optical-frame directions K^-1 [u, v, 1] (z = 1), pixel centres at integers."""
    key = (np.asarray(K, float).tobytes(), width, height)
    grid = _GRID_CACHE.get(key)
    if grid is None:
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        grid = (pix @ np.linalg.inv(np.asarray(K, float)).T).astype(np.float32)
        grid /= grid[:, 2:3]
        if len(_GRID_CACHE) > 8:
            _GRID_CACHE.clear()
        _GRID_CACHE[key] = grid
    return grid


def _tensor(a: np.ndarray) -> o3d.core.Tensor:
    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(a))


class Renderer:
    """The ray-casting scene of one table layout."""

    def __init__(self, objects: list[SceneObject], table: Table):
        self.objects = objects
        self.table = table
        self.scene = o3d.t.geometry.RaycastingScene()
        self._geom_to_obj = []
        for k, obj in enumerate(objects):
            gid = self.scene.add_triangles(_tensor(np.asarray(obj.vertices, np.float32)),
                                           _tensor(np.asarray(obj.faces, np.uint32)))
            self._geom_to_obj.append((gid, k))
        n = len(objects)
        lut = np.full(max((g for g, _ in self._geom_to_obj), default=-1) + 2, -1, np.int16)
        for gid, k in self._geom_to_obj:
            lut[gid] = k
        self._gid_lut = lut
        self._label = np.array([o.label for o in objects] + [0], np.uint8)
        self._albedo = np.array([o.material.albedo for o in objects] + [(0, 0, 0)], np.float32).reshape(n + 1, 3)
        self._ks = np.array([o.material.specular for o in objects] + [0], np.float32)
        self._shin = np.array([o.material.shininess for o in objects] + [1], np.float32)
        self._bounds = [(np.asarray(o.vertices).min(0), np.asarray(o.vertices).max(0)) for o in objects]
        self._single: dict[int, o3d.t.geometry.RaycastingScene] = {}

    # -- helpers ---------------------------------------------------------------------------------

    def _rect(self, cam: Camera, lo: np.ndarray, hi: np.ndarray, margin: int = 2) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (x0, y0, x1, y1) covering a world box, None if outside the view."""
        corners = geometry.box_corners(lo, hi)
        p = geometry.transform_points(cam.T_cam_world, corners)
        if np.any(p[:, 2] <= 1e-3):
            if np.all(p[:, 2] <= 1e-3):
                return None
            return 0, 0, cam.width, cam.height  # straddles the camera plane: cast everything
        uv = geometry.project_points(cam.K, p)
        x0 = int(np.floor(uv[:, 0].min())) - margin
        y0 = int(np.floor(uv[:, 1].min())) - margin
        x1 = int(np.ceil(uv[:, 0].max())) + margin + 1
        y1 = int(np.ceil(uv[:, 1].max())) + margin + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, y0, x1, y1

    def _object_pixels(self, cam: Camera, objects: list[int] | None = None) -> np.ndarray:
        mask = np.zeros((cam.height, cam.width), bool)
        for k in range(len(self.objects)) if objects is None else objects:
            r = self._rect(cam, *self._bounds[k])
            if r is not None:
                mask[r[1]:r[3], r[0]:r[2]] = True
        return np.flatnonzero(mask)

    # -- rendering -------------------------------------------------------------------------------

    def render(self, cam: Camera, light: Lighting) -> Frame:
        H, W = cam.height, cam.width
        R = cam.T_world_cam[:3, :3].astype(np.float32)
        o = cam.T_world_cam[:3, 3].astype(np.float32)
        grid = pixel_rays(cam.K, W, H)
        d = grid @ R.T  # (H*W, 3) world directions, optical z component 1
        tb = self.table
        l = np.asarray(light.direction, np.float32)
        l = l / np.linalg.norm(l)

        # Planes: table top, else floor.
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_tab = np.where(dz < 0, (np.float32(tb.z) - o[2]) / dz, np.inf).astype(np.float32)
            t_floor = np.where(dz < 0, -o[2] / dz, np.inf).astype(np.float32)
        hx = o[0] + t_tab * d[:, 0]
        hy = o[1] + t_tab * d[:, 1]
        on_table = (np.abs(hx - tb.centre[0]) <= tb.half_size[0]) & (np.abs(hy - tb.centre[1]) <= tb.half_size[1]) & np.isfinite(t_tab)
        t = np.where(on_table, t_tab, t_floor)
        hit = np.where(on_table, HIT_TABLE, np.where(np.isfinite(t_floor), HIT_FLOOR, HIT_MISS)).astype(np.int16)

        lit_plane = np.float32(light.ambient + light.diffuse * max(0.0, float(l[2])))
        rgb = np.empty((H * W, 3), np.float32)
        tex = self._table_texture(hx, hy, on_table)
        tab_col = np.asarray(tb.colour, np.float32) * lit_plane
        floor_col = np.asarray(tb.floor_colour, np.float32) * lit_plane
        rgb[:] = floor_col
        rgb[on_table] = tab_col * tex[:, None]
        rgb[hit == HIT_MISS] = 0.0
        dnorm = np.sqrt(np.einsum("ij,ij->i", d, d))
        cos_view = np.abs(dz) / dnorm

        # Objects: cast only the rays that can meet one.
        sel = self._object_pixels(cam)
        obj_sel = np.zeros(0, np.int64)
        if sel.size:
            rays = np.empty((sel.size, 6), np.float32)
            rays[:, :3] = o
            rays[:, 3:] = d[sel]
            ans = self.scene.cast_rays(_tensor(rays))
            th = ans["t_hit"].numpy()
            gid = ans["geometry_ids"].numpy()
            good = np.isfinite(th) & (gid != _INVALID) & (th < t[sel])
            obj_sel = sel[good]
            k = self._gid_lut[gid[good].astype(np.int64)]
            t[obj_sel] = th[good]
            hit[obj_sel] = k
            n = ans["primitive_normals"].numpy()[good]
            dd = d[obj_sel]
            # Face the camera (meshes may be open or inconsistently wound).
            flip = np.einsum("ij,ij->i", n, dd) > 0
            n[flip] *= -1
            vdir = -dd / dnorm[obj_sel, None]
            ndl = np.maximum(n @ l, 0)
            h = vdir + l
            h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-9)
            ndh = np.maximum(np.einsum("ij,ij->i", n, h), 0)
            spec = self._ks[k] * np.power(ndh, self._shin[k])
            cos_view[obj_sel] = np.abs(np.einsum("ij,ij->i", n, vdir))
            obj_diffuse, obj_spec = ndl, spec
        else:
            k = np.zeros(0, np.int16)
            n = np.zeros((0, 3), np.float32)
            obj_diffuse = obj_spec = np.zeros(0, np.float32)

        # Shadows: rays towards the light from every object pixel and from the table pixels the
        # objects can shade (their boxes swept along the light onto the table).
        shadow = np.zeros(H * W, bool)
        if light.shadows and self.objects and l[2] > 0.05:
            cand = self._shadow_pixels(cam, l)
            cand = cand[(hit[cand] == HIT_TABLE) | (hit[cand] >= 0)]
            if cand.size:
                p = o + t[cand, None] * d[cand]
                normal = np.tile(np.array([0, 0, 1], np.float32), (cand.size, 1))
                is_obj = hit[cand] >= 0
                if is_obj.any():
                    pos = np.searchsorted(obj_sel, cand[is_obj])
                    normal[is_obj] = n[pos]
                rays = np.empty((cand.size, 6), np.float32)
                rays[:, :3] = p + normal * np.float32(2e-4)
                rays[:, 3:] = l
                occ = self.scene.test_occlusions(_tensor(rays), tnear=1e-4).numpy().astype(bool)
                shadow[cand[occ]] = True

        amb = np.float32(light.ambient)
        if obj_sel.size:
            lit = amb + np.float32(light.diffuse) * obj_diffuse * ~shadow[obj_sel]
            rgb[obj_sel] = self._albedo[k] * lit[:, None] + (obj_spec * ~shadow[obj_sel])[:, None]
        sh_tab = shadow & (hit == HIT_TABLE)
        if sh_tab.any():
            rgb[sh_tab] *= amb / max(float(lit_plane), 1e-6)

        depth = np.where(hit == HIT_MISS, 0, t).astype(np.float32)
        labels = np.zeros(H * W, np.uint8)
        labels[obj_sel] = self._label[k]
        return Frame(depth.reshape(H, W), labels.reshape(H, W), rgb.reshape(H, W, 3), cos_view.reshape(H, W).astype(np.float32),
                     hit.reshape(H, W), roi=(int(sel.size), len(self.objects), 0, 0))

    def _table_texture(self, hx: np.ndarray, hy: np.ndarray, on_table: np.ndarray) -> np.ndarray:
        tex = self.table.texture
        if tex is None:
            return np.ones(int(on_table.sum()), np.float32)
        th, tw = tex.shape
        inv = np.float32(1.0 / self.table.texel_m)
        ix = (np.floor(hx[on_table] * inv).astype(np.int64)) % tw
        iy = (np.floor(hy[on_table] * inv).astype(np.int64)) % th
        return tex[iy, ix]

    def _shadow_pixels(self, cam: Camera, l: np.ndarray) -> np.ndarray:
        mask = np.zeros((cam.height, cam.width), bool)
        z0 = self.table.z
        for lo, hi in self._bounds:
            # The box's corners pushed along -l down to the table plane, plus the box itself.
            c = geometry.box_corners(lo, hi)
            s = np.clip((c[:, 2] - z0) / l[2], 0, None)
            proj = c - s[:, None] * l[None, :]
            pts = np.concatenate([c, proj])
            r = self._rect(cam, pts.min(0), pts.max(0))
            if r is not None:
                mask[r[1]:r[3], r[0]:r[2]] = True
        return np.flatnonzero(mask)

    def amodal_mask(self, cam: Camera, k: int) -> np.ndarray:
        """(H, W) bool: the pixels object k covers, ignoring every other object (BOP's mask/)."""
        out = np.zeros(cam.height * cam.width, bool)
        r = self._rect(cam, *self._bounds[k])
        if r is None:
            return out.reshape(cam.height, cam.width)
        scene = self._single.get(k)
        if scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            obj = self.objects[k]
            scene.add_triangles(_tensor(np.asarray(obj.vertices, np.float32)), _tensor(np.asarray(obj.faces, np.uint32)))
            self._single[k] = scene
        mask = np.zeros((cam.height, cam.width), bool)
        mask[r[1]:r[3], r[0]:r[2]] = True
        sel = np.flatnonzero(mask)
        R = cam.T_world_cam[:3, :3].astype(np.float32)
        rays = np.empty((sel.size, 6), np.float32)
        rays[:, :3] = cam.T_world_cam[:3, 3].astype(np.float32)
        rays[:, 3:] = pixel_rays(cam.K, cam.width, cam.height)[sel] @ R.T
        th = scene.cast_rays(_tensor(rays))["t_hit"].numpy()
        out[sel[np.isfinite(th)]] = True
        return out.reshape(cam.height, cam.width)
