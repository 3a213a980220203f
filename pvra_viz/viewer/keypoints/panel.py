"""The Keypoints view: pick, correct and export the keypoints of one part of the current kit.

The part is drawn alone at the origin (world = part frame, metres) with its keypoints as
numbered spheres. Select a keypoint in the list or by clicking its sphere; click on the mesh
to move it to the exact surface point under the cursor (the browser sends a ray, intersected
here with the mesh); drag the gizmo and, on release, the keypoint snaps to the nearest surface
point; or type coordinates in mm. Every edit goes through the app's KeypointStore, so all tabs
see it, it is undoable per part and autosaved as a draft.

Threading: viser runs callbacks concurrently on a thread pool. The panel never holds its own
lock while it calls the store (the store notifies every panel, so that would deadlock two
tabs editing at once); it redraws from the store's current state, so redraws arriving out of
order still end on the latest state.
"""

from __future__ import annotations

import sys
import threading
from typing import Callable

import numpy as np

from pvra_viz.io import UnsafePathError
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.keypoints.annotation import KeypointEditError, ManualOverwriteError
from pvra_viz.keypoints.files import KeypointFileError
from pvra_viz.keypoints.fps import SOURCES, FPSSettings
from pvra_viz.keypoints.store import UnsavedEditsError
from pvra_viz.keypoints.limits import K_MAX, K_MIN
from pvra_viz.keypoints.upload import MAX_UPLOAD_BYTES, UploadError, read_upload, too_large
from pvra_viz.kits.spec import KitError
from pvra_viz.viewer.keypoints.scene import KeypointScene
from pvra_viz.viewer.keypoints.upload_limit import limit_upload_size

EDIT_ERRORS = (KeypointEditError, KitError, UnsafePathError, KeypointFileError, OSError, ValueError)


class KeypointPanel:
    title = "Keypoints"
    root = "/keypoints"

    def __init__(self, session) -> None:
        self.session = session
        self.app = session.app
        self.store = session.app.keypoints
        self.client = session.client
        self._lock = threading.RLock()
        self._quiet = threading.local()
        self._active = False
        self._framed = False
        self.framed_part: str | None = None  # the part the camera was last pointed at
        self.part_name: str | None = None
        self.selected_uid: int | None = None
        self.scene3d = KeypointScene(session.client.scene, self.root, self._lock, on_mesh_click=self.click_ray,
                                     on_sphere_click=self.select, on_drag_end=self.drag_end)
        self._option_uid: dict[str, int] = {}
        self._modal = None
        self._load_fps_fields = True
        self.last_error: str | None = None  # the last message shown as an error (tests read it)

        gui = self.client.gui
        self.folder = gui.add_folder("Keypoints", visible=False)
        with self.folder:
            self.part = gui.add_dropdown("Part", ("-",))
            self.status = gui.add_markdown("")
            self.opacity = gui.add_slider("Mesh opacity", min=0.1, max=1.0, step=0.05, initial_value=1.0,
                                          hint="below 1 the far side shows through; a click still hits the near side")
            self.keypoint = gui.add_dropdown("Keypoint", ("-",), hint="select a keypoint; or click its sphere")
            self.position_mm = gui.add_vector3("Position (mm)", (0.0, 0.0, 0.0), step=0.001,
                                               hint="the selected keypoint, part frame, mm")
            self.set_position = gui.add_button("Set position", hint="put the keypoint exactly at the typed coordinates")
            self.fixed = gui.add_checkbox("Fixed", initial_value=False, hint="FPS keeps fixed keypoints")
            self.add_button = gui.add_button("Add keypoint", hint="at the surface point farthest from the others")
            self.delete_button = gui.add_button("Delete keypoint")
            self.up_button = gui.add_button("Move up")
            self.down_button = gui.add_button("Move down")
            self.undo_button = gui.add_button("Undo")
            self.redo_button = gui.add_button("Redo")
            self.history = gui.add_markdown("")
            self.table = gui.add_markdown("")
            self.checks_md = gui.add_markdown("")
            with gui.add_folder("Farthest point sampling"):
                self.k = gui.add_number("K", initial_value=8, min=K_MIN, max=K_MAX, step=1)
                self.source = gui.add_dropdown("Source", SOURCES, initial_value="surface",
                                               hint="uniform surface sample, or mesh vertices (upstream PVN3D)")
                self.n_samples = gui.add_number("Surface samples", initial_value=30000, min=100, max=1_000_000, step=1000)
                self.seed = gui.add_number("Seed", initial_value=0, min=0, max=2**31 - 1, step=1)
                self.init_center = gui.add_checkbox("Start from bbox centre", initial_value=False)
                self.fps_unfixed = gui.add_button("FPS: unfixed keypoints")
                self.fps_all = gui.add_button("FPS: all keypoints")
            with gui.add_folder("Files"):
                self.files_md = gui.add_markdown("")
                self.export_button = gui.add_button("Export")
                self.import_from = gui.add_text("Import from", initial_value="",
                                                hint="a keypoint folder (PVN3D or pvra-viz); empty: this part's export folder")
                self.import_button = gui.add_button("Import")
                self.zip_part = gui.add_button("Download zip (part)")
                self.zip_kit = gui.add_button("Download zip (all parts)")
                self.upload = gui.add_upload_button(
                    "Upload zip", mime_type=".zip,application/zip",
                    hint="keypoint folders from your computer: a zip as Download writes it (<kit>/<part>/), "
                         f"of <part>/ folders, or of one part's files (at most {MAX_UPLOAD_BYTES // 2**20} MiB); "
                         "loaded unsaved, Export writes them")
                # Refused while it arrives: viser would otherwise hold the whole file before on_upload.
                limit_upload_size(self.client, self.upload, MAX_UPLOAD_BYTES,
                                  lambda name, size: self._error("Cannot upload", UploadError(too_large(name, size))))
                self.export_all_button = gui.add_button("Export (all parts)")
        self.root_frame = self.client.scene.add_frame(self.root, show_axes=False, visible=False)
        self._connect_callbacks()
        self._unsubscribe = self.store.subscribe(self._on_store_change)
        session.on_disconnect.append(self._unsubscribe)
        self._set_parts()

    # -- helpers ----------------------------------------------------------------------------

    @property
    def kit(self):
        return self.app.kit

    def _quietly(self, fn: Callable[[], None]) -> None:
        """Set GUI values without their on_update callbacks treating it as a user edit."""
        prev = getattr(self._quiet, "on", False)
        self._quiet.on = True
        try:
            fn()
        finally:
            self._quiet.on = prev

    def _is_quiet(self) -> bool:
        return getattr(self._quiet, "on", False)

    def _error(self, title: str, e: Exception | str) -> None:
        self.last_error = f"{title}: {e}"
        print(f"[pvra-viz] {self.last_error}", file=sys.stderr, flush=True)
        self.session.notify(title, str(e), error=True)

    def _edit(self, fn, what: str, force_retry: Callable[[], None] | None = None):
        """Run an edit on the current part through the store; errors become notifications."""
        part = self.part_name
        if part is None:
            return None
        try:
            return self.store.edit(self.kit, part, fn, client_id=self.client.client_id)
        except ManualOverwriteError as e:
            if force_retry is not None:
                self._confirm_overwrite(md_text(e, MAX_MESSAGE_CHARS), force_retry)
            else:
                self._error(f"Cannot {what}", e)
        except EDIT_ERRORS as e:
            self._error(f"Cannot {what}", e)
        return None

    def _selected(self) -> int | None:
        with self._lock:
            return self.selected_uid

    def _require_selected(self, what: str) -> int | None:
        uid = self._selected()
        if uid is None:
            self._error(f"Cannot {what}", "select a keypoint first")
        return uid

    def _settings_from_gui(self) -> FPSSettings:
        return FPSSettings(source=str(self.source.value), n_samples=int(self.n_samples.value),
                           seed=int(self.seed.value), init_center=bool(self.init_center.value))

    # -- callbacks --------------------------------------------------------------------------

    def _connect_callbacks(self) -> None:
        @self.part.on_update
        def _(_e) -> None:
            if not self._is_quiet() and self.part.value in self.kit.parts:
                self.select_part(str(self.part.value))

        @self.opacity.on_update
        def _(_e) -> None:
            with self._lock:
                self.scene3d.apply_opacity(float(self.opacity.value))

        @self.keypoint.on_update
        def _(_e) -> None:
            if self._is_quiet():
                return
            uid = self._option_uid.get(str(self.keypoint.value))
            if uid is not None:
                self.select(uid)

        @self.set_position.on_click
        def _(_e) -> None:
            uid = self._require_selected("set the position")
            if uid is not None:
                xyz_m = np.asarray(self.position_mm.value, dtype=float) / 1000.0
                self._edit(lambda a: a.set_position(uid, xyz_m), "set the position")

        @self.fixed.on_update
        def _(_e) -> None:
            if self._is_quiet():
                return
            uid = self._require_selected("fix the keypoint")
            if uid is not None:
                value = bool(self.fixed.value)
                self._edit(lambda a: a.set_fixed(uid, value), "fix the keypoint")

        @self.add_button.on_click
        def _(_e) -> None:
            uid = self._edit(lambda a: a.add(), "add a keypoint")
            if uid is not None:
                self.select(uid)

        @self.delete_button.on_click
        def _(_e) -> None:
            uid = self._require_selected("delete")
            if uid is not None:
                self._edit(lambda a: a.delete(uid), "delete the keypoint")

        for button, step in ((self.up_button, -1), (self.down_button, +1)):
            def move(_e, step=step) -> None:
                uid = self._require_selected("move the keypoint")
                if uid is not None:
                    self._edit(lambda a: a.reorder(uid, a.state.index_of(uid) + step), "move the keypoint")

            button.on_click(move)

        @self.undo_button.on_click
        def _(_e) -> None:
            self._edit(lambda a: a.undo(), "undo")

        @self.redo_button.on_click
        def _(_e) -> None:
            self._edit(lambda a: a.redo(), "redo")

        for button, mode in ((self.fps_unfixed, "unfixed"), (self.fps_all, "all")):
            def fps(_e, mode=mode) -> None:
                self.run_fps(mode)

            button.on_click(fps)

        @self.export_button.on_click
        def _(_e) -> None:
            self.export()

        @self.import_button.on_click
        def _(_e) -> None:
            self.import_files(str(self.import_from.value).strip() or None)

        @self.zip_part.on_click
        def _(_e) -> None:
            self.download_zip(all_parts=False)

        @self.zip_kit.on_click
        def _(_e) -> None:
            self.download_zip(all_parts=True)

        @self.upload.on_upload
        def _(event) -> None:
            uploaded = event.target.value
            self.upload_zip(uploaded.name, uploaded.content)

        @self.export_all_button.on_click
        def _(_e) -> None:
            self.export_all()

    # -- actions (also the Python API the tests drive) ---------------------------------------

    def select_part(self, name: str) -> None:
        with self._lock:
            if name not in self.kit.parts:
                return
            self.part_name = name
            self.selected_uid = None
            self._framed = False
            self._load_fps_fields = True

        def set_gui() -> None:
            if self.part.value != name:
                self.part.value = name

        self._quietly(set_gui)
        self.refresh()

    def select(self, uid: int | None) -> None:
        with self._lock:
            self.selected_uid = uid
        self.refresh()

    def click_ray(self, origin, direction) -> bool:
        """A click on the mesh: move the selected keypoint to where the ray meets the surface."""
        part = self.part_name
        if part is None:
            return False
        uid = self._require_selected("move the keypoint")
        if uid is None:
            return False
        try:
            ann = self.store.get(self.kit, part)
        except EDIT_ERRORS as e:
            self._error("Cannot move the keypoint", e)
            return False
        hit = ann.surface.cast_ray(origin, direction)
        if hit is None:
            self._error("Cannot move the keypoint", "the click did not hit the part")
            return False
        return bool(self._edit(lambda a: a.move_to_surface(uid, hit), "move the keypoint"))

    def drag_end(self, uid: int, position_m) -> None:
        self._edit(lambda a: a.snap(uid, position_m), "snap the keypoint")

    def run_fps(self, mode: str, force: bool = False) -> None:
        try:
            settings = self._settings_from_gui()
        except ValueError as e:
            self._error("Cannot run FPS", e)
            return
        k = int(self.k.value)
        self._edit(lambda a: a.rerun_fps(mode, k=k, settings=settings, force=force), "run FPS",
                   force_retry=None if force else (lambda: self.run_fps(mode, force=True)))

    def export(self) -> list | None:
        part = self.part_name
        if part is None:
            return None
        try:
            paths = self.store.export(self.kit, part, client_id=self.client.client_id)
        except EDIT_ERRORS as e:
            self._error("Cannot export", e)
            return None
        self.session.notify("Keypoints exported", f"{paths[0].parent}: {', '.join(p.name for p in paths)}")
        return paths

    def import_files(self, folder: str | None) -> None:
        part = self.part_name
        if part is None:
            return
        try:
            warnings = self.store.import_folder(self.kit, part, folder, client_id=self.client.client_id)
        except EDIT_ERRORS as e:
            self._error("Cannot import", e)
            return
        if warnings:
            self.session.notify("Imported, with warnings", "\n".join(warnings), error=True)
        else:
            self.session.notify("Keypoints imported", folder or str(self.store.folder(self.kit.name, part)))

    def upload_zip(self, zip_name: str, data: bytes, replace_unsaved: bool = False) -> list[str] | None:
        """Load the keypoint folders of an uploaded zip into the editor (the same checks as Import).
        Asks first when it would replace edits that were never exported. Returns the parts loaded."""
        kit = self.kit
        try:
            upload = read_upload(zip_name, data, kit, self.part_name)
            warnings = self.store.import_upload(kit, upload, replace_unsaved=replace_unsaved,
                                                client_id=self.client.client_id)
        except UnsavedEditsError as e:
            self._confirm_overwrite(
                f"The upload **{md_text(zip_name)}** would replace unsaved edits of **{md_text(', '.join(e.parts))}** "
                "(never exported). The upload can be undone per part.",
                lambda: self.upload_zip(zip_name, data, replace_unsaved=True),
                title="Replace unsaved edits?", ok_label="Replace")
            return None
        except EDIT_ERRORS as e:
            self._error("Cannot upload", e)
            return None
        parts = [u.part for u in upload.parts]
        if self.part_name not in parts:
            self.select_part(parts[0])
        where = self.store.root / kit.name
        body = (f"{', '.join(parts)} loaded from {zip_name}, not yet saved: Export (or Export (all parts)) "
                f"writes them to {where}/<part>/.")
        if warnings:
            self.session.notify("Uploaded, with warnings", body + "\n" + "\n".join(warnings), error=True)
        else:
            self.session.notify("Keypoints uploaded", body)
        return parts

    def export_all(self) -> None:
        kit = self.kit
        try:
            written = {name: self.store.export(kit, name, client_id=self.client.client_id) for name in kit.parts}
        except EDIT_ERRORS as e:
            self._error("Cannot export", e)
            return
        folder = self.store.root / kit.name
        self.session.notify("Keypoints exported", f"{folder}: {', '.join(written)}")

    def download_zip(self, all_parts: bool) -> None:
        part = self.part_name
        kit = self.kit
        try:
            data = self.store.zip_bytes(kit, None if all_parts else [part])
        except EDIT_ERRORS as e:
            self._error("Cannot build the zip", e)
            return
        name = f"{kit.name}_keypoints.zip" if all_parts else f"{kit.name}_{part}_keypoints.zip"
        self.client.send_file_download(name, data, save_immediately=True)

    def _confirm_overwrite(self, message_md: str, retry: Callable[[], None], title: str = "Overwrite manual keypoints?",
                           ok_label: str = "Overwrite") -> None:
        gui = self.client.gui
        with self._lock:
            if self._modal is not None:
                self._modal.close()
            modal = gui.add_modal(title)
            self._modal = modal
        with modal:
            gui.add_markdown(message_md)  # markdown whose file-borne text the caller escaped
            ok = gui.add_button(ok_label, color="red")
            cancel = gui.add_button("Cancel")

        def close() -> None:
            with self._lock:
                if self._modal is modal:
                    self._modal = None
            modal.close()

        @ok.on_click
        def _(_e) -> None:
            close()
            retry()

        @cancel.on_click
        def _(_e) -> None:
            close()

    # -- view lifecycle ---------------------------------------------------------------------

    def set_active(self, active: bool) -> None:
        with self._lock:
            self._active = bool(active)
        self.folder.visible = active
        self.root_frame.visible = active
        if active:
            self.refresh()

    def on_kit_changed(self) -> None:
        self._set_parts()

    def _set_parts(self) -> None:
        kit = self.kit
        names = [n for n in kit.order if n in kit.parts] + [n for n in kit.parts if n not in kit.order]
        with self._lock:
            current = self.part_name if self.part_name in kit.parts else (names[0] if names else None)
            self.part_name = current
            self.selected_uid = None
            self._framed = False
            self._load_fps_fields = True
            self.scene3d.forget_mesh()

        def set_gui() -> None:
            self.part.options = tuple(names) or ("-",)
            if current is not None:
                self.part.value = current

        self._quietly(set_gui)
        self.refresh()

    def _on_store_change(self, change) -> None:
        if change.kit_name == self.kit.name and change.part_name == self.part_name:
            try:
                self.refresh()
            except Exception as e:  # a tab closing mid-redraw
                print(f"[pvra-viz] keypoint view redraw failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)

    # -- drawing ----------------------------------------------------------------------------

    def refresh(self) -> None:
        """Redraw this tab from the store's current state (idempotent; cheap for K ~ 8)."""
        part_name = self.part_name
        if self._active and part_name is not None:
            try:  # another app instance on the same folder may have edited the part (a stat when not)
                self.store.sync(self.kit, part_name)
            except EDIT_ERRORS as e:
                print(f"[pvra-viz] keypoint draft check failed: {e}", file=sys.stderr, flush=True)
        with self._lock:
            if not self._active or self.part_name is None:
                return
            kit = self.kit
            part_name = self.part_name
            try:
                with self.store.lock:
                    ann = self.store.get(kit, part_name)
                    state = ann.state
                    dirty = ann.dirty
                    undo_label = ann.undo_stack[-1][0] if ann.undo_stack else None
                    redo_label = ann.redo_stack[-1][0] if ann.redo_stack else None
                    n_undo, n_redo = len(ann.undo_stack), len(ann.redo_stack)
                    checks = ann.checks()
                    notes = self.store.notes(kit.name, part_name)
                    mesh_changed = ann.mesh_changed
                    part = ann.part
            except EDIT_ERRORS as e:
                self.status.content = f"**cannot load the keypoints of {md_code(part_name)}**: {md_text(e, MAX_MESSAGE_CHARS)}"
                return
            uids = [kp.uid for kp in state.keypoints]
            if self.selected_uid not in uids:
                self.selected_uid = uids[0] if uids else None
            flagged = {i for c in checks if c.severity == "warning" for i in c.indices}
            self.scene3d.draw(kit, part, state, self.selected_uid, flagged, float(self.opacity.value))
            self._update_gui(kit, part, state, dirty, undo_label, redo_label, n_undo, n_redo, checks, notes,
                             mesh_changed, flagged)
            if not self._framed:
                self.scene3d.frame_camera(self.session.camera_placer, part)
                self._framed = True
                self.framed_part = part.name

    def _update_gui(self, kit, part, state, dirty, undo_label, redo_label, n_undo, n_redo, checks, notes,
                    mesh_changed, flagged) -> None:
        options = []
        self._option_uid = {}
        for i, kp in enumerate(state.keypoints):
            label = f"#{i} ({kp.origin}{', fixed' if kp.fixed else ''})"
            options.append(label)
            self._option_uid[label] = kp.uid
        sel_index = state.index_of(self.selected_uid) if self.selected_uid is not None else None
        sel = state.keypoints[sel_index] if sel_index is not None else None
        load_fields = getattr(self, "_load_fps_fields", False)
        self._load_fps_fields = False

        def set_values() -> None:
            self.keypoint.options = tuple(options) or ("-",)
            if sel is not None:
                self.keypoint.value = options[sel_index]
                if not np.allclose(self.position_mm.value, np.array(sel.position) * 1000.0, atol=1e-9):
                    self.position_mm.value = tuple(float(x) * 1000.0 for x in sel.position)
                if bool(self.fixed.value) != sel.fixed:
                    self.fixed.value = sel.fixed
            if load_fields:
                s = state.settings
                self.k.value = max(1, state.k)
                self.source.value = s.source
                self.n_samples.value = int(s.n_samples)
                self.seed.value = int(s.seed)
                self.init_center.value = bool(s.init_center)

        self._quietly(set_values)
        for h in (self.delete_button, self.up_button, self.down_button, self.set_position, self.fixed):
            h.disabled = sel is None
        self.up_button.disabled = sel is None or sel_index == 0
        self.down_button.disabled = sel is None or sel_index == state.k - 1
        self.undo_button.disabled = n_undo == 0
        self.redo_button.disabled = n_redo == 0

        mark = "**● unsaved changes**" if dirty else "saved"
        lines = [f"**{md_text(kit.name)} / {md_text(part.name)}**: {state.k} keypoints, diameter {part.diameter_mm:.1f} mm — {mark}"]
        if mesh_changed:
            lines.append("⚠ the mesh changed since these keypoints were made (its geometry hash differs): check them")
        lines.extend(f"⚠ {md_text(n, MAX_MESSAGE_CHARS)}" for n in notes)
        self.status.content = "  \n".join(lines)
        self.history.content = (f"undo: {md_text(undo_label or '—')} ({n_undo}) · redo: {md_text(redo_label or '—')} ({n_redo})")
        rows = ["| # | x | y | z (mm) | origin | fixed |", "|---|---|---|---|---|---|"]
        for i, kp in enumerate(state.keypoints):
            x, y, z = (np.array(kp.position) * 1000.0)
            mark_i = " ⚠" if i in flagged else ""
            name = f"**#{i}**" if kp.uid == self.selected_uid else f"#{i}"
            rows.append(f"| {name}{mark_i} | {x:.3f} | {y:.3f} | {z:.3f} | {md_text(kp.origin)} | {'yes' if kp.fixed else ''} |")
        self.table.content = "\n".join(rows)
        if checks:
            items = [("⚠ " if c.severity == "warning" else "ℹ ") + md_text(c.message, MAX_MESSAGE_CHARS) for c in checks]
            self.checks_md.content = "**Checks**\n\n" + "\n".join(f"- {t}" for t in items)
        else:
            self.checks_md.content = "**Checks**: all pass"
        try:
            folder = self.store.folder(kit.name, part.name)
            self.files_md.content = f"export folder: {md_code(folder)}"
        except UnsafePathError as e:
            self.files_md.content = f"⚠ cannot export: {md_text(e, MAX_MESSAGE_CHARS)}"
