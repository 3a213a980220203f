"""BOP's ground-truth info and masks of a posed object, from its CAD model and the observed depth.

What bop_toolkit's ``scripts/calc_gt_info.py`` and ``scripts/calc_gt_masks.py`` compute with an
OpenGL renderer, computed here by exact ray casting (open3d's RaycastingScene), per ground-truth
pose, with its definitions (``../shared/notes/formats.md``, section 2):

- the object alone is rendered on a canvas three times the image (the image in its middle), so a
  part cut off by the image border still counts; rays are cast only inside the projection of its
  bounding box, so a small object costs a few thousand rays, not 3 x 3 images;
- depths become *distances* (``sqrt(X^2 + Y^2 + Z^2)``, bop_toolkit's ``depth_im_to_dist_im_fast``:
  pixel centres at integer coordinates);
- a pixel is visible (``visibility.py``, bop19 mode) where the object is rendered and its rendered
  distance is at most ``delta`` (15 mm) behind the observed one, or nothing was observed there;
- ``px_count_all``: rendered pixels on the large canvas; ``px_count_valid``: rendered pixels of the
  image with observed depth; ``px_count_visib``: visible pixels; ``visib_fract`` the ratio of the
  last to the first (0 for none);
- ``bbox_obj`` (of the large render, in image coordinates, not clipped) and ``bbox_visib`` as
  ``calc_2d_bbox`` writes them, ``(x, y, w = max - min, h)``, both ``[-1, -1, -1, -1]`` when no
  pixel is visible.

Units: poses and depths in metres here, the counts in pixels; ``delta_mm`` in mm, as BOP states it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pvra_viz import geometry

DELTA_MM = 15.0  # bop_toolkit's calc_gt_info default tolerance
NO_BBOX = [-1, -1, -1, -1]


@dataclass
class PoseInfo:
    """One ground-truth pose of one image: its scene_gt_info.json entry and its two masks."""

    entry: dict           # px_count_all, px_count_valid, px_count_visib, visib_fract, bbox_obj, bbox_visib
    mask: np.ndarray      # (H, W) bool: the object's silhouette in the image, ignoring everything else
    mask_visib: np.ndarray  # (H, W) bool: the part of it the depth says is visible
    distance_mm: np.ndarray  # (H, W) the model's rendered distance from the camera centre, 0 off it
    box: tuple[slice, slice] = (slice(0, 0), slice(0, 0))  # (rows, columns) holding every rendered pixel


class ModelCaster:
    """One CAD model (vertices in its own frame, metres) ready for ray casting; made once per part."""

    def __init__(self, vertices_m: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = np.asarray(vertices_m, np.float64)
        self.faces = np.asarray(faces, np.int64)
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self._scene = None

    @classmethod
    def of_mesh(cls, mesh) -> ModelCaster:
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces))

    @property
    def scene(self):
        if self._scene is None:  # open3d only when a ray is cast
            self._scene = geometry.raycasting_scene(self.vertices, self.faces)
        return self._scene

    def render_depth(self, K: np.ndarray, width: int, height: int, T_cam_obj: np.ndarray,
                     pad: bool = True, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, depth_m) of every pixel where the model at ``T_cam_obj`` is seen, u and v in image
        coordinates; with ``pad`` on the canvas of 3 x the image (u in -W .. 2W - 1), else the image.
        ``stride`` > 1: only the pixels whose u and v are multiples of it (a coarser rendering on
        the same grid for every pose)."""
        import open3d as o3d

        K = np.asarray(K, float)
        lo_u, hi_u = (-width, 2 * width - 1) if pad else (0, width - 1)
        lo_v, hi_v = (-height, 2 * height - 1) if pad else (0, height - 1)
        corners = geometry.transform_points(T_cam_obj, self.corners)
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
        if not (corners[:, 2] > 1e-6).any():
            return empty  # behind the camera
        if (corners[:, 2] > 1e-6).all():  # the projected box bounds the silhouette
            uv = corners[:, :2] / corners[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
            lo_u, hi_u = max(lo_u, int(np.floor(uv[:, 0].min()))), min(hi_u, int(np.ceil(uv[:, 0].max())))
            lo_v, hi_v = max(lo_v, int(np.floor(uv[:, 1].min()))), min(hi_v, int(np.ceil(uv[:, 1].max())))
        if lo_u > hi_u or lo_v > hi_v:
            return empty
        if stride > 1:
            lo_u, lo_v = -(-lo_u // stride) * stride, -(-lo_v // stride) * stride  # up to the grid
            if lo_u > hi_u or lo_v > hi_v:
                return empty
        if pad:
            u, v = np.meshgrid(np.arange(lo_u, hi_u + 1, stride), np.arange(lo_v, hi_v + 1, stride))
            u, v = u.ravel(), v.ravel()
            d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)  # optical z = 1
        else:  # the image's rays, made once per camera (Snap renders a hundred poses in one image)
            d_cam = image_rays(K, width, height).directions[lo_v: hi_v + 1: stride, lo_u: hi_u + 1: stride]
            box_width = d_cam.shape[1]
            d_cam = d_cam.reshape(-1, 3)
        T_obj_cam = geometry.invert_T(T_cam_obj)
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = T_obj_cam[:3, 3]
        rays[:, 3:] = d_cam @ T_obj_cam[:3, :3].T  # the ray parameter stays the optical depth
        t_hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = np.isfinite(t_hit) & (t_hit > 0)
        if pad:
            return u[hit], v[hit], t_hit[hit].astype(np.float32)
        row, col = np.divmod(np.flatnonzero(hit), box_width)  # the pixels hit, from their place in the box
        return lo_u + col * stride, lo_v + row * stride, t_hit[hit].astype(np.float32)


@dataclass(frozen=True)
class ImageRays:
    """Per pixel of an image (pixel centres at integers): ``directions`` (H, W, 3), the ray at
    optical depth 1 (``((u - cx) / fx, (v - cy) / fy, 1)``), and ``norms`` (H, W), its length (the
    distance from the camera centre per unit of depth); float64, read-only."""

    directions: np.ndarray
    norms: np.ndarray


_IMAGE_RAYS: dict[tuple, ImageRays] = {}
_IMAGE_RAYS_KEPT = 4  # cameras (an image at 640x480 takes 9.8 MB)


def image_rays(K: np.ndarray, width: int, height: int) -> ImageRays:
    """The image's :class:`ImageRays`, made once per (K, size) and shared (by every thread: a race
    makes them twice, with the same values)."""
    K = np.asarray(K, float)
    key = (K.tobytes(), int(width), int(height))
    rays = _IMAGE_RAYS.get(key)
    if rays is None:
        u, v = np.arange(width)[None, :], np.arange(height)[:, None]
        # The same float64 arithmetic, element for element, as render_depth's and ray_norms' own.
        xn, yn = np.broadcast_arrays((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
        directions = np.stack([xn, yn, np.ones(xn.shape)], -1)
        norms = ray_norms(K, u, v)
        directions.flags.writeable = norms.flags.writeable = False
        rays = ImageRays(directions, norms)
        if len(_IMAGE_RAYS) >= _IMAGE_RAYS_KEPT:
            _IMAGE_RAYS.clear()
        _IMAGE_RAYS[key] = rays
    return rays


def distance_image(depth: np.ndarray, K: np.ndarray, u0: int = 0, v0: int = 0) -> np.ndarray:
    """Depth (along the optical axis) to distance from the camera centre, per pixel, same unit
    (``depth`` may be a crop of the image whose top-left pixel is (u0, v0))."""
    h, w = depth.shape
    return depth * ray_norms(K, np.arange(u0, u0 + w)[None, :], np.arange(v0, v0 + h)[:, None])


def ray_norms(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distance from the camera centre per unit of depth at pixels (u, v) (arrays that broadcast:
    scattered pixels, or a row and a column of an image)."""
    K = np.asarray(K, float)
    xn, yn = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    return np.sqrt(xn ** 2 + yn ** 2 + 1.0)


def bbox_2d(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """bop_toolkit's calc_2d_bbox (not clipped): [x_min, y_min, x_max - x_min, y_max - y_min]."""
    if len(xs) == 0:
        return list(NO_BBOX)
    x0, y0 = int(np.min(xs)), int(np.min(ys))
    return [x0, y0, int(np.max(xs)) - x0, int(np.max(ys)) - y0]


def visible_mask(dist_observed: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """bop19 visibility: rendered, and at most ``delta`` behind the observation or unobserved."""
    diff = dist_model.astype(np.float32) - dist_observed.astype(np.float32)
    return ((diff <= delta) | (dist_observed == 0)) & (dist_model > 0)


def pose_info(caster: ModelCaster, T_cam_obj: np.ndarray, K: np.ndarray, depth_m: np.ndarray,
              delta_mm: float = DELTA_MM, dist_observed_mm: np.ndarray | None = None) -> PoseInfo:
    """The scene_gt_info.json entry and masks of one pose in one image (``depth_m``: observed, metres,
    0 = none). ``dist_observed_mm``: the image's distance image when the caller has it (one per image)."""
    height, width = depth_m.shape
    if dist_observed_mm is None:
        dist_observed_mm = distance_image(depth_m.astype(np.float64) * 1000.0, K)
    u, v, depth = caster.render_depth(K, width, height, T_cam_obj)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ui, vi = u[inside], v[inside]
    # Every per-pixel step runs on the box of the rendered pixels (off it the model is not drawn
    # and nothing is visible): a part covers a few percent of a frame.
    rows, cols = (slice(int(vi.min()), int(vi.max()) + 1), slice(int(ui.min()), int(ui.max()) + 1)) if len(ui) \
        else (slice(0, 0), slice(0, 0))
    depth_crop = np.zeros((rows.stop - rows.start, cols.stop - cols.start), np.float64)
    depth_crop[vi - rows.start, ui - cols.start] = depth[inside].astype(np.float64) * 1000.0
    dist_crop = distance_image(depth_crop, K, cols.start, rows.start)
    observed_crop = dist_observed_mm[rows, cols]
    visib_crop = visible_mask(observed_crop, dist_crop, delta_mm)
    mask_crop = dist_crop > 0
    dist_model = np.zeros((height, width), np.float64)
    dist_model[rows, cols] = dist_crop
    visib, mask = np.zeros((height, width), bool), np.zeros((height, width), bool)
    visib[rows, cols], mask[rows, cols] = visib_crop, mask_crop
    n_all, n_visib = int(len(u)), int(visib_crop.sum())
    ys, xs = np.nonzero(visib_crop)
    entry = {"bbox_obj": bbox_2d(u, v) if n_visib else list(NO_BBOX),
             "bbox_visib": bbox_2d(xs + cols.start, ys + rows.start),
             "px_count_all": n_all,
             "px_count_valid": int((observed_crop[mask_crop] > 0).sum()),
             "px_count_visib": n_visib,
             "visib_fract": float(n_visib / n_all) if n_all else 0.0}
    return PoseInfo(entry, mask, visib, dist_model, (rows, cols))


def image_info(casters: list[ModelCaster], poses: list[np.ndarray], K: np.ndarray, depth_m: np.ndarray,
               delta_mm: float = DELTA_MM) -> list[PoseInfo]:
    """Every pose of one image (scene_gt.json's list, in its order)."""
    dist = distance_image(depth_m.astype(np.float64) * 1000.0, K)
    return [pose_info(c, T, K, depth_m, delta_mm, dist) for c, T in zip(casters, poses)]
