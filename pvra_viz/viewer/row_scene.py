"""The 3D area of the Failures view and the Evaluation view: the selected row's sample drawn with the Dataset view's layers
(role-coloured points, dashed ground-truth boxes, the target and base CAD) and the row's method's
solid boxes beside them, its caption (e_step, pass / fail) as a label by its target box, as the
paper's figure writes it under each tile. The camera frames the step's target and base.

A row is loaded and drawn on this tab's own worker thread (one: a later click overtakes an earlier
one, which is then dropped), so a click answers at once; the method's prediction comes from the
app's method registry (cached, shared with the Dataset view) and is drawn when it arrives.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Callable

import numpy as np

from pvra_viz import roles
from pvra_viz.datasets.sample import grid_stride
from pvra_viz.markup import MAX_MESSAGE_CHARS, md_code, md_text
from pvra_viz.viewer import framing
from pvra_viz.viewer.prediction_layers import PredictionLayers
from pvra_viz.viewer.sample_layers import SampleLayers, box_corners_cam, grid_point_mask, point_colours

POINT_SIZE_M = 0.0015
# The step's target and base at every pixel (a close-up stays a surface, not a few blocks) and the
# rest on a grid of at most this many, drawn as many times larger as its stride but never within
# that stride of a part (they would cover its edge): a software-rendered browser redraws them all
# every frame, and the list beside it must stay quick.
GRID_POINTS_SHOWN = 12288
PREDICTION_WAIT_S = 120.0   # a CPU network on a busy machine; a hung predictor only leaves the boxes out
PREDICTION_SLICE_S = 0.2    # ... waited for in slices this long, so that a later click overtakes it
LABEL_OFFSET_M = 0.01


class RowScene:
    """Scene nodes under ``{root}/sample`` of one tab. ``on_drawn(text)`` reports each state."""

    def __init__(self, session, root: str, on_drawn: Callable[[str], None] | None = None) -> None:
        self.session = session
        self.app = session.app
        scene = session.client.scene
        self.root = f"{root}/sample"
        self.frame = scene.add_frame(self.root, show_axes=False)
        self.layers = SampleLayers(scene, self.root)
        self.predictions = PredictionLayers(scene, self.root)
        for group in ("keypoints", "camera"):
            self.layers.set_visible(group, False)  # the list and the boxes say it; no photo frustum here
        self.label = None
        self.on_drawn = on_drawn or (lambda _text: None)
        self._wanted: object | None = None  # the row asked for last
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pvra-row-scene")
        self._state_lock = threading.Lock()  # guards only the few fields below, never held while waiting
        self.row = None          # the row drawn
        self.sample = None
        self.framing: framing.Framing | None = None
        self.active = False
        self.placer = session.camera_placer  # the tab's: sends again until the browser is there
        session.on_disconnect.append(lambda: self._pool.shutdown(wait=False, cancel_futures=True))

    def show(self, row, dataset) -> Future:
        """Draw ``row``'s sample of ``dataset`` (on the worker); the Future ends once drawn."""
        with self._state_lock:
            self._wanted = row
        return self._pool.submit(self._draw, row, dataset)

    def clear(self) -> None:
        with self._state_lock:
            self._wanted = None
            self.row = self.sample = None
        self.frame.visible = False

    def set_active(self, active: bool) -> None:
        """The view is shown (or hidden); shown, the camera goes to the drawn sample's framing."""
        self.active = active
        if active and self.framing is not None:
            self.frame_camera()

    def frame_camera(self) -> None:
        if self.framing is not None:
            self.placer.place(self.framing)

    # -- on the worker ---------------------------------------------------------------------------
    def _stale(self, row) -> bool:
        with self._state_lock:
            return self._wanted is not row

    def _draw(self, row, dataset) -> None:
        if self._stale(row):
            return
        try:
            step, index = dataset.locate(row.sample_id)
            sample, cloud = dataset.sample_with_cloud(step, index, n_points=None, seed=0, normals=False,
                                                      background_grid_points=GRID_POINTS_SHOWN)
        except Exception as e:  # a missing or broken sample is said in the panel, the view goes on
            self.frame.visible = False
            self.on_drawn(f"**Cannot show {md_code(row.sample_id)}**: {md_text(e, MAX_MESSAGE_CHARS)}")
            return
        if self._stale(row):
            return
        kit = sample.kit
        st = kit.step(sample.step)
        target = kit.parts[st.target]
        T_cam_target = sample.T_cam_part.get(st.target)
        T_cam_base = sample.T_cam_part.get(st.base)
        T_cam_assembled = T_cam_base @ kit.T_base_target(st.target) if T_cam_base is not None else None
        framed = framing.camera_framing(self.session.client.camera, sample)
        method = self.app.methods.get(row.method) if hasattr(self.app, "methods") else None
        with self.session.client.atomic():
            self.layers.set_kit(kit)
            stride = grid_stride(sample.height, sample.width, GRID_POINTS_SHOWN)
            self.layers.set_cloud(cloud.xyz, point_colours(cloud, "role"), POINT_SIZE_M,
                                  on_grid=grid_point_mask(sample, cloud, stride) if stride > 1 else None, grid_scale=stride)
            self.layers.set_boxes("gt", None if T_cam_target is None else box_corners_cam(target, T_cam_target),
                                  None if T_cam_assembled is None else box_corners_cam(target, T_cam_assembled),
                                  dashed=True)
            shown = {n: sample.T_cam_part[n] for n in (st.target, st.base, *st.assembled) if n in sample.T_cam_part}
            self.layers.set_cad(shown, {st.target: roles.TARGET_RGB, st.base: roles.BASE_RGB})
            self.layers.set_ghost(target, T_cam_assembled)
            for slot in list(self.predictions.method_frames):
                self.predictions.clear(slot)
            self._set_label(row, None if T_cam_target is None else box_corners_cam(target, T_cam_target))
            self.frame.visible = True
        with self._state_lock:
            self.row, self.sample, self.framing = row, sample, framed
        if self.active:
            self.frame_camera()
        if method is None:
            self.on_drawn(f"{md_code(row.sample_id)}: ground truth only (method **{md_text(row.method)}** is not loaded in the app)")
            return
        self.on_drawn(f"{md_code(row.sample_id)}: running **{md_text(row.method)}**...")
        try:
            scored = self._wait(self.app.methods.prediction(dataset, sample, method), row)
            if scored is None:  # a later click: its row is drawn now, this one is dropped
                return
        except Exception as e:  # a timeout or a failed run: the ground truth stays drawn
            self.on_drawn(f"{md_code(row.sample_id)}: **{md_text(row.method)}** gave no prediction "
                         f"({type(e).__name__}: {md_text(e, MAX_MESSAGE_CHARS)})")
            return
        if self._stale(row):
            return
        prediction = scored.prediction
        with self.session.client.atomic():
            self.predictions.set_prediction(0, target, prediction.T_cam_target, prediction.T_cam_assembled)
            if prediction.T_cam_target is not None:
                self._set_label(row, box_corners_cam(target, prediction.T_cam_target))
        self.on_drawn(f"{md_code(row.sample_id)}: **{md_text(row.method)}** (solid boxes) beside the ground truth (dashed)")

    def _wait(self, future: Future, row):
        """The prediction of ``future``, None as soon as a later click makes ``row`` stale (waiting
        in slices: this tab's one worker must not sit for minutes on a row nobody looks at any
        more, while the row clicked since waits behind it)."""
        deadline = time.monotonic() + PREDICTION_WAIT_S
        while True:
            try:
                return future.result(timeout=PREDICTION_SLICE_S)
            except FutureTimeout:  # not the builtin TimeoutError before Python 3.11
                if self._stale(row):
                    return None
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no prediction within {PREDICTION_WAIT_S:.0f} s") from None

    def _set_label(self, row, corners: np.ndarray | None) -> None:
        """The caption just above the box (image up is -y), at its centre."""
        if corners is None:
            if self.label is not None:
                self.label.visible = False
            return
        position = corners.mean(axis=0)
        position[1] = corners[:, 1].min() - LABEL_OFFSET_M
        text = scene_caption(row)
        if self.label is None:
            self.label = self.session.client.scene.add_label(f"{self.root}/caption", text, position=position,
                                                             font_screen_scale=1.2)
        else:
            self.label.text = text
            self.label.position = position
            self.label.visible = True


def scene_caption(row) -> str:
    """The caption under a tile of the paper's figure: method, e_step, pass / fail."""
    if row.e_step is None:
        return f"{row.method}: no pose ({row.failure or 'no reason given'})"
    return f"{row.method}: e_step {row.e_step:.3f} {'pass' if row.passed else 'fail'}"
