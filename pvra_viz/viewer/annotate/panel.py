"""The Annotate view: every part's 6-DoF pose in recorded frames, placed on the frame's points,
snapped to the depth, assembly-aware; saved as the BOP scene's scene_gt.json.

One frame at a time (a BOP scene = an assembly step, an image of it). For the chosen part:
*Place on click* then a click on the frame's points drops it there (oriented as in the previous
frame, else upright to the camera); the gizmo, a typed pose or the nudge buttons (*Pose*, camera
axes) move it; *Snap* fits it to the depth (:mod:`pvra_viz.annotation.snap`, bounded); *Place
assembled on the base* puts every part assembled before the step on the base by the kit's
relations and snaps them as one body; *From the previous frame* starts every part from the
previous image's poses and snaps each. Every
change is one undoable edit of the app's PoseStore (shared by the tabs, autosaved as a draft in
the scene); *Save* writes scene_gt.json (or scene_gt.annotated.json beside one this app did not
write) and the provenance. The quality meter: per part, the share of its pixels whose depth
agrees, the mean residual, the visible fraction; the pixels that contradict the pose are drawn
magenta on the points.

Writes go only into a dataset inside the app's write roots (``--annotate DATA`` adds one).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from pvra_viz import geometry, roles
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.viewer import draw
from pvra_viz.viewer.annotate.pose_controls import PoseControls
from pvra_viz.viewer.framing import Framing

CONTRADICT_RGB = (230, 0, 200)   # magenta: no role, box or CAD colour uses it
POINT_SIZE_M = 0.002
MAX_POINTS = 60_000
CLICK_RADIUS_PX = 6.0            # a click picks the nearest frame point within this many pixels of its ray
FLAGGED = "flagged: "            # a pose note's start when a propagation left it for a look


class AnnotatePanel:
    title = "Annotate"
    root = "/annotate"
    up_direction = "-y"

    def __init__(self, session) -> None:
        self.session = session
        self.app = session.app
        self._lock = threading.RLock()
        self.recording = None
        self.frame = None
        self.quality: dict[str, object] = {}
        self._syncing = False
        self._placing = False
        self._casters: dict[str, object] = {}
        self._snapper = None
        self.flagged: list[tuple[int, int]] = []  # (step, image) the last propagation flagged for a look
        scene = session.client.scene
        self.root_frame = scene.add_frame(self.root, show_axes=False)
        self.cloud = None
        self.contradicting = None
        self.meshes: dict[str, object] = {}
        self.gizmo = None
        gui = session.client.gui
        self.folder = gui.add_folder("Annotate")
        with self.folder:
            self.path = gui.add_text("Capture dataset", initial_value=str(getattr(self.app, "annotate_data", "") or ""),
                                     hint="a BOP dataset (pvra-viz import-frames) inside the app's write roots")
            self.open_button = gui.add_button("Open capture")
            self.info = gui.add_markdown("No capture open: start the app with `--annotate DATA` (a BOP dataset from "
                                         "`pvra-viz import-frames`), or type one inside its write roots.")
            self.step = gui.add_slider("Scene (step)", min=1, max=2, step=1, initial_value=1)
            self.image = gui.add_slider("Image", min=0, max=1, step=1, initial_value=0)
            self.part = gui.add_dropdown("Part", ["-"], initial_value="-")
            self.place = gui.add_button("Place on click", hint="then click the frame's points where the part is")
            self.snap_button = gui.add_button("Snap")
            self.assembled_button = gui.add_button("Place assembled on the base")
            self.pose_controls = PoseControls(self, gui)
            self.previous_button = gui.add_button("From the previous frame")
            self.propagate_button = gui.add_button("Propagate to the scene",
                                                   hint="this image's poses to every image of the scene without any: "
                                                        "through the camera poses where the scene has them, else image "
                                                        "by image; each snapped, a large correction flagged")
            self.flagged_button = gui.add_button("Next flagged image", disabled=True)
            self.undo_button = gui.add_button("Undo")
            self.redo_button = gui.add_button("Redo")
            self.save_button = gui.add_button("Save scene_gt.json")
            self.meter = gui.add_markdown("")
        self._wire()

    # -- wiring -----------------------------------------------------------------------------------
    def _wire(self) -> None:
        self.open_button.on_click(lambda _e: self.open(self.path.value))
        self.step.on_update(lambda _e: self._syncing or self.show(int(self.step.value), 0))
        self.image.on_update(lambda _e: self._syncing or self.show(int(self.step.value), int(self.image.value)))
        self.part.on_update(lambda _e: self._syncing or self._redraw())
        self.place.on_click(lambda _e: self._arm_placing())
        self.snap_button.on_click(lambda _e: self.snap(self.part.value))
        self.assembled_button.on_click(lambda _e: self.place_assembled())
        self.previous_button.on_click(lambda _e: self.from_previous())
        self.propagate_button.on_click(lambda _e: self.propagate())
        self.flagged_button.on_click(lambda _e: self.next_flagged())
        self.undo_button.on_click(lambda _e: self._history(back=True))
        self.redo_button.on_click(lambda _e: self._history(back=False))
        self.save_button.on_click(lambda _e: self.save())
        self._unsubscribe = self.app.poses.subscribe(self._changed)
        self.session.on_disconnect.append(self._unsubscribe)

    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.root_frame.visible = active
        if active and self.recording is None and self.path.value.strip():
            self.open(self.path.value)

    def on_kit_changed(self) -> None:
        pass  # a capture carries its own kit

    # -- opening ----------------------------------------------------------------------------------
    def open(self, path: str) -> bool:
        from pvra_viz.annotation.frames import Recording
        from pvra_viz.datasets import DatasetError

        try:
            root = self.app.write_roots.check(Path(path.strip()).expanduser(), "Capture dataset")
            recording = Recording(root)
        except (DatasetError, ValueError, OSError) as e:  # WriteRefused is a ValueError: said, nothing changes
            self.session.notify("Cannot open the capture", str(e), error=True)
            self.info.content = f"**Cannot open** {md_code(path)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        with self._lock:
            self.recording = recording
            counts = ", ".join(f"step {s}: {len(recording.images[s])}" for s in recording.steps)
            self.info.content = (f"Kit **{md_text(recording.kit.name)}**, {md_code(recording.root)}: {counts} images. "
                                 "Changes are kept as a draft in each scene; *Save* writes scene_gt.json.")
            self._syncing = True
            try:
                self.step.min, self.step.max = min(recording.steps), max(max(recording.steps), min(recording.steps) + 1)
                self.step.value = recording.steps[0]
            finally:
                self._syncing = False
        self.show(recording.steps[0], 0)
        return True

    def open_sample(self, path: str | Path, sample_id: str, part: str | None = None) -> bool:
        """Open the dataset (if it is not the one open) on the sample ``'<scene>/<image>'`` (the BOP
        reader's id), with ``part`` chosen: how the Failures view's label check hands a suspect
        label over. Refusals (outside the write roots, no such image) are said, nothing changes."""
        import re

        m = re.fullmatch(r"(\d+)/(\d+)", str(sample_id))
        if m is None:
            self.session.notify("Cannot annotate", f"sample {sample_id!r} is not a BOP '<scene>/<image>' id", error=True)
            return False
        step, image = int(m.group(1)), int(m.group(2))
        if self.recording is None or Path(self.recording.root).resolve() != Path(path).expanduser().resolve():
            self.path.value = str(path)
            if not self.open(str(path)):
                return False
        if image not in self.recording.images.get(step, []):
            self.session.notify("Cannot annotate", f"{self.recording.root}: no image {image} in scene {step}", error=True)
            return False
        self.show(step, self.recording.images[step].index(image))
        if part is not None and part in self.part.options:
            self.part.value = part
        return True

    def show(self, step: int, image: int) -> None:
        from pvra_viz.datasets.sample import SampleError

        with self._lock:
            rec = self.recording
            if rec is None:
                return
            step = step if step in rec.scenes else rec.steps[0]
            images = rec.images[step]
            if not images:
                self.info.content = f"Scene {step} has no images."
                return
            position = int(np.clip(image, 0, len(images) - 1))
            self._syncing = True
            try:
                self.step.value = step
                self.image.max = max(len(images) - 1, 1)
                self.image.value = position
                st = rec.kit.step(step)
                parts = [st.target, st.base, *[p for p in st.assembled if p != st.base], *st.pending]
                self.part.options = parts
                if self.part.value not in parts:
                    self.part.value = st.target
            finally:
                self._syncing = False
            try:
                self.frame = rec.frame(step, images[position])
            except Exception as e:  # SampleError names the file; anything else is that frame's too
                self.frame = None
                if not isinstance(e, SampleError):
                    e = f"{type(e).__name__}: {e}"
                self.session.notify("Cannot read the frame", str(e), error=True)
                self.meter.content = f"**Cannot read the frame**: {md_text(e, MAX_MESSAGE_CHARS)}"
                return
            self.app.poses.get(self.frame.scene, rec.kit)
            self._draw_points()
            self._redraw()
            self.session.camera_placer.place(Framing.looking_at(np.zeros(3), np.array([0.0, 0.0, 0.5]),
                                                                np.array([0.0, -1.0, 0.0])))

    # -- the frame's points --------------------------------------------------------------------------
    def _frame_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xyz (N, 3), rgb (N, 3), pixel index (N,)) of the frame's valid depth, on a grid."""
        from pvra_viz.datasets.sample import backproject

        f = self.frame
        v, u = np.nonzero(f.depth_m > 0)
        stride = max(1, int(np.ceil(np.sqrt(len(u) / MAX_POINTS))))
        keep = (u % stride == 0) & (v % stride == 0)
        u, v = u[keep], v[keep]
        return (backproject(f.K, u, v, f.depth_m[v, u]).astype(np.float32), f.rgb[v, u], v * f.depth_m.shape[1] + u)

    def _draw_points(self) -> None:
        xyz, rgb, pixels = self._frame_points()
        self._points = (xyz, pixels, rgb)
        scene = self.session.client.scene
        self.cloud = scene.add_point_cloud(f"{self.root}/points", xyz, rgb, point_size=POINT_SIZE_M,
                                           precision="float32", point_shape="circle")

    # -- drawing the parts ------------------------------------------------------------------------------
    def _changed(self, scene: Path, image: int, part: str) -> None:
        """A PoseStore edit (from any tab): redraw if it is this tab's frame."""
        with self._lock:
            if self.frame is not None and Path(scene) == self.frame.scene.resolve() and image == self.frame.image:
                self._redraw()

    def poses(self, frame=None) -> dict[str, np.ndarray]:
        """The poses of ``frame``'s image (default: the image shown)."""
        frame = frame or self.frame
        annotation = self.app.poses.get(frame.scene)
        return {part: entry.T for part, entry in annotation.frames.get(frame.image, {}).items()}

    def _redraw(self) -> None:
        from pvra_viz.annotation.quality import depth_agreement
        from pvra_viz.datasets.gt_info import ModelCaster, distance_image

        with self._lock:
            if self.frame is None:
                return
            kit, f = self.recording.kit, self.frame
            st = kit.step(f.step)
            poses = self.poses()
            scene = self.session.client.scene
            dist = distance_image(f.depth_m.astype(float) * 1000.0, f.K)
            lines, flags, contradicting = [], [], np.zeros(f.depth_m.shape, bool)
            tint = np.zeros(f.depth_m.shape + (3,), np.uint8)  # the role colour of the part each agreeing pixel is
            tinted = np.zeros(f.depth_m.shape, bool)
            self.quality = {}
            for name in kit.order:
                T = poses.get(name)
                if T is None:
                    if name in self.meshes:
                        self.meshes[name].visible = False
                    continue
                colour = roles.TARGET_RGB if name == st.target else roles.BASE_RGB if name == st.base else roles.OTHER_RGB
                if name not in self.meshes:
                    self.meshes[name] = draw.add_mesh(scene, f"{self.root}/parts/{name}", kit.parts[name].mesh, T, colour,
                                                      opacity=0.6)
                elif tuple(self.meshes[name].color) != tuple(colour):  # another scene: another role
                    self.meshes[name].color = colour
                draw.set_pose(self.meshes[name], T)
                self.meshes[name].visible = True
                caster = self._casters.setdefault(name, ModelCaster.of_mesh(kit.parts[name].mesh))
                q = self.quality[name] = depth_agreement(caster, T, f.K, f.depth_m, dist_observed_mm=dist)
                contradicting |= q.contradicting
                tint[q.agreeing] = colour
                tinted |= q.agreeing
                entry = self.app.poses.get(f.scene).pose(f.image, name)
                if entry.note.startswith(FLAGGED):
                    flags.append(f"- **{md_text(name)}** flagged for a look: {md_text(entry.note[len(FLAGGED):], 300)}")
                lines.append(f"| {md_text(name)} | {md_text(entry.source)} | "
                             + ("-" if q.agreement is None else f"{q.agreement:.0%}") + " | "
                             + ("-" if q.residual_mm is None else f"{q.residual_mm:.1f}") + f" | {q.visib_fract:.0%} |")
            table = ["| part | pose | depth agrees | residual (mm) | visible |", "|---|---|---|---|---|", *lines] if lines \
                else ["No part placed in this frame yet: choose a part, *Place on click*, then click its points."]
            self.meter.content = (f"**{md_code(f.id)}** (step {f.step}: target {md_text(st.target)} on "
                                  f"{md_text(st.base)})\n\n" + "\n".join(table) + "".join(f"\n{x}" for x in flags))
            self._draw_contradicting(contradicting)
            self._tint_points(tint, tinted)
            self._place_gizmo(poses.get(self.part.value))
            self.pose_controls.show(poses.get(self.part.value))

    def _tint_points(self, tint: np.ndarray, tinted: np.ndarray) -> None:
        """The frame's points, those a placed part's pose agrees with in its role colour (half
        and half with the photo): the model and the points it covers coincide in depth, so the
        points show where the part is and how much of it the depth confirms."""
        xyz, pixels, rgb = self._points
        on = tinted.reshape(-1)[pixels]
        colours = rgb.copy()
        colours[on] = ((rgb[on].astype(np.uint16) + tint.reshape(-1, 3)[pixels[on]]) // 2).astype(np.uint8)
        self.cloud.colors = colours

    def _draw_contradicting(self, mask: np.ndarray) -> None:
        from pvra_viz.datasets.sample import backproject

        f = self.frame
        v, u = np.nonzero(mask)
        xyz = backproject(f.K, u, v, f.depth_m[v, u]).astype(np.float32) if len(u) else np.zeros((0, 3), np.float32)
        self.contradicting = self.session.client.scene.add_point_cloud(
            f"{self.root}/contradicting", xyz, np.tile(np.array(CONTRADICT_RGB, np.uint8), (len(xyz), 1)),
            point_size=POINT_SIZE_M * 1.6, precision="float32", point_shape="circle")

    def _place_gizmo(self, T: np.ndarray | None) -> None:
        scene = self.session.client.scene
        if T is None:
            if self.gizmo is not None:
                self.gizmo.visible = False
            return
        if self.gizmo is None:
            self.gizmo = scene.add_transform_controls(f"{self.root}/gizmo", scale=0.08)

            @self.gizmo.on_update
            def _(event) -> None:
                self._gizmo_moved(getattr(event, "phase", "end"))

        self._gizmo_syncing = True
        draw.set_pose(self.gizmo, T)
        self.gizmo.visible = True
        self._gizmo_syncing = False

    def _gizmo_moved(self, phase: str) -> None:
        """While dragging the part follows the gizmo; the drag's end is one edit."""
        frame = self.frame
        if getattr(self, "_gizmo_syncing", False) or frame is None:
            return
        from scipy.spatial.transform import Rotation

        w, x, y, z = np.asarray(self.gizmo.wxyz, float)
        T = geometry.make_T(Rotation.from_quat([x, y, z, w]).as_matrix(), np.asarray(self.gizmo.position, float))
        part = self.part.value
        if phase != "end":
            if part in self.meshes:
                draw.set_pose(self.meshes[part], T)
            return
        self._set(part, T, "manual", frame=frame)

    # -- edits ------------------------------------------------------------------------------------------
    def _set(self, part: str, T: np.ndarray, source: str, quality=None, frame=None) -> bool:
        """One edit of ``frame``'s image (default: the image shown). Callbacks run on viser's
        threads: one that took a second (a snap) passes the frame it started on, so that moving the
        Image slider meanwhile cannot put the result on another image."""
        from pvra_viz.annotation.pose_store import PoseEditError

        frame = frame or self.frame
        try:
            self.app.poses.set_pose(frame.scene, frame.image, part, T, source,
                                    residual_mm=getattr(quality, "residual_mm", None),
                                    agreement=getattr(quality, "agreement", None))
        except PoseEditError as e:  # StaleDraftError: another app's work is shown now
            self.session.notify("Edit not applied", str(e), error=True)
            self._redraw()
            return False
        return True

    def _arm_placing(self) -> None:
        """The next click in the scene drops the part (the click callback lives only until then:
        a scene click mode left on would change how every click of the tab behaves)."""
        if self._placing:
            return
        self._placing = True
        self.session.client.scene.on_click()(self._clicked)
        self.meter.content += "\n\n*Click the frame's points where the part is.*"

    def _clicked(self, event) -> None:
        self.session.client.scene.remove_click_callback(self._clicked)
        self._placing = False
        if self.frame is None or event.ray_origin is None:
            return
        point = self.pick(np.asarray(event.ray_origin, float), np.asarray(event.ray_direction, float))
        if point is None:
            self.session.notify("Nothing there", "the click met none of the frame's points", error=True)
            return
        self.drop(self.part.value, point)

    def pick(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        """The frame point nearest the camera among those within CLICK_RADIUS_PX of the ray."""
        xyz = self._points[0].astype(float)
        d = direction / np.linalg.norm(direction)
        along = (xyz - origin) @ d
        off = np.linalg.norm((xyz - origin) - along[:, None] * d, axis=1)
        tolerance = np.maximum(along, 1e-3) * CLICK_RADIUS_PX / self.frame.K[0, 0]
        hit = np.flatnonzero((along > 0) & (off <= tolerance))
        return None if len(hit) == 0 else xyz[hit[np.argmin(along[hit])]]

    def drop(self, part: str, point_cam: np.ndarray) -> bool:
        """Put ``part`` with its centre a quarter of its size behind ``point_cam`` (the surface
        seen is its front), turned as in the previous image of the scene, else standing on the
        frame's table as it stands in the assembly (its assembled "up" along the table's normal)."""
        kit, f = self.recording.kit, self.frame
        model = kit.parts[part]
        images = self.recording.images[f.step]
        previous = None
        k = images.index(f.image)
        if k > 0:
            entry = self.app.poses.get(f.scene).pose(images[k - 1], part)
            previous = None if entry is None else entry.T
        if previous is not None:
            R = previous[:3, :3]
        else:
            plane = self.snapper().table_plane(f)
            up_cam = plane[:3] if plane is not None else -np.asarray(point_cam, float) / np.linalg.norm(point_cam)
            up_part = model.T_root_part[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the assembly's up, in the part
            R = _rotation_between(up_part, up_cam)
        centre = model.mesh.bounding_box.centroid
        ray = point_cam / np.linalg.norm(point_cam)
        target = point_cam + ray * model.diameter_m / 4  # the surface seen is the front of the part
        return self._set(part, geometry.make_T(R, target - R @ centre), "manual", frame=f)

    def snapper(self):
        if self._snapper is None:
            from pvra_viz.annotation.snap import Snapper

            self._snapper = getattr(self.app, "snapper", None) or Snapper()
        return self._snapper

    def snap(self, part: str) -> bool:
        frame = self.frame
        T = self.poses(frame).get(part) if frame is not None else None
        if T is None:
            self.session.notify("Nothing to snap", f"place {part} first (Place on click)", error=True)
            return False
        # The parts placed already keep their points: the part snapped is not pulled into them
        # (a sun gear dropped beside the motor it sits on; 86 % -> 89.5 % of drops recovered).
        placed = {name: T_other for name, T_other in self.poses(frame).items() if name != part}
        result = self.snapper().snap(frame, part, T, placed=placed)
        if not result.kept:
            self.session.notify("Snap", f"{part}: {result.note}", error=not result.note.startswith("not moved"))
            return False
        self.session.notify("Snapped", f"{part}: {result.note}")
        return self._set(part, result.T_cam_part, "snapped", self._quality_of(part, result.T_cam_part, frame), frame)

    def _quality_of(self, part: str, T: np.ndarray, frame):
        from pvra_viz.annotation.quality import depth_agreement
        from pvra_viz.datasets.gt_info import ModelCaster

        caster = self._casters.setdefault(part, ModelCaster.of_mesh(self.recording.kit.parts[part].mesh))
        return depth_agreement(caster, T, frame.K, frame.depth_m)

    def place_assembled(self) -> bool:
        from pvra_viz.annotation.assembly import snap_assembled

        frame = self.frame
        if frame is None:
            return False
        st = self.recording.kit.step(frame.step)
        T_base = self.poses(frame).get(st.base)
        if T_base is None:
            self.session.notify("Place the base first", f"{st.base} is the base of step {st.step}", error=True)
            return False
        result = snap_assembled(self.snapper(), frame, frame.step, T_base)
        for name, T in result.poses.items():
            if not self._set(name, T, "placed", self._quality_of(name, T, frame), frame):
                return False
        self.session.notify("Placed on the base", f"{', '.join(result.poses)}: {result.group.note}")
        return True

    def from_previous(self) -> bool:
        """Every part of the previous image, at its pose there, snapped here (tracking)."""
        frame = self.frame
        if frame is None:
            return False
        images = self.recording.images[frame.step]
        k = images.index(frame.image)
        if k == 0:
            self.session.notify("No previous frame", "this is the scene's first image", error=True)
            return False
        previous = self.app.poses.get(frame.scene).frames.get(images[k - 1], {})
        snapped: dict[str, np.ndarray] = {}
        for name, entry in previous.items():
            # The others where they are (snapped here already, or as they were): their points are theirs.
            placed = {other: snapped.get(other, e.T) for other, e in previous.items() if other != name}
            result = self.snapper().snap(frame, name, entry.T, placed=placed)
            snapped[name] = result.T_cam_part
            if not self._set(name, result.T_cam_part, "propagated", self._quality_of(name, result.T_cam_part, frame),
                             frame):
                return False
        return True

    def propagate(self) -> int:
        """This image's poses carried to every other image of its scene that has no pose yet
        (:mod:`pvra_viz.annotation.propagate`), one edit for them all; returns the images reached. An
        image with a pose already is never touched; a flagged one keeps the carried pose, noted."""
        from pvra_viz.annotation.pose_store import PoseEditError
        from pvra_viz.annotation.propagate import propagate

        with self._lock:
            if self.frame is None:
                return 0
            frame, rec = self.frame, self.recording
            poses = self.poses()
            annotation = self.app.poses.get(frame.scene)
            targets = [im for im in rec.images[frame.step] if im != frame.image and not annotation.frames.get(im)]
        if not poses:
            self.session.notify("Nothing to propagate", "place this image's parts first", error=True)
            return 0
        if not targets:
            self.session.notify("Nothing to propagate", "every other image of the scene has poses already")
            return 0
        # Without the panel's lock: a long run (a snap per part and image) leaves the tab answering.
        notice = self.session.client.add_notification("Propagating", f"0 of {len(targets)} images", loading=True,
                                                      with_close_button=False)
        try:
            done = propagate(rec, self.snapper(), frame.step, frame.image, poses, targets,
                             progress=lambda k, n: setattr(notice, "body", f"{k} of {n} images"))
        finally:
            notice.remove()
        carried = [(image, p.part, p.T_cam_part,
                    f"{FLAGGED}{p.flagged}" if p.flagged else f"from image {frame.image} ({p.how}): {p.note}")
                   for image, entries in done.poses.items() for p in entries]
        try:
            # One edit (one Undo takes the propagation back); a pose placed meanwhile, in another
            # tab during the run, stays: never touched.
            n_set = self.app.poses.set_poses(frame.scene, carried, "propagated", only_if_absent=True)
        except PoseEditError as e:  # another app's draft took over: nothing was set, said
            self.session.notify("Propagation not applied", str(e), error=True)
            return 0
        with self._lock:
            self.flagged = [(frame.step, im) for im in sorted(done.flagged)]
            self.flagged_button.disabled = not self.flagged
        how = "through the camera poses" if frame.T_world_cam is not None else "image by image"
        errors = f"; {len(done.errors)} could not be read ({md_text(next(iter(done.errors.values())), 200)})" \
            if done.errors else ""
        kept = len(carried) - n_set
        self.session.notify("Propagated", f"{len(done.poses)} images {how}, {len(self.flagged)} flagged for a look"
                            + (f"; {kept} pose(s) placed meanwhile kept" if kept else "")
                            + (f" (images {', '.join(str(im) for _, im in self.flagged[:8])})" if self.flagged else "")
                            + errors, error=bool(self.flagged or done.errors))
        return len(done.poses)

    def next_flagged(self) -> bool:
        """Show the next image the last propagation flagged (after the one shown)."""
        with self._lock:
            if not self.flagged or self.recording is None:
                return False
            here = (self.frame.step, self.frame.image) if self.frame is not None else (0, -1)
            step, image = next((k for k in self.flagged if k > here), self.flagged[0])
        self.show(step, self.recording.images[step].index(image))
        return True

    def _history(self, back: bool) -> None:
        from pvra_viz.annotation.pose_store import PoseEditError

        if self.frame is None:
            return
        try:
            edit = self.app.poses.undo(self.frame.scene) if back else self.app.poses.redo(self.frame.scene)
        except PoseEditError as e:
            self.session.notify("Not applied", str(e), error=True)
            return
        if edit is not None and edit.image != self.frame.image:
            images = self.recording.images[self.frame.step]
            if edit.image in images:
                self.show(self.frame.step, images.index(edit.image))  # go where the change is

    def save(self) -> Path | None:
        from pvra_viz.annotation.pose_store import StaleDraftError

        if self.frame is None:
            return None
        try:
            written = self.app.poses.save(self.frame.scene, self.recording.kit)
        except StaleDraftError as e:  # another app's poses are shown now; saving again saves them
            self.session.notify("Not saved", str(e), error=True)
            self._redraw()
            return None
        except Exception as e:  # a full disk or a read-only folder: said, the draft keeps the work
            self.session.notify("Cannot save", f"{type(e).__name__}: {e}", error=True)
            return None
        self.session.notify("Saved", f"{written} (run pvra-viz gt-info on the dataset for its masks)")
        return written


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``."""
    from scipy.spatial.transform import Rotation

    a, b = np.asarray(a, float) / np.linalg.norm(a), np.asarray(b, float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:  # parallel, or opposite: half a turn about any direction across a
        if c > 0:
            return np.eye(3)
        return Rotation.from_rotvec(np.pi * geometry.perpendicular(a)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()
