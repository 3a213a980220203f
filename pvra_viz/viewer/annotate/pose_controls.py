"""The Annotate view's *Pose (camera frame)* folder: the chosen part's pose typed as scene_gt.json
writes it (origin in mm, angles about the camera's x, y, z in degrees) and nudged along or about
the camera's axes. viser has no keyboard events (its issue 691), so bop_toolkit's key nudges are
buttons here, in the same camera-frame axes. Every change is one edit of the panel's PoseStore."""

from __future__ import annotations

import numpy as np

from pvra_viz import geometry

NUDGES = ("-x", "+x", "-y", "+y", "-z", "+z")
POSE_LIMIT_MM = 10_000.0         # a typed position farther than 10 m from the camera is a typo


class PoseControls:
    """The folder's controls (``panel``: the AnnotatePanel, whose chosen part they move)."""

    def __init__(self, panel, gui) -> None:
        self.panel = panel
        with gui.add_folder("Pose (camera frame)", expand_by_default=False):
            self.pose_mm = gui.add_vector3("Position (mm)", (0.0, 0.0, 0.0), step=0.1,
                                           min=(-POSE_LIMIT_MM,) * 3, max=(POSE_LIMIT_MM,) * 3,
                                           hint="the part's origin in the camera frame (scene_gt.json's cam_t_m2c)")
            self.pose_deg = gui.add_vector3("Rotation (deg)", (0.0, 0.0, 0.0), step=0.1,
                                            min=(-360.0,) * 3, max=(360.0,) * 3,
                                            hint="the part's rotation in the camera frame: angles about the "
                                                 "camera's x, then y, then z axis")
            self.set_pose_button = gui.add_button("Set pose", hint="put the part exactly at the typed pose")
            self.step_mm = gui.add_number("Nudge (mm)", initial_value=2.0, min=0.1, max=100.0, step=0.1)
            self.step_deg = gui.add_number("Nudge (deg)", initial_value=5.0, min=0.1, max=90.0, step=0.1)
            self.move_buttons = gui.add_button_group("Move", NUDGES, hint="along the camera's axes (x right, "
                                                     "y down, z away)")
            self.turn_buttons = gui.add_button_group("Turn", NUDGES, hint="about the camera's axes, through "
                                                     "the part's centre")
        self.set_pose_button.on_click(lambda _e: self.set_typed_pose())
        self.move_buttons.on_click(lambda e: self.nudge(e.target.value, turn=False))
        self.turn_buttons.on_click(lambda e: self.nudge(e.target.value, turn=True))

    def show(self, T: np.ndarray | None) -> None:
        """The fields set to the chosen part's pose (left as they are while it has none)."""
        from scipy.spatial.transform import Rotation

        if T is None:
            return
        self.pose_mm.value = tuple(round(float(x), 3) for x in T[:3, 3] * 1000.0)
        self.pose_deg.value = tuple(round(float(x), 3)
                                    for x in Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True))

    def set_typed_pose(self) -> bool:
        """The chosen part put at the typed pose (one edit), placed or not before."""
        from scipy.spatial.transform import Rotation

        panel = self.panel
        if panel.frame is None:
            return False
        R = Rotation.from_euler("xyz", np.asarray(self.pose_deg.value, float), degrees=True).as_matrix()
        return panel._set(panel.part.value, geometry.make_T(R, np.asarray(self.pose_mm.value, float) / 1000.0), "manual")

    def nudge(self, axis: str, turn: bool) -> bool:
        """The chosen part moved by *Nudge (mm)* along, or turned by *Nudge (deg)* about, a camera
        axis ("+x", "-z", ...): one edit. A turn pivots on the part's centre, where the eye expects."""
        from scipy.spatial.transform import Rotation

        panel, part = self.panel, self.panel.part.value
        T = panel.poses().get(part) if panel.frame is not None else None
        if T is None:
            panel.session.notify("Nothing to move", f"place {part} first (Place on click)", error=True)
            return False
        direction = np.zeros(3)
        direction["xyz".index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
        if not turn:
            return panel._set(part, geometry.make_T(T[:3, :3], T[:3, 3] + direction * self.step_mm.value / 1000.0), "manual")
        R = Rotation.from_rotvec(direction * np.deg2rad(self.step_deg.value)).as_matrix()
        centre = T[:3, :3] @ panel.recording.kit.parts[part].mesh.bounding_box.centroid + T[:3, 3]
        return panel._set(part, geometry.make_T(R @ T[:3, :3], R @ (T[:3, 3] - centre) + centre), "manual")
