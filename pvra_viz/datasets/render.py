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

import cv2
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
    texture_offset: tuple[float, float] = (0.0, 0.0)  # metres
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
    max_depth: float = float("inf")  # the sensor's range: farther surfaces get no depth (still colour)

    @property
    def T_cam_world(self) -> np.ndarray:
        return geometry.invert_T(self.T_world_cam)


@dataclass
class Frame:
    depth: np.ndarray  # (H, W) float32 metres, exact, 0 = nothing hit
    labels: np.ndarray  # (H, W) uint8
    planes: list[np.ndarray]  # R, G, B: three (H, W) float32 0..1 (before sensor noise)
    cos_view: np.ndarray  # (H, W) float32 |normal . view direction| (1 = facing the camera)
    hit: np.ndarray  # (H, W) int16: object index, or HIT_TABLE / HIT_FLOOR / HIT_MISS
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)  # pixels cast through the scene (count, objects)
    extras: dict = field(default_factory=dict)

    @property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) float32 0..1."""
        return cv2.merge(self.planes)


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


_RAYS: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _separable_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_n per column, y_n per row, 1 / |(x_n, y_n, 1)| per pixel, flat) for a camera without skew."""
    K = np.asarray(K, float)
    if K[0, 1] != 0:
        raise ValueError("the renderer needs a camera matrix without skew")
    key = (K.tobytes(), width, height)
    hit = _RAYS.get(key)
    if hit is None:
        xn = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
        yn = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
        inv_len = (1.0 / np.sqrt(xn[None, :].astype(float) ** 2 + yn[:, None].astype(float) ** 2 + 1.0)).astype(np.float32)
        if len(_RAYS) > 8:
            _RAYS.clear()
        hit = _RAYS[key] = (xn, yn, inv_len.reshape(-1))
    return hit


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
        albedo = np.array([o.material.albedo for o in objects] + [(0, 0, 0)], np.float32).reshape(n + 1, 3)
        self._albedo_c = [np.ascontiguousarray(albedo[:, c]) for c in range(3)]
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

    def render(self, cam: Camera, light: Lighting, need_cos_view: bool = True) -> Frame:
        H, W = cam.height, cam.width
        R = cam.T_world_cam[:3, :3].astype(np.float32)
        o = cam.T_world_cam[:3, 3].astype(np.float32)
        tb = self.table
        l = np.asarray(light.direction, np.float32)
        l = l / np.linalg.norm(l)
        xn, yn, inv_len_img = _separable_rays(cam.K, W, H)  # a rotation keeps |d|: it is the optical one

        # World ray directions (optical z = 1) as broadcast sums: no (H*W, 3) matrix product.
        def comp(i: int) -> np.ndarray:
            return (R[i, 0] * xn)[None, :] + (R[i, 1] * yn + R[i, 2])[:, None]

        dx, dy, dz = comp(0), comp(1), comp(2)
        # Planes: the table top, else the floor (z = 0); rays going up meet nothing. Arithmetic with
        # float masks instead of np.where keeps this at a few passes over the image.
        down = dz < 0
        inv_dz = (np.float32(1.0) / np.minimum(dz, np.float32(-1e-6))) * down
        t_tab = (np.float32(tb.z) - o[2]) * inv_dz
        t_floor = -o[2] * inv_dz
        hx = o[0] + t_tab * dx
        hy = o[1] + t_tab * dy
        on_table = (np.abs(hx - np.float32(tb.centre[0])) <= np.float32(tb.half_size[0])) & \
            (np.abs(hy - np.float32(tb.centre[1])) <= np.float32(tb.half_size[1])) & down
        if o[2] <= tb.z:  # a camera below the top does not see it (the table is seen from above only)
            on_table[:] = False
        on_f = on_table.astype(np.float32)
        t = t_floor + on_f * (t_tab - t_floor)
        hit = down.astype(np.int16) + on_table.astype(np.int16) + np.int16(HIT_MISS)
        lit_plane = np.float32(light.ambient + light.diffuse * max(0.0, float(l[2])))
        tab_col = np.asarray(tb.colour, np.float32) * lit_plane
        floor_col = np.asarray(tb.floor_colour, np.float32) * lit_plane
        tex = self._table_texture(hx, hy) * on_f
        off_f = np.float32(1) - on_f
        if not bool(down.all()):
            off_f *= down
        # Colour as three planes (numpy broadcasting over a last axis of 3 is slow); merged at the end.
        planes = [(tex * tab_col[c] + off_f * floor_col[c]).reshape(-1) for c in range(3)]
        cos_view = None
        if need_cos_view:
            cos_view = np.abs(dz.reshape(-1)) * inv_len_img
        t = t.reshape(-1)
        hit = hit.reshape(-1)
        dxf, dyf, dzf = dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)

        # Objects: cast only the rays that can meet one.
        sel = self._object_pixels(cam)
        obj_sel = np.zeros(0, np.int64)
        k = np.zeros(0, np.int16)
        nx = ny = nz = ndl = spec = np.zeros(0, np.float32)
        if sel.size:
            rays = np.empty((sel.size, 6), np.float32)
            rays[:, :3] = o
            rays[:, 3] = dxf[sel]
            rays[:, 4] = dyf[sel]
            rays[:, 5] = dzf[sel]
            ans = self.scene.cast_rays(_tensor(rays))
            th = ans["t_hit"].numpy()
            gid = ans["geometry_ids"].numpy()
            good = (gid != _INVALID) & (th < t[sel])
            obj_sel = sel[good]
            k = self._gid_lut[gid[good].astype(np.int64)]
            t[obj_sel] = th[good]
            hit[obj_sel] = k
            nrm = ans["primitive_normals"].numpy()[good]
            nx, ny, nz = nrm[:, 0].copy(), nrm[:, 1].copy(), nrm[:, 2].copy()
            ddx, ddy, ddz = dxf[obj_sel], dyf[obj_sel], dzf[obj_sel]
            # Face the camera (meshes may be open or inconsistently wound).
            sign = np.float32(1) - np.float32(2) * ((nx * ddx + ny * ddy + nz * ddz) > 0)
            nx *= sign
            ny *= sign
            nz *= sign
            inv_len = inv_len_img[obj_sel]
            vx, vy, vz = -ddx * inv_len, -ddy * inv_len, -ddz * inv_len
            ndl = np.maximum(nx * l[0] + ny * l[1] + nz * l[2], 0)
            hx_, hy_, hz_ = vx + l[0], vy + l[1], vz + l[2]
            ndh = (nx * hx_ + ny * hy_ + nz * hz_) / np.maximum(np.sqrt(hx_ * hx_ + hy_ * hy_ + hz_ * hz_), np.float32(1e-9))
            spec = self._ks[k] * np.power(np.maximum(ndh, 0), self._shin[k]) * (ndl > 0)
            if cos_view is not None:
                cos_view[obj_sel] = np.abs(nx * vx + ny * vy + nz * vz)

        # Shadows: rays towards the light from every object pixel and from the table pixels the
        # objects can shade (their boxes swept along the light onto the table).
        amb = np.float32(light.ambient)
        if light.shadows and self.objects and l[2] > 0.05:
            cand = self._shadow_pixels(cam, l)
            cand = cand[hit[cand] >= HIT_TABLE]
            if obj_sel.size:  # object pixels facing away from the light are dark anyway: no ray
                facing = np.zeros(H * W, bool)
                facing[obj_sel] = ndl > 0
                cand = cand[(hit[cand] == HIT_TABLE) | facing[cand]]
            if cand.size:
                tc = t[cand]
                is_obj = hit[cand] >= 0
                off = np.zeros((cand.size, 3), np.float32)
                off[:, 2] = 2e-4
                if is_obj.any():
                    pos = np.searchsorted(obj_sel, cand[is_obj])
                    off[is_obj] = np.stack([nx[pos], ny[pos], nz[pos]], 1) * np.float32(2e-4)
                rays = np.empty((cand.size, 6), np.float32)
                rays[:, 0] = o[0] + tc * dxf[cand] + off[:, 0]
                rays[:, 1] = o[1] + tc * dyf[cand] + off[:, 1]
                rays[:, 2] = o[2] + tc * dzf[cand] + off[:, 2]
                rays[:, 3:] = l
                occ = self.scene.test_occlusions(_tensor(rays), tnear=1e-4).numpy().astype(bool)
                shaded = cand[occ]
                tab_shaded = shaded[hit[shaded] == HIT_TABLE]
                dim = amb / max(float(lit_plane), 1e-6)
                for pl in planes:
                    pl[tab_shaded] *= dim
                if obj_sel.size:
                    lit_mask = np.ones(obj_sel.size, np.float32)
                    lit_mask[np.searchsorted(obj_sel, shaded[hit[shaded] >= 0])] = 0
                    ndl = ndl * lit_mask
                    spec = spec * lit_mask
        if obj_sel.size:
            lit = amb + np.float32(light.diffuse) * ndl
            for c, pl in enumerate(planes):
                pl[obj_sel] = self._albedo_c[c][k] * lit + spec

        depth = t * ((hit != HIT_MISS) & (t <= np.float32(cam.max_depth)))
        labels = np.zeros(H * W, np.uint8)
        labels[obj_sel] = self._label[k]
        cos_view = np.ones((H, W), np.float32) if cos_view is None else cos_view.reshape(H, W)
        return Frame(depth.reshape(H, W), labels.reshape(H, W), [pl.reshape(H, W) for pl in planes], cos_view,
                     hit.reshape(H, W), roi=(int(sel.size), len(self.objects), 0, 0))

    def _table_texture(self, hx: np.ndarray, hy: np.ndarray) -> np.ndarray:
        """The table texture at world points (hx, hy), tiled; any finite value off the table."""
        tex = self.table.texture
        if tex is None:
            return np.ones(hx.shape, np.float32)
        inv = np.float32(1.0 / self.table.texel_m)
        # Nearest texel, tiled (coordinates are finite: rays that miss the planes have t = 0).
        ox, oy = (np.float32(v * inv) for v in self.table.texture_offset)
        return cv2.remap(tex, hx * inv + ox, hy * inv + oy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP)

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
