"""The Keypoints view's 3D nodes: the part's mesh at the origin (world = part frame, metres), the
keypoints as numbered spheres coloured by origin, and the gizmo that drags the selected one.

It knows nothing of the store: the panel passes the state to draw and callbacks for the clicks.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Callable

import numpy as np

from pvra_viz.keypoints.annotation import ORIGIN_FPS, ORIGIN_MANUAL
from pvra_viz.viewer import draw
from pvra_viz.viewer.framing import Framing

MESH_RGB = (190, 190, 196)
FPS_RGB = (40, 120, 220)
MANUAL_RGB = (150, 60, 200)
IMPORTED_RGB = (110, 125, 125)
SELECTED_RGB = (250, 200, 20)


class KeypointScene:
    def __init__(self, scene, root: str, lock: threading.RLock, *, on_mesh_click: Callable, on_sphere_click: Callable,
                 on_drag_end: Callable) -> None:
        self.scene = scene
        self.root = root
        self._lock = lock
        self._on_mesh_click = on_mesh_click  # (ray_origin, ray_direction) in the part frame
        self._on_sphere_click = on_sphere_click  # (uid)
        self._on_drag_end = on_drag_end  # (uid, position_m)
        self._drawn_mesh_key = None
        self.mesh_handle = None
        self.spheres: dict[int, object] = {}
        self.labels: dict[int, object] = {}
        self.gizmo = None
        self._gizmo_uid: int | None = None
        self.selected_uid: int | None = None

    def forget_mesh(self) -> None:
        """The next draw sends the mesh again (the kit or part changed)."""
        self._drawn_mesh_key = None

    def apply_opacity(self, value: float) -> None:
        if self.mesh_handle is not None:
            self._apply_opacity(self.mesh_handle, value)

    def _apply_opacity(self, mesh, value: float) -> None:
        mesh.opacity = None if value >= 0.999 else value
        mesh.side = "front" if value >= 0.999 else "double"

    def draw(self, kit, part, state, selected_uid: int | None, flagged: set[int], opacity: float) -> None:
        """Bring the nodes to ``state``: the mesh once per part, spheres moved, added or removed."""
        self.selected_uid = selected_uid
        scene = self.scene
        key = (kit.name, part.name, id(part.mesh))
        if self._drawn_mesh_key != key:
            if self.mesh_handle is not None:
                self.mesh_handle.remove()
            for h in self.spheres.values():
                h.remove()  # its label is a child node and goes with it
            self.spheres, self.labels = {}, {}
            if self.gizmo is not None:
                self.gizmo.remove()
                self.gizmo = None
            self.mesh_handle = draw.add_mesh(scene, f"{self.root}/mesh", part.mesh, np.eye(4), MESH_RGB)
            self._apply_opacity(self.mesh_handle, opacity)

            @self.mesh_handle.on_click
            def _(event) -> None:
                self._on_mesh_click(event.ray_origin, event.ray_direction)

            self._drawn_mesh_key = key
        radius = float(np.clip(0.02 * part.diameter_m, 0.4e-3, 3e-3))
        seen = set()
        for i, kp in enumerate(state.keypoints):
            seen.add(kp.uid)
            selected = kp.uid == self.selected_uid
            colour = SELECTED_RGB if selected else (FPS_RGB if kp.origin == ORIGIN_FPS else
                                                    MANUAL_RGB if kp.origin == ORIGIN_MANUAL else IMPORTED_RGB)
            sphere = self.spheres.get(kp.uid)
            if sphere is None:
                sphere = scene.add_icosphere(f"{self.root}/kp/{kp.uid}", radius=radius, color=colour, subdivisions=2,
                                             position=kp.position)
                uid = kp.uid

                @sphere.on_click
                def _(_event, uid=uid) -> None:
                    self._on_sphere_click(uid)

                self.spheres[kp.uid] = sphere
                self.labels[kp.uid] = scene.add_label(f"{self.root}/kp/{kp.uid}/label", "", position=(0.0, 0.0, radius * 1.5),
                                                      anchor="bottom-left", font_screen_scale=0.9)
            else:
                sphere.position = kp.position
                sphere.color = colour
            sphere.scale = 1.4 if selected else 1.0
            text = f"#{i}" + (" !" if i in flagged else "") + (" (fixed)" if kp.fixed else "")
            if self.labels[kp.uid].text != text:
                self.labels[kp.uid].text = text
        for uid in [u for u in self.spheres if u not in seen]:
            self.labels.pop(uid)
            self.spheres.pop(uid).remove()
        self._place_gizmo(part, state)

    def _place_gizmo(self, part, state) -> None:
        uid = self.selected_uid
        if uid is None:
            if self.gizmo is not None:
                self.gizmo.visible = False
            return
        kp = state.keypoints[state.index_of(uid)]
        if self.gizmo is None:
            self.gizmo = self.scene.add_transform_controls(
                f"{self.root}/gizmo", scale=float(0.3 * part.diameter_m), disable_rotations=True,
                depth_test=False, opacity=0.8, position=kp.position)
            self.gizmo.on_update(self._gizmo_update)
        self.gizmo.visible = True
        self._gizmo_uid = uid
        if not np.allclose(self.gizmo.position, kp.position, atol=1e-12):
            self.gizmo.position = kp.position

    async def _gizmo_update(self, event) -> None:
        """A gizmo drag's phase. async: the phases arrive in order on the event loop; the edit
        itself (a closest-point query and a draft write) runs on a worker thread. No lock here: a
        thread lock taken on the event loop stalls every tab while another thread holds it (a
        refresh waiting for the store during a long FPS), and the two reads below are single
        attribute and dict reads, whole under the GIL."""
        drag_uid = self._gizmo_uid
        sphere = self.spheres.get(drag_uid) if drag_uid is not None else None
        position = np.array(event.target.position, dtype=float)
        if event.phase == "end" and drag_uid is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._on_drag_end, drag_uid, position)
        elif sphere is not None:
            sphere.position = position

    def frame_camera(self, placer, part) -> None:
        """Point a tab's camera (its :class:`~pvra_viz.viewer.framing.CameraPlacer`) at the part
        from a three-quarter view."""
        centre = (part.bbox_min + part.bbox_max) / 2
        direction = np.array([1.0, -1.2, 0.8])
        position = centre + direction / np.linalg.norm(direction) * part.diameter_m * 1.9
        placer.place(Framing.looking_at(position, centre, up=(0.0, 0.0, 1.0)))
