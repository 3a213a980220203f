"""The Dataset view: walk through a dataset's steps and samples, seeing what PVRA sees (the
points, coloured by role) and what it must predict (target box, assembly box).

Per browser tab: its own sample, its own scene. The dataset readers are shared through the app
(``ViewerApp.dataset``). Changing a display toggle never reloads or recomputes a sample.
"""

from __future__ import annotations

import functools
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from pvra_viz import roles
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_block, md_code, md_text
from pvra_viz.datasets.corruptions import CORRUPTIONS
from pvra_viz.datasets.sample import grid_stride
from pvra_viz.viewer import draw
from pvra_viz.viewer.dataset.applier import Applier
from pvra_viz.viewer.framing import CameraFollower, Framing
from pvra_viz.viewer.prediction_layers import PREDICTION_COLOURINGS
from pvra_viz.viewer.dataset.prediction_panel import PredictionPanel
from pvra_viz.viewer.sample_layers import (POINT_COLOURINGS, SampleLayers, box_corners_cam, depth_colour_image,
                                           grid_point_mask, point_colours)

# A browser without a GPU draws WebGL in software (SwiftShader, on the same CPU cores), and viser
# draws a frame every second even when nothing moves. On 2 cores, with every point of a 640x480
# frame (306k) a frame of this view took 3.2 s and the idle tab 1.44 CPU s per second; with every
# 2nd row and column of the background (79k), 2.7 s and 1.13 (BENCHMARKS.md, "The Dataset view's
# points in software WebGL"). So the view shows, by default, every pixel of the step's target and
# base and, of the rest, an even grid of the image's pixels of at most this many, those drawn as
# many times larger as the grid's stride so that surfaces stay closed; "all" is one click away.
DISPLAY_GRID_POINTS = 120_000
NO_CORRUPTION = "none (clean)"
DEFAULT_POINTS_CHOICE = "target and base, the rest on a grid"
# label -> (n_points, background_grid_points) of the displayed cloud (Sample.point_cloud).
POINT_CHOICES = {DEFAULT_POINTS_CHOICE: (None, DISPLAY_GRID_POINTS), "all": (None, None),
                 "12288 (network input)": (12288, None), "4096": (4096, None)}
# "all" of a very large image is a random draw of this many: a frame of 306k points took 3.2-3.7 s
# in software; the millions of a large depth image would freeze the tab.
MAX_POINTS_SHOWN = 500_000
LAYER_TOGGLES = {"Points": "points", "Target box": "target_box", "Assembly box": "assembly_box",
                 "CAD models": "cad", "Target ghost (assembled)": "ghost", "Keypoints": "keypoints", "Camera": "camera"}
PANEL_IMAGE_WIDTH = 320
PREFETCH_KEEP = 8  # samples kept loaded per tab (about 10 MB each): the current one, its neighbours (in the
# dataset and, under a corruption, in severity), the last ones seen
# The frustum's photo is drawn only while it takes less than this share of the view's height:
# seen from the sample's camera (where the view opens) it would hide the whole scene.
CAMERA_IMAGE_MAX_COVER = 0.3


def load_for_display(dataset, step: int, index: int, points: tuple[int | None, int | None]):
    """A sample and its cloud as the view draws it, ``points`` = (n_points, background_grid_points)
    (a value of POINT_CHOICES): no normals (a display needs none; the points are the same float32
    values)."""
    n_points, background_grid_points = points
    return dataset.sample_with_cloud(step, index, n_points=n_points, seed=0, normals=False,
                                     background_grid_points=background_grid_points)


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


class SamplePrefetcher:
    """Loads the neighbours of the shown sample in the background, so Next and Previous find
    them ready. One worker thread per tab; a miss (or a prefetch not started yet) loads in the
    caller's thread. Callbacks on its futures must not take a panel's lock (post to the panel's
    Applier): the panel waits for this worker."""

    def __init__(self, sanity) -> None:
        self._sanity = sanity  # sample -> {part: reprojection mm}, computed with the load
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pvra-prefetch")
        self._futures: OrderedDict[tuple, Future] = OrderedDict()
        self._lock = threading.Lock()

    def _load(self, dataset, step: int, index: int, points):
        sample, cloud = load_for_display(dataset, step, index, points)
        return sample, cloud, self._sanity(sample)

    def get(self, dataset, step: int, index: int, points) -> tuple[object, object, Future]:
        """(sample, cloud, sanity future) for a key: from the loaded ones if there, else loaded
        now, its sanity figures then computed in the background. Raises what the reader raises.
        The sample stays loaded (Previous after Next decodes nothing again)."""
        key = (id(dataset), step, index, points)
        with self._lock:
            future = self._futures.get(key)
            if future is not None:
                self._futures.move_to_end(key)
        if future is not None and future.cancel():
            # Still queued (behind a jump's figures, say): load it here now rather than wait.
            with self._lock:
                if self._futures.get(key) is future:
                    del self._futures[key]
            future = None
        if future is not None and not future.cancelled():
            # Loading (or loaded) on the worker, whose work never waits for a panel: wait for it.
            sample, cloud, sanity = future.result()
            done: Future = Future()
            done.set_result(sanity)
            return sample, cloud, done
        sample, cloud = load_for_display(dataset, step, index, points)
        sanity = self._pool.submit(self._sanity, sample)

        def keep(f: Future) -> None:  # once its figures are there, like a prefetched one
            if not f.cancelled() and f.exception() is None:
                loaded: Future = Future()
                loaded.set_result((sample, cloud, f.result()))
                with self._lock:
                    if key not in self._futures:
                        self._futures[key] = loaded
                        self._futures.move_to_end(key, last=False)  # the oldest: neighbours come after

        sanity.add_done_callback(keep)
        return sample, cloud, sanity

    def prefetch(self, dataset, keys: list[tuple[int, int]], points) -> None:
        with self._lock:
            for step, index in keys:
                key = (id(dataset), step, index, points)
                if key not in self._futures:
                    self._futures[key] = self._pool.submit(self._load, dataset, step, index, points)
                self._futures.move_to_end(key)
            while len(self._futures) > PREFETCH_KEEP:
                self._futures.popitem(last=False)[1].cancel()

    def pending(self, dataset, step: int, index: int, points) -> Future | None:
        """The prefetch of a key, if one is queued or done (predictions chain on it)."""
        with self._lock:
            return self._futures.get((id(dataset), step, index, points))

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class Shown:
    """What this tab currently shows, cached so toggles recompute nothing."""

    step: int = 1
    index: int = 0
    sample: object | None = None
    cloud: object | None = None          # the displayed PointCloud
    pixel_stride: int = 1                # its background grid's stride (1: every pixel, or a random draw)
    colours: dict = field(default_factory=dict)  # colouring mode -> (N, 3) uint8
    error: str | None = None
    sanity: dict | None = None  # part -> mean GT reprojection error (mm); None while computing
    timings_ms: dict = field(default_factory=dict)


class DatasetPanel:
    title = "Dataset"
    root = "/dataset"
    up_direction = "-y"  # the scene is in the optical camera frame: +y points down

    def __init__(self, session) -> None:
        self.session = session
        self.app = session.app
        self.dataset = None  # what the view shows: the opened dataset, or it read through the corruption chosen
        self.clean_dataset = None  # the opened dataset itself
        self.opened_path = ""  # the path it was opened from (the path box may hold another by now)
        self.shown = Shown()
        # Guards the shown state and the scene. Never held while waiting for a load or for other
        # threads (see show); results of background work come back through the applier.
        self._lock = threading.RLock()
        self._generation = 0  # bumped by every switch: a load finished after a later switch is dropped
        self._syncing = False  # set while code (not the user) moves a GUI control
        self.applier = Applier("pvra-apply-dataset")
        self.prefetcher = SamplePrefetcher(self.app.reprojection_summary)
        session.on_disconnect.append(self.prefetcher.close)
        session.on_disconnect.append(self.applier.close)
        gui = session.client.gui
        self.root_frame = session.client.scene.add_frame(self.root, show_axes=False)
        self.layers = SampleLayers(session.client.scene, self.root)
        self.folder = gui.add_folder("Dataset")
        with self.folder:
            self.path = gui.add_text("Dataset path", initial_value=str(self.app.data or "demo"),
                                     hint="a 6DAPose or BOP dataset folder, or 'demo'")
            self.recent = gui.add_dropdown("Recent", ["-"], initial_value="-")
            self.open_button = gui.add_button("Open dataset")
            self.dataset_info = gui.add_markdown("No dataset open.")
            self.corruption = gui.add_dropdown("Corruption", [NO_CORRUPTION, *CORRUPTIONS], initial_value=NO_CORRUPTION,
                                               hint="read the samples through a corruption: what a worse sensor, a "
                                                    "wrong calibration, reflections, light or an occluder give "
                                                    "(docs/robustness.md)")
            self.severity = gui.add_slider("Severity", min=1, max=5, step=1, initial_value=3, disabled=True)
            self.corruption_info = gui.add_markdown("")
            self.step = gui.add_slider("Assembly step", min=1, max=2, step=1, initial_value=1)
            self.index = gui.add_slider("Sample", min=0, max=1, step=1, initial_value=0)
            self.prev_button = gui.add_button("Previous")
            self.next_button = gui.add_button("Next")
            self.index_box = gui.add_number("Index", initial_value=0, min=0, max=0, step=1)  # max: the step's last
            self.global_id = gui.add_text("Global id", initial_value="", hint="e.g. stage_2/17; Enter or 'Go to id'")
            self.go_button = gui.add_button("Go to id")
            self.sample_info = gui.add_markdown("")
            self.rgb_image = gui.add_image(np.zeros((12, 16, 3), np.uint8), label="RGB", format="jpeg")
            self.depth_image = gui.add_image(np.zeros((12, 16, 3), np.uint8), label="Depth", format="jpeg")
            self.colour_by = gui.add_dropdown("Colour points by", [*POINT_COLOURINGS, *PREDICTION_COLOURINGS],
                                              initial_value="role")
            self.point_count = gui.add_dropdown("Points shown", list(POINT_CHOICES),
                                                initial_value=DEFAULT_POINTS_CHOICE)
            self.point_size_mm = gui.add_slider("Point size (mm)", min=0.3, max=5.0, step=0.1, initial_value=1.2)
            self.toggles = {label: gui.add_checkbox(label, initial_value=True) for label in LAYER_TOGGLES}
            self.view_from_camera = gui.add_button("View from camera")
            self.frame_button = gui.add_button("Frame target", hint="frame the step's target and base (new samples "
                                               "are framed so until you move the camera)")
            self.legend = gui.add_html(self._legend())
        self._wire()
        self.predictions = PredictionPanel(self)  # its own folder below; hooks: show, prefetch, points
        self._refresh_recent()
        self.opened_once = False

    # -- wiring ------------------------------------------------------------------------------
    def _wire(self) -> None:
        self.open_button.on_click(lambda _e: self.open(self.path.value))

        @self.recent.on_update
        def _(_e) -> None:
            if not self._syncing and self.recent.value != "-":
                self.path.value = self.recent.value
                self.open(self.recent.value)

        self.step.on_update(lambda _e: self._user_moved(int(self.step.value), 0))
        self.index.on_update(lambda _e: self._user_moved(self.shown.step, int(self.index.value)))
        self.index_box.on_update(lambda _e: self._user_moved(self.shown.step, int(self.index_box.value)))
        self.prev_button.on_click(lambda _e: self.go(self.shown.step, self.shown.index - 1))
        self.next_button.on_click(lambda _e: self.go(self.shown.step, self.shown.index + 1))
        self.go_button.on_click(lambda _e: self.go_to_id(self.global_id.value))
        self.corruption.on_update(lambda _e: self._corruption_changed())
        self.severity.on_update(lambda _e: self._corruption_changed())
        self.colour_by.on_update(lambda _e: self._recolour())
        self.point_count.on_update(lambda _e: self._redraw_points())
        self.point_size_mm.on_update(lambda _e: self.layers.set_point_size(self.point_size_mm.value / 1000))
        for label, group in LAYER_TOGGLES.items():
            self.toggles[label].on_update(lambda _e, label=label, group=group:
                                          self.layers.set_visible(group, bool(self.toggles[label].value)))
        self.view_from_camera.on_click(lambda _e: self.camera_to_sample())
        self.framer = CameraFollower(self.session.camera_placer)  # issue 17: open framed on the parts
        self.frame_button.on_click(lambda _e: self.framer.frame(self.shown.sample))
        self.session.client.camera.on_update(self.framer.camera_moved)
        self.session.client.camera.on_update(self._camera_moved)

    def _camera_moved(self, camera) -> None:
        with self._lock:
            self.layers.show_camera_image(self.layers.camera_image_covers(camera.position, camera.fov)
                                          < CAMERA_IMAGE_MAX_COVER)

    def _user_moved(self, step: int, index: int) -> None:
        if not self._syncing:
            self.go(step, index)

    # -- panel protocol -------------------------------------------------------------------------
    def set_active(self, active: bool) -> None:
        self.folder.visible = active
        self.predictions.set_active(active)
        self.root_frame.visible = active
        if active and not self.opened_once:
            self.opened_once = True
            self.open(self.path.value)
        elif active:
            self.framer.frame(self.shown.sample)

    def on_kit_changed(self) -> None:
        # A BOP dataset takes its kit from the app; re-open the one open (not whatever the path box
        # holds now) with the new kit, at the sample shown.
        if self.dataset is not None and self.dataset.layout == "bop":
            self.open(self.opened_path, index=self.shown.index)

    # -- opening -------------------------------------------------------------------------------
    def open(self, path: str, index: int = 0) -> bool:
        """Open a dataset (at sample ``index`` of the step shown, where it has one); on failure the
        panel says why and keeps what it showed."""
        try:  # without the panel's lock: opening may wait for another tab opening the same folder
            dataset = self.app.dataset(path.strip() or "demo", progress=self._progress)
        except Exception as e:  # DatasetError, KitError, OSError: all reported the same way
            self.session.notify("Cannot open dataset", str(e), error=True)
            self.dataset_info.content = f"**Cannot open** {md_code(path)}: {md_text(e, MAX_MESSAGE_CHARS)}"
            return False
        with self._lock:
            self.clean_dataset, self.opened_path = dataset, path
            self.dataset = self._read_through(dataset)
            counts = ", ".join(f"step {s}: {dataset.count(s)}" for s in dataset.steps)
            self.dataset_info.content = (f"**{dataset.layout}** dataset, kit **{md_text(dataset.kit.name)}**, "
                                         f"{len(dataset)} samples ({counts})  \n{md_code(dataset.root)}")
            self.layers.set_kit(dataset.kit)
            self._syncing = True
            try:
                self.step.min, self.step.max = min(dataset.steps), max(max(dataset.steps), min(dataset.steps) + 1)
            finally:
                self._syncing = False
            self._refresh_recent()
            step = self.shown.step if self.shown.step in dataset.steps else dataset.steps[0]
            index = index if 0 <= index < dataset.count(step) else 0
        self.go(step, index, move_camera=True)  # without the lock: show waits for the load
        return True

    # -- corruption ----------------------------------------------------------------------------
    def corruption_spec(self) -> dict | None:
        """The corruption chosen ({"name", "severity", "seed"}), None for the clean samples."""
        name = self.corruption.value
        if name not in CORRUPTIONS:
            return None
        return {"name": name, "severity": int(self.severity.value), "seed": 0}

    def _read_through(self, dataset):
        return self.app.read_through(dataset, self.corruption_spec())

    def _corruption_changed(self) -> None:
        """Show the same sample read through the corruption now chosen (a load, as Next is)."""
        if self._syncing:
            return
        from pvra_viz.datasets.corruptions import describe_level

        with self._lock:
            spec = self.corruption_spec()
            self.severity.disabled = spec is None
            self.predictions.clean.corruption_changed(spec is not None)
            self.corruption_info.content = ("" if spec is None else
                                            f"Severity {spec['severity']}: {md_text(describe_level(CORRUPTIONS[spec['name']], spec['severity']))}. "
                                            "The ground truth stays the truth; the methods see the corrupted input.")
            if self.clean_dataset is None:
                return
            self.dataset = self._read_through(self.clean_dataset)
            step, index = self.shown.step, self.shown.index
        self.show(step, index)

    def _progress(self, text: str) -> None:
        self.dataset_info.content = md_text(text, MAX_MESSAGE_CHARS)

    def _refresh_recent(self) -> None:
        options = ["-", *self.app.recent_datasets()]
        self._syncing = True
        try:
            self.recent.options = options
            self.recent.value = "-"
        finally:
            self._syncing = False

    # -- navigation ----------------------------------------------------------------------------
    def go_to_id(self, global_id: str) -> None:
        if self.dataset is None:
            return
        try:
            step, index = self.dataset.locate(global_id.strip())
        except KeyError as e:
            self.session.notify("Unknown sample id", str(e.args[0] if e.args else e), error=True)
            return
        self.go(step, index)

    def go(self, step: int, index: int, move_camera: bool = False) -> None:
        """Show sample (step, index), clamped to what exists. Call without the panel's lock."""
        with self._lock:
            dataset = self.dataset
            if dataset is None:
                return
            if step not in dataset.steps:
                step = min(dataset.steps, key=lambda s: abs(s - step))
            count = dataset.count(step)
            index = int(np.clip(index, 0, max(count - 1, 0)))
            self._syncing = True
            try:
                self.step.value = step
                self.index.max = max(count - 1, 1)
                self.index.value = index
                self.index_box.max = max(count - 1, 0)
                self.index_box.value = index
                self.global_id.value = dataset.global_id(step, index) if count else ""
            finally:
                self._syncing = False
        self.show(step, index)
        if move_camera:
            self.framer.frame(self.shown.sample)

    def show(self, step: int, index: int) -> dict:
        """Load, back-project, colour and send one sample. Returns its timings (ms).

        The scene's messages go out as one batch (viser's atomic): the browser never draws half a
        switch, and the event loop is woken once, not for each of the ~80 messages.

        The load waits without the panel's lock (the tab keeps answering, and nothing the load
        waits for can need that lock); if another switch began meanwhile, this one draws
        nothing: the later one shows its own sample."""
        if self._lock._is_owned():  # waiting with the lock held is how a tab froze for good (issue 15)
            raise RuntimeError("DatasetPanel.show waits for a load: call it without the panel's lock")
        t0 = time.perf_counter()
        with self._lock:
            self._generation += 1
            generation = self._generation
            self.shown = Shown(step=step, index=index)
            dataset, points = self.dataset, self._points_choice()
        error = None
        try:
            # The reader back-projects while the RGB image decodes on another thread.
            sample, cloud, sanity = self.prefetcher.get(dataset, step, index, points)
        except Exception as e:  # SampleError for bad files; anything else is shown too, never raised
            error = e
        with self._lock:
            if generation != self._generation or dataset is not self.dataset:
                return {}  # a later switch (another click, another dataset) shows its own sample
            if error is not None:
                self._show_error(step, index, error)
                return {}
            t1 = time.perf_counter()
            self.shown.sample = sample
            self.predictions.sample_shown(sample)  # cached predictions drawn now, others when ready
            if sanity.done():
                self.shown.sanity = sanity.result()
            else:  # a jump: the figures follow when ready, off the path of the switch, through the
                # applier (the prefetch worker that computes them must never wait for this lock)
                sanity.add_done_callback(self.applier.on_done(functools.partial(self._sanity_ready, sample)))
            with self.session.client.atomic():
                self._draw_points(cloud)
                t2 = time.perf_counter()
                self._draw_ground_truth(sample)
                t3 = time.perf_counter()
            self._draw_images(sample)
            t4 = time.perf_counter()
            self._write_info(sample)
            self.framer.sample_shown(sample)  # unless the user moved the camera
            t5 = time.perf_counter()
            self._prefetch_neighbours(step, index)
            self.shown.timings_ms = {"load": (t1 - t0) * 1e3, "points": (t2 - t1) * 1e3, "ground_truth": (t3 - t2) * 1e3,
                                     "images": (t4 - t3) * 1e3, "info": (t5 - t4) * 1e3, "total": (t5 - t0) * 1e3}
            return self.shown.timings_ms

    def _sanity_ready(self, sample, future: Future) -> None:
        if future.cancelled() or future.exception() is not None:
            return
        with self._lock:
            if self.shown.sample is sample:
                self.shown.sanity = future.result()
                self._write_info(sample)

    def _prefetch_neighbours(self, step: int, index: int) -> None:
        count = self.dataset.count(step)
        keys = [(step, i) for i in (index + 1, index - 1) if 0 <= i < count]
        points = self._points_choice()
        self.prefetcher.prefetch(self.dataset, keys, points)
        self.predictions.prefetch(keys)
        # Under a corruption, the sample at the severities next to the shown one are neighbours too:
        # a step of the Severity slider then finds its sample loaded, as Next does (after Next's).
        spec = self.corruption_spec()
        if spec is not None and self.clean_dataset is not None:
            for severity in (spec["severity"] + 1, spec["severity"] - 1):
                if 1 <= severity <= 5:
                    other = self._read_through_at(severity)
                    self.prefetcher.prefetch(other, [(step, index)], points)

    def _read_through_at(self, severity: int):
        """The opened dataset read through the chosen corruption at ``severity`` (shared, as the app keeps it)."""
        return self.app.read_through(self.clean_dataset, {**self.corruption_spec(), "severity": severity})

    def _show_error(self, step: int, index: int, error: Exception) -> None:
        self.shown.error = str(error)
        self.predictions.sample_shown(None)
        gid = self.dataset.global_id(step, index) if self.dataset.count(step) else f"step {step}"
        self.sample_info.content = f"**Sample {md_code(gid)} failed to load**\n\n{md_block(error)}\n\nUse Next to go on."
        for group in ("points", "target_box", "assembly_box", "cad", "ghost", "keypoints"):
            self.layers.set_visible(group, False)

    def _points_choice(self) -> tuple[int | None, int | None]:
        """(n_points, background_grid_points) of the cloud to show: the "Points shown" choice (the
        default for a value a page sent that is not one of the choices: a bad message from one tab
        must not break that tab's every later switch)."""
        return POINT_CHOICES.get(self.point_count.value, POINT_CHOICES[DEFAULT_POINTS_CHOICE])

    def _draw_points(self, cloud=None) -> None:
        """Send the points; ``cloud`` is the back-projection at the chosen count, if already made."""
        sample = self.shown.sample
        n_points, grid_points = self._points_choice()
        if cloud is None:
            cloud = sample.point_cloud(n_points=n_points, seed=0, normals=False, background_grid_points=grid_points)
        if len(cloud) > MAX_POINTS_SHOWN:  # more than a software-rendered browser draws without freezing
            cloud = sample.point_cloud(n_points=MAX_POINTS_SHOWN, seed=0, normals=False)
        # (A random draw of MAX_POINTS_SHOWN, this one or the one shown, has no grid.)
        stride = (1 if grid_points is None or len(cloud) >= MAX_POINTS_SHOWN
                  else grid_stride(sample.height, sample.width, grid_points))
        self.shown.cloud = cloud
        self.shown.pixel_stride = stride
        self.shown.colours = {}
        if self.predictions.draws_points(self.colour_by.value):  # a method's own labelled points
            self.predictions.draw_points(self.colour_by.value)
            return
        self.predictions.points_drawn = False
        self.layers.set_cloud(cloud.xyz, self._colours(self.colour_by.value), self.point_size_mm.value / 1000,
                              on_grid=grid_point_mask(sample, cloud, stride) if stride > 1 else None, grid_scale=stride)
        self.layers.set_visible("points", bool(self.toggles["Points"].value))

    def _colours(self, mode: str) -> np.ndarray:
        if mode not in self.shown.colours:
            self.shown.colours[mode] = point_colours(self.shown.cloud, mode)
        return self.shown.colours[mode]

    def _recolour(self) -> None:
        with self._lock:
            if self.shown.cloud is not None:
                if self.predictions.draws_points(self.colour_by.value) or self.predictions.points_drawn:
                    self._draw_points(self.shown.cloud)  # other points than the sample's: send them
                else:
                    self.layers.set_colours(self._colours(self.colour_by.value))
                self.legend.content = self._legend()

    def _redraw_points(self) -> None:
        with self._lock:
            if self.shown.sample is not None:
                self._draw_points()
                self._write_info(self.shown.sample)

    def _draw_ground_truth(self, sample) -> None:
        kit = sample.kit
        step = kit.step(sample.step)
        target = kit.parts[step.target]
        T_cam_target = sample.T_cam_part.get(step.target)
        T_cam_base = sample.T_cam_part.get(step.base)
        T_cam_assembled = T_cam_base @ kit.T_base_target(step.target) if T_cam_base is not None else None
        self.layers.set_boxes("gt", None if T_cam_target is None else box_corners_cam(target, T_cam_target),
                              None if T_cam_assembled is None else box_corners_cam(target, T_cam_assembled), dashed=True)
        shown_parts = {n: sample.T_cam_part[n] for n in (step.target, step.base, *step.assembled) if n in sample.T_cam_part}
        self.layers.set_cad(shown_parts, {step.target: roles.TARGET_RGB, step.base: roles.BASE_RGB})
        self.layers.set_ghost(target, T_cam_assembled)
        keypoints = self.app.target_keypoints(kit, step.target)  # in the target's frame
        self.layers.set_keypoints(keypoints, T_cam_target, T_cam_assembled,
                                  radius_m=0.0 if keypoints is None else target.diameter_m * 0.025)
        for label, group in LAYER_TOGGLES.items():
            self.layers.set_visible(group, bool(self.toggles[label].value))

    def _draw_images(self, sample) -> None:
        h, w = sample.depth_m.shape
        size = (PANEL_IMAGE_WIDTH, max(1, round(h * PANEL_IMAGE_WIDTH / w)))
        rgb_small = cv2.resize(sample.rgb, size, interpolation=cv2.INTER_AREA)
        self.rgb_image.image = rgb_small
        self.depth_image.image = depth_colour_image(sample.depth_m, PANEL_IMAGE_WIDTH)
        self.layers.set_camera(sample.K, w, h, rgb_small)

    def _write_info(self, sample) -> None:
        kit = sample.kit
        step = kit.step(sample.step)
        cloud = self.shown.cloud
        n_target = int((cloud.role == roles.ROLE_TARGET).sum())
        n_base = int((cloud.role == roles.ROLE_BASE).sum())
        visible_target_px = int((sample.labels == kit.order.index(step.target) + 1).sum())
        sanity = self.shown.sanity
        lines = [f"**{md_code(sample.id)}**: step {sample.step}, target {md_code(step.target)}, base {md_code(step.base)}",
                 f"points shown: {len(cloud):,} (target {n_target:,}, base {n_base:,})"
                 + (f", sampled down from more than {MAX_POINTS_SHOWN:,}" if len(cloud) == MAX_POINTS_SHOWN else "")
                 + (f"; of the rest (beyond {self.shown.pixel_stride} px of the parts) every "
                    f"{_ordinal(self.shown.pixel_stride)} pixel of each row and column, "
                    f"drawn {self.shown.pixel_stride}x as large (Points shown: all, for every pixel)"
                    if self.shown.pixel_stride > 1 else ""),
                 f"visible target pixels: {visible_target_px:,}"]
        corruption = sample.extras.get("corruption")
        if corruption:
            lines.insert(1, f"**read through {md_code(corruption['name'])} at severity {int(corruption['severity'])}** "
                            "(what the methods see; the boxes of the ground truth are the clean truth)")
        for part_name, label in ((step.target, "target"), (step.base, "base")):
            err = None if sanity is None else sanity.get(part_name)
            lines.append(f"GT reprojection ({label}): " + ("computing..." if sanity is None else
                                                          "not visible" if err is None else f"{err:.2f} mm mean"))
        if visible_target_px == 0:
            lines.insert(1, f"\n> **The target {md_code(step.target)} is fully occluded in this view.** "
                         "Its boxes and CAD model are still drawn from the ground truth.\n")
        self.sample_info.content = "  \n".join(lines)
        self.legend.content = self._legend()

    def _legend(self) -> str:
        mode = self.colour_by.value if hasattr(self, "colour_by") else "role"
        entries = []
        if mode == "role":
            entries += [(roles.TARGET_HEX, "target points", "fill"), (roles.BASE_HEX, "base points", "fill"),
                        ("#555555", "background points (own colour, dimmed)", "fill")]
        else:
            entries += [("#888888", f"points coloured by {mode}", "fill")]
        entries += [(roles.TARGET_BOX_HEX, "target box, ground truth (current pose)", "dashed"),
                    (roles.ASSEMBLY_BOX_HEX, "assembly box, ground truth (assembled pose)", "dashed"),
                    (roles.TARGET_HEX, "CAD: target (faint: its assembled pose)", "fill"),
                    (roles.BASE_HEX, "CAD: base", "fill"), (roles.OTHER_HEX, "CAD: other assembled parts", "fill"),
                    (roles.TARGET_BOX_HEX, "keypoints at the current pose", "fill"),
                    (roles.ASSEMBLY_BOX_HEX, "keypoints at the assembled pose", "fill")]
        return draw.legend_html(entries)

    # -- camera --------------------------------------------------------------------------------
    def camera_to_sample(self) -> None:
        """Put this tab's camera at the sample's camera (the scene's origin, looking along +z)."""
        sample = self.shown.sample
        if sample is None:
            return
        h, w = sample.depth_m.shape
        valid = sample.depth_m[sample.depth_m > 0]
        distance = float(np.median(valid)) if valid.size else 0.4
        self.layers.show_camera_image(False)  # from there the photo would fill the view
        look_at = ((w / 2 - sample.K[0, 2]) / sample.K[0, 0] * distance, (h / 2 - sample.K[1, 2]) / sample.K[1, 1] * distance,
                   distance)
        self.session.camera_placer.place(Framing.looking_at((0.0, 0.0, 0.0), look_at, up=(0.0, -1.0, 0.0),
                                                            fov_y=float(2 * np.arctan2(h / 2, sample.K[1, 1]))))
