"""The Assembly view: the kit assembled step by step, target and base in their role colours."""

from __future__ import annotations

import numpy as np

from pvra_viz import roles
from pvra_viz.markup import md_code, md_text
from pvra_viz.viewer import draw
from pvra_viz.viewer.framing import Framing


class AssemblyPanel:
    """Step slider over the kit. At step t the parts order[0..t] stand assembled; the target
    (order[t]) and its base are coloured by role, the rest grey; later parts are hidden unless
    'Show later parts' is on (then drawn faint at their assembled poses)."""

    title = "Assembly"
    root = "/assembly"

    def __init__(self, session) -> None:
        self.session = session
        gui = session.client.gui
        self.folder = gui.add_folder("Assembly")
        with self.folder:
            self.kit_path = gui.add_text("Kit", initial_value="demo", hint="demo, a spec .json or a 6DAPose folder")
            self.open_button = gui.add_button("Open kit", icon=None)
            self.kit_info = gui.add_markdown("")
            self.step = gui.add_slider("Step", min=1, max=2, step=1, initial_value=1)
            self.lift_mm = gui.add_slider("Lift target (mm)", min=0.0, max=60.0, step=1.0, initial_value=0.0)
            self.show_later = gui.add_checkbox("Show later parts", initial_value=False)
            self.show_labels = gui.add_checkbox("Part labels", initial_value=True)
            self.step_info = gui.add_markdown("")
            self.legend = gui.add_html("")
        self.root_frame = session.client.scene.add_frame(self.root, show_axes=False)
        self.meshes: dict = {}
        self.labels: dict = {}

        @self.open_button.on_click
        def _(_event) -> None:
            session.open_kit(self.kit_path.value)

        for handle in (self.step, self.lift_mm, self.show_later, self.show_labels):
            handle.on_update(lambda _event: self.update())
        self.on_kit_changed()

    @property
    def kit(self):
        return self.session.app.kit

    def on_kit_changed(self) -> None:
        """Rebuild the scene nodes for a new kit (the only time meshes are sent)."""
        scene = self.session.client.scene
        for handle in [*self.meshes.values(), *self.labels.values()]:
            handle.remove()
        kit = self.kit
        self.meshes = {name: draw.add_mesh(scene, f"{self.root}/parts/{name}", part.mesh, part.T_root_part, roles.OTHER_RGB)
                       for name, part in kit.parts.items() if name in kit.order}
        self.labels = {}
        for name in kit.order:  # placed beside their part by update()
            self.labels[name] = scene.add_label(f"{self.root}/labels/{name}", name, anchor="center-left",
                                                font_screen_scale=0.9)
        self.kit_info.content = (f"**{md_text(kit.name)}**: {len(kit.parts)} parts, {kit.n_steps} steps  \n"
                                 f"source: {md_code(kit.source or 'built in')}")
        # A slider's max must exceed its min; a one-step kit keeps max 2 and clamps the value.
        self.step.max = max(2, kit.n_steps)
        if self.step.value > kit.n_steps:
            self.step.value = kit.n_steps
        self.update()
        self.frame_camera()

    def frame_camera(self) -> None:
        """Point this tab's camera at the assembled kit from a three-quarter view."""
        kit = self.kit
        corners = np.concatenate([
            (kit.parts[n].T_root_part[:3, :3] @ kit.parts[n].bbox_corners.T).T + kit.parts[n].T_root_part[:3, 3]
            for n in kit.order])
        center = (corners.min(0) + corners.max(0)) / 2
        radius = float(np.linalg.norm(corners.max(0) - corners.min(0))) / 2
        position = center + np.array([1.0, -1.0, 0.7]) / np.linalg.norm([1.0, -1.0, 0.7]) * radius * 3.2
        self.session.camera_placer.place(Framing.looking_at(position, center, up=(0.0, 0.0, 1.0)))

    def update(self) -> None:
        kit = self.kit
        t = min(int(self.step.value), kit.n_steps)
        step = kit.step(t)
        lift = np.eye(4)
        lift[2, 3] = self.lift_mm.value / 1000.0
        for i, name in enumerate(kit.order):
            mesh = self.meshes[name]
            T_root_part = kit.parts[name].T_root_part
            if name == step.target:
                mesh.color, mesh.visible, mesh.opacity = roles.TARGET_RGB, True, None
                T_root_part = lift @ T_root_part
            elif name == step.base:
                mesh.color, mesh.visible, mesh.opacity = roles.BASE_RGB, True, None
            elif i < t:
                mesh.color, mesh.visible, mesh.opacity = roles.OTHER_RGB, True, None
            else:
                mesh.color, mesh.visible, mesh.opacity = roles.OTHER_RGB, bool(self.show_later.value), 0.25
            draw.set_pose(mesh, T_root_part)
            label = self.labels[name]
            label.visible = mesh.visible and bool(self.show_labels.value)
            part = kit.parts[name]
            label.position = (T_root_part @ np.array([part.bbox_max[0], 0.0, (part.bbox_min[2] + part.bbox_max[2]) / 2, 1.0]))[:3]
        rows = []
        for i, name in enumerate(kit.order):
            state = ("target" if name == step.target else "base" if name == step.base
                     else "assembled" if i < t else "later")
            rows.append(f"| {i} | {md_text(name)} | {state} | {kit.parts[name].diameter_mm:.1f} |")
        self.step_info.content = (f"**Step {t} of {kit.n_steps}**: {md_code(step.target)} onto {md_code(step.base)}\n\n"
                                  "| # | part | role | diameter (mm) |\n|---|---|---|---|\n" + "\n".join(rows))
        self.legend.content = draw.legend_html([
            (roles.TARGET_HEX, f"target: {step.target}", "fill"),
            (roles.BASE_HEX, f"base: {step.base}", "fill"),
            (roles.OTHER_HEX, "other assembled parts", "fill"),
        ])

    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.root_frame.visible = active
