"""The 3D layers of one RGB-D sample, drawn in its optical camera frame.

Geometry that does not change between samples (CAD meshes, the camera frustum's shape) is
sent once per kit; a new sample moves nodes (a pose update is a few bytes) and replaces the
point cloud. Every layer is a node under its own group so a toggle is one ``visible`` flip.
Ground truth is dashed; a prediction layer (pvra_viz.predictors.Prediction) will reuse
:meth:`SampleLayers.set_boxes` with ``dashed=False`` under another group.
"""

from __future__ import annotations

import cv2
import numpy as np

from pvra_viz import geometry, roles
from pvra_viz.viewer import draw

POINT_COLOURINGS = ("role", "part", "rgb", "depth")
# Distinct colours for parts when colouring by part (tab10 without the role colours' hues).
PART_PALETTE = np.array([[148, 103, 189], [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207],
                         [44, 160, 44], [255, 187, 120], [152, 223, 138], [197, 176, 213], [196, 156, 148]], np.uint8)
BACKGROUND_DIM = 0.45  # background points keep their own RGB, dimmed, so the roles stand out
FRUSTUM_DEPTH_M = 0.06  # the camera frustum's image plane, this far in front of the sample's camera


def _viser_frustum_volume_scale(fov_y: float, aspect: float) -> float:
    """viser (client/src/CameraFrustumVariants.tsx) divides a frustum's depth by this before applying
    ``scale``; multiplying by it puts the image plane at exactly ``scale`` metres."""
    y = np.tan(fov_y / 2)
    return float(np.cbrt(y * y * aspect / 3.0))


def point_colours(cloud, mode: str) -> np.ndarray:
    """(N, 3) uint8 colours of a PointCloud for a colouring mode."""
    if mode == "role":
        # cv2 scales uint8 in one SIMD pass (rounding, where numpy's float round trip truncated).
        out = cv2.convertScaleAbs(cloud.rgb, alpha=BACKGROUND_DIM).reshape(-1, 3)
        for role in (roles.ROLE_TARGET, roles.ROLE_BASE):
            out[cloud.role == role] = roles.ROLE_RGB[role]
        return out
    if mode == "part":
        out = np.full((len(cloud), 3), 70, np.uint8)
        on_part = cloud.part >= 0
        out[on_part] = PART_PALETTE[cloud.part[on_part] % len(PART_PALETTE)]
        return out
    if mode == "rgb":
        return cloud.rgb
    if mode == "depth":
        z = cloud.xyz[:, 2]
        if len(z) == 0:
            return np.zeros((0, 3), np.uint8)
        lo, hi = np.percentile(z, [1, 99])
        scaled = np.clip((z - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        return _TURBO_RGB[scaled]
    raise ValueError(f"unknown colouring {mode!r}; choose from {POINT_COLOURINGS}")


def depth_colour_image(depth_m: np.ndarray, width: int | None = None) -> np.ndarray:
    """A turbo colour map of a depth image (RGB uint8), resized to ``width``; missing depth is black."""
    if width is not None and depth_m.shape[1] != width:
        height = max(1, round(depth_m.shape[0] * width / depth_m.shape[1]))
        depth_m = cv2.resize(depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
    valid = depth_m > 0
    out = np.zeros((*depth_m.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth_m[valid], [1, 99])
        scaled = np.clip((depth_m - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        out = _TURBO_RGB[scaled]  # a table lookup: cv2.applyColorMap is 10x slower on a busy machine
        out[~valid] = 0
    return out


_TURBO_RGB = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1].copy()


def grid_point_mask(sample, cloud, stride: int) -> np.ndarray:
    """(N,) bool: the points of a display cloud's background grid (drawn ``stride`` times larger):
    the background outside the band around the step's parts, which the grid keeps at every pixel
    (an enlarged point next to a part would cover its edge)."""
    from pvra_viz.datasets.sample import parts_band, role_lut

    band = parts_band(sample.labels, role_lut(sample.kit, sample.step), stride).reshape(-1)
    return (cloud.role == roles.ROLE_BACKGROUND) & ~band[cloud.pixel]


class SampleLayers:
    """The scene nodes of the Dataset view for one browser tab."""

    GROUPS = ("points", "target_box", "assembly_box", "cad", "ghost", "keypoints", "camera")

    def __init__(self, scene, root: str) -> None:
        self.scene = scene
        self.root = root
        self.groups = {g: scene.add_frame(f"{root}/{g}", show_axes=False) for g in self.GROUPS}
        self.cloud_handle = None
        self.grid_handle = None  # the points drawn larger (a thinned background grid), if any
        self._on_grid: np.ndarray | None = None  # (N,) bool of set_cloud's points: those in grid_handle
        self._grid_scale = 1.0
        self.box_handles: dict[str, object] = {}
        self.meshes: dict[str, object] = {}
        self.ghosts: dict[str, object] = {}
        self.keypoint_nodes: dict[tuple[str, int], tuple] = {}  # (pose, index) -> (sphere, label), in the pose's frame
        self.keypoint_frames: dict[str, object] = {}  # pose -> the frame at that pose of the target
        self._keypoints_shown: dict[str, tuple[np.ndarray, float]] = {}
        self.frustum = None
        self._frustum_shape = None
        self._camera_image = None
        self.camera_image_shown = False  # the panel shows it once the browser's camera is away from the sample's
        self.kit = None

    # -- per kit -----------------------------------------------------------------------------
    def set_kit(self, kit) -> None:
        """Send every part's mesh once; samples only move and recolour them."""
        if kit is self.kit:
            return
        for h in [*self.meshes.values(), *self.ghosts.values()]:
            h.remove()
        self.kit = kit
        self.meshes = {name: draw.add_mesh(self.scene, f"{self.root}/cad/{name}", part.mesh, np.eye(4),
                                           roles.OTHER_RGB, opacity=0.35, visible=False)
                       for name, part in kit.parts.items()}
        self.ghosts = {}

    # -- per sample ---------------------------------------------------------------------------
    def set_cloud(self, xyz: np.ndarray, colours: np.ndarray, point_size_m: float,
                  on_grid: np.ndarray | None = None, grid_scale: float = 1.0) -> None:
        """The Points layer. ``on_grid`` (N,) bool: the points of a thinned grid, drawn ``grid_scale``
        times larger so that the grid stays a closed surface (a viser cloud has one point size, so
        they are a second cloud)."""
        xyz = np.asarray(xyz, np.float32)
        colours = np.asarray(colours)
        self._on_grid = None if on_grid is None or not on_grid.any() else np.asarray(on_grid, bool)
        self._grid_scale = grid_scale
        dense = slice(None) if self._on_grid is None else ~self._on_grid
        self.cloud_handle = self._add_cloud("cloud", xyz[dense], colours[dense], point_size_m)
        if self._on_grid is not None:
            self.grid_handle = self._add_cloud("grid", xyz[self._on_grid], colours[self._on_grid],
                                               point_size_m * grid_scale)
        elif self.grid_handle is not None:
            self.grid_handle.remove()
            self.grid_handle = None

    def _add_cloud(self, name: str, xyz: np.ndarray, colours: np.ndarray, point_size_m: float):
        # float32: float16 would round sensor coordinates to ~0.1 mm steps at 0.5 m.
        return self.scene.add_point_cloud(f"{self.root}/points/{name}", xyz, colours, precision="float32",
                                          point_size=point_size_m, point_shape="circle", point_shading="flat")

    def set_colours(self, colours: np.ndarray) -> None:
        """New colours for set_cloud's points (same order)."""
        if self.cloud_handle is None:
            return
        if self._on_grid is None:
            self.cloud_handle.colors = colours
        else:
            self.cloud_handle.colors = colours[~self._on_grid]
            self.grid_handle.colors = colours[self._on_grid]

    def set_point_size(self, point_size_m: float) -> None:
        """The size of a pixel's point; a grid's are drawn set_cloud's ``grid_scale`` times larger."""
        if self.cloud_handle is not None:
            self.cloud_handle.point_size = point_size_m
        if self.grid_handle is not None:
            self.grid_handle.point_size = point_size_m * self._grid_scale

    def set_boxes(self, prefix: str, corners_target_cam: np.ndarray | None, corners_assembly_cam: np.ndarray | None,
                  dashed: bool) -> None:
        """The target box (green) and assembly box (red); None hides one."""
        for key, corners, colour, group in (("target", corners_target_cam, roles.TARGET_BOX_RGB, "target_box"),
                                            ("assembly", corners_assembly_cam, roles.ASSEMBLY_BOX_RGB, "assembly_box")):
            name = f"{self.root}/{group}/{prefix}"
            if corners is None:
                if name in self.box_handles:
                    self.box_handles.pop(name).remove()
                continue
            self.box_handles[name] = draw.add_box(self.scene, name, corners, colour, dashed=dashed)

    def set_cad(self, poses: dict[str, np.ndarray], colours: dict[str, tuple[int, int, int]]) -> None:
        """Show the named parts at T_cam_part, hide the others."""
        for name, handle in self.meshes.items():
            if name in poses:
                draw.set_pose(handle, poses[name])
                handle.color = colours.get(name, roles.OTHER_RGB)
                handle.visible = True
            else:
                handle.visible = False

    def set_ghost(self, part, T_cam_assembled: np.ndarray | None) -> None:
        """The target at its assembled pose, faint, in the target colour (one node per part, kept)."""
        for name, handle in self.ghosts.items():
            if name != part.name:
                handle.visible = False
        if T_cam_assembled is None:
            if part.name in self.ghosts:
                self.ghosts[part.name].visible = False
            return
        if part.name not in self.ghosts:
            self.ghosts[part.name] = draw.add_mesh(self.scene, f"{self.root}/ghost/{part.name}", part.mesh,
                                                   T_cam_assembled, roles.TARGET_RGB, opacity=0.25)
        ghost = self.ghosts[part.name]
        draw.set_pose(ghost, T_cam_assembled)
        ghost.visible = True

    def set_keypoints(self, keypoints_part: np.ndarray | None, T_cam_current: np.ndarray | None,
                      T_cam_assembled: np.ndarray | None, radius_m: float) -> None:
        """The target's keypoints (its own frame) at its current pose (green) and assembled pose
        (red), numbered; None hides a pose.

        The spheres of each pose hang under one frame placed at that pose: a new sample moves two
        frames (a few bytes); spheres are sent again only when the target's keypoints change."""
        for tag, T_cam_pose, colour in (("current", T_cam_current, roles.TARGET_BOX_RGB),
                                        ("assembled", T_cam_assembled, roles.ASSEMBLY_BOX_RGB)):
            frame = self.keypoint_frames.get(tag)
            if frame is None:
                frame = self.keypoint_frames[tag] = self.scene.add_frame(f"{self.root}/keypoints/{tag}", show_axes=False)
            if keypoints_part is None or T_cam_pose is None:
                frame.visible = False
                continue
            draw.set_pose(frame, T_cam_pose)
            frame.visible = True
            shown = self._keypoints_shown.get(tag)
            if shown is not None and shown[1] == radius_m and np.array_equal(shown[0], keypoints_part):
                continue
            self._keypoints_shown[tag] = (np.array(keypoints_part, copy=True), radius_m)
            for i, p in enumerate(keypoints_part):
                nodes = self.keypoint_nodes.get((tag, i))
                if nodes is None:
                    sphere = self.scene.add_icosphere(f"{self.root}/keypoints/{tag}/{i}", radius=radius_m,
                                                      color=colour, position=p, subdivisions=1)
                    label = self.scene.add_label(f"{self.root}/keypoints/{tag}/{i}_label", str(i), position=p,
                                                 font_screen_scale=0.7)
                    self.keypoint_nodes[(tag, i)] = (sphere, label)
                else:
                    if nodes[0].radius != radius_m:
                        nodes[0].radius = radius_m
                    nodes[0].position = nodes[1].position = p
                    nodes[0].visible = nodes[1].visible = True
            for (t, i), nodes in self.keypoint_nodes.items():
                if t == tag and i >= len(keypoints_part):
                    nodes[0].visible = nodes[1].visible = False

    def set_camera(self, K: np.ndarray, width: int, height: int, rgb_small: np.ndarray) -> None:
        """The sample's camera as a frustum textured with its image, at the origin of the frame.
        Same intrinsics as the last sample: only the image is sent (if it is shown, see
        :meth:`show_camera_image`)."""
        fov_y = float(2 * np.arctan2(height / 2, K[1, 1]))
        shape = (round(fov_y, 6), round(width / height, 6))
        self._camera_image = rgb_small
        if self.frustum is not None and self._frustum_shape == shape:
            if self.camera_image_shown:
                self.frustum.image = rgb_small
            return
        if self.frustum is not None:
            self.frustum.remove()
        self._frustum_shape = shape
        self.frustum = self.scene.add_camera_frustum(
            f"{self.root}/camera/frustum", fov=fov_y, aspect=width / height,
            scale=FRUSTUM_DEPTH_M * _viser_frustum_volume_scale(fov_y, width / height),
            image=rgb_small if self.camera_image_shown else None, format="jpeg", jpeg_quality=80,
            thickness=1.5, thickness_units="screen")

    def show_camera_image(self, shown: bool) -> None:
        """Show or hide the image in the frustum (hidden while it would fill the browser's view)."""
        if shown == self.camera_image_shown:
            return
        self.camera_image_shown = shown
        if self.frustum is not None:
            self.frustum.image = self._camera_image if shown else None

    def camera_image_covers(self, position, fov_view: float) -> float:
        """About how much of a browser view's height the frustum's image takes from ``position``
        (this frame's coordinates): its diagonal over the view's height at its distance."""
        if self._frustum_shape is None:
            return 0.0
        fov_y, aspect = self._frustum_shape
        half_h = FRUSTUM_DEPTH_M * np.tan(fov_y / 2)
        diagonal = 2 * half_h * np.hypot(1.0, aspect)
        distance = max(float(np.linalg.norm(np.asarray(position, float) - (0.0, 0.0, FRUSTUM_DEPTH_M))), 1e-6)
        return float(diagonal / (2 * distance * np.tan(fov_view / 2)))

    def set_visible(self, group: str, visible: bool) -> None:
        self.groups[group].visible = visible


def box_corners_cam(part, T_cam_part: np.ndarray) -> np.ndarray:
    """The part's CAD bounding box (part frame, PVN3D corner order) at T_cam_part."""
    return geometry.transform_points(T_cam_part, part.bbox_corners)
