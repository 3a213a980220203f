"""The paper's qualitative figure, without a browser: methods as rows, samples as columns, each
tile the sample's RGB image with the target box (green) and the assembly box (red) drawn from
the CAD bounding box of the target part, projected with the sample's intrinsics. A method's
boxes are solid, the ground truth dashed; the caption under each tile is the metrics module's
per-sample score, "T/A: x/y mm, e_step = z, pass/fail".

Drawing is OpenCV on numpy images; this module imports no viewer code and no matplotlib.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from pvra_viz import geometry, roles

TILE_WIDTH = 480            # pixels of one sample's image in the grid (the RGB is resized to it)
CAPTION_H = 30              # the caption strip under each tile
HEADER_H = 30               # the sample ids above the columns
LABEL_W = 150               # the method names left of the rows
GAP = 6                     # white space between tiles
LINE_PX = 2                 # box edge thickness
DASH_PX, DASH_GAP_PX = 9, 6  # ground-truth dash pattern, pixels along the edge
FONT = cv2.FONT_HERSHEY_SIMPLEX
PASS_RGB = (0, 120, 0)
FAIL_RGB = (190, 0, 0)


@dataclass
class Tile:
    """One cell of the grid: a sample seen by a method, with its score (None: not scored)."""

    sample: object                  # pvra_viz.datasets.Sample
    prediction: object | None       # pvra_viz.predictors.Prediction
    caption: str
    passed: bool | None


def ground_truth_corners(sample) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(8, 3) camera-frame corners of the target's CAD box at its ground-truth current and
    assembled poses (``T_cam_base @ T_base_target``); None where the sample lacks a pose."""
    kit = sample.kit
    part = kit.parts[sample.target]
    T_cam_target = sample.T_cam_part.get(sample.target)
    T_cam_base = sample.T_cam_part.get(sample.base)
    T_cam_assembled = None if T_cam_base is None else T_cam_base @ kit.T_base_target(sample.target)
    return (None if T_cam_target is None else geometry.transform_points(T_cam_target, part.bbox_corners),
            None if T_cam_assembled is None else geometry.transform_points(T_cam_assembled, part.bbox_corners))


def predicted_corners(sample, prediction) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The same box at a prediction's target and assembled poses (None where it has none)."""
    part = sample.kit.parts[sample.target]
    if prediction is None:
        return None, None
    return tuple(None if T is None else geometry.transform_points(np.asarray(T, float), part.bbox_corners)
                 for T in (prediction.T_cam_target, prediction.T_cam_assembled))


def box_edges_px(K: np.ndarray, corners_cam: np.ndarray, scale: float = 1.0, min_z_m: float = 1e-3) -> np.ndarray:
    """(E, 2, 2) pixel segments of a box's 12 edges (image scaled by ``scale``); an edge with an end
    behind the camera is left out (a box that far off is off the image anyway)."""
    segments = geometry.box_edge_segments(corners_cam)              # (12, 2, 3)
    in_front = (segments[..., 2] > min_z_m).all(axis=1)
    segments = segments[in_front]
    if len(segments) == 0:
        return np.zeros((0, 2, 2))
    uv = geometry.project_points(K, segments.reshape(-1, 3)).reshape(-1, 2, 2)
    return uv * scale


def draw_segments(img: np.ndarray, segments_px: np.ndarray, rgb: tuple[int, int, int], dashed: bool,
                  thickness: int = LINE_PX) -> None:
    """Draw pixel segments on an RGB image in place, solid or dashed (dashes start at each corner)."""
    colour = tuple(int(c) for c in rgb)
    h, w = img.shape[:2]
    limit = 4.0 * max(h, w)  # cv2 wants int coordinates; a far-off corner is clipped, not overflowed
    for a, b in segments_px:
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            continue
        if dashed:
            length = float(np.linalg.norm(b - a))
            n = max(1, int(np.ceil(length / (DASH_PX + DASH_GAP_PX))))
            starts = np.arange(n) * (DASH_PX + DASH_GAP_PX) / max(length, 1e-9)
            ends = np.minimum(starts + DASH_PX / max(length, 1e-9), 1.0)
            pieces = [(a + (b - a) * s, a + (b - a) * e) for s, e in zip(starts, ends) if s < 1.0]
        else:
            pieces = [(a, b)]
        for p, q in pieces:
            p, q = np.clip(p, -limit, limit), np.clip(q, -limit, limit)
            cv2.line(img, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))), colour,
                     thickness, cv2.LINE_8)


def draw_boxes(img: np.ndarray, K: np.ndarray, target_cam: np.ndarray | None, assembly_cam: np.ndarray | None,
               dashed: bool, scale: float = 1.0) -> None:
    """The target box (green) and the assembly box (red) on an RGB image, in place."""
    for corners, rgb in ((target_cam, roles.TARGET_BOX_RGB), (assembly_cam, roles.ASSEMBLY_BOX_RGB)):
        if corners is not None:
            draw_segments(img, box_edges_px(K, corners, scale), rgb, dashed)


def sample_image(sample, prediction, tile_width: int = TILE_WIDTH) -> np.ndarray:
    """The sample's RGB at ``tile_width`` with the ground truth dashed and the prediction solid."""
    h, w = sample.rgb.shape[:2]
    scale = tile_width / w
    size = (tile_width, max(1, round(h * scale)))
    img = cv2.resize(sample.rgb, size, interpolation=cv2.INTER_AREA) if scale != 1 else sample.rgb.copy()
    img = np.ascontiguousarray(img)
    draw_boxes(img, sample.K, *ground_truth_corners(sample), dashed=True, scale=scale)
    draw_boxes(img, sample.K, *predicted_corners(sample, prediction), dashed=False, scale=scale)
    return img


def caption(score) -> tuple[str, bool | None]:
    """The paper's caption for one per-sample score (the metrics module's record) and pass/fail.

    ``score`` needs ``mssd_target_mm``, ``mssd_assembly_mm``, ``e_step``, ``passed`` and
    ``failure`` (None when the method gave a pose)."""
    if score is None:
        return "not scored", None
    if getattr(score, "e_step", None) is None or score.mssd_target_mm is None or score.mssd_assembly_mm is None:
        reason = getattr(score, "failure", None) or "no pose"
        return f"no pose: {reason}", False
    verdict = "pass" if score.passed else "fail"
    return (f"T/A: {score.mssd_target_mm:.1f}/{score.mssd_assembly_mm:.1f} mm, e_step = {score.e_step:.3f}, {verdict}",
            bool(score.passed))


def _text(img: np.ndarray, text: str, org: tuple[int, int], max_width: int, rgb=(0, 0, 0), scale: float = 0.5) -> None:
    """Put text, shrunk until it fits ``max_width`` pixels."""
    while scale > 0.3 and cv2.getTextSize(text, FONT, scale, 1)[0][0] > max_width:
        scale -= 0.05
    cv2.putText(img, text, org, FONT, scale, tuple(int(c) for c in rgb), 1, cv2.LINE_AA)


def grid_image(rows: Sequence[tuple[str, Sequence[Tile]]], column_titles: Sequence[str],
               tile_width: int = TILE_WIDTH) -> np.ndarray:
    """Assemble tiles into one RGB image: a header of column titles, a label per row."""
    tiles = [[sample_image(t.sample, t.prediction, tile_width) for t in row] for _, row in rows]
    tile_h = max((im.shape[0] for row in tiles for im in row), default=1)
    n_rows, n_cols = len(rows), len(column_titles)
    height = HEADER_H + n_rows * (tile_h + CAPTION_H + GAP)
    width = LABEL_W + n_cols * (tile_width + GAP)
    out = np.full((height, width, 3), 255, np.uint8)
    for c, title in enumerate(column_titles):
        _text(out, title, (LABEL_W + c * (tile_width + GAP) + 4, HEADER_H - 10), tile_width - 8, scale=0.55)
    for r, ((name, row), images) in enumerate(zip(rows, tiles)):
        y0 = HEADER_H + r * (tile_h + CAPTION_H + GAP)
        _text(out, name, (6, y0 + tile_h // 2), LABEL_W - 12, scale=0.6)
        for c, (tile, im) in enumerate(zip(row, images)):
            x0 = LABEL_W + c * (tile_width + GAP)
            out[y0:y0 + im.shape[0], x0:x0 + im.shape[1]] = im
            colour = (0, 0, 0) if tile.passed is None else PASS_RGB if tile.passed else FAIL_RGB
            _text(out, tile.caption, (x0 + 2, y0 + tile_h + CAPTION_H - 10), tile_width - 4, colour)
    return out


def qualitative_figure(samples: Sequence, methods: Sequence, score: Callable,
                       tile_width: int = TILE_WIDTH) -> tuple[np.ndarray, list[list[Tile]]]:
    """The grid for ``samples`` (Sample objects) and ``methods`` (objects with ``name`` and
    ``prediction(sample) -> Prediction``). ``score(sample, prediction)`` is the metrics module's
    per-sample scoring, :func:`pvra_viz.metrics.errors.score_sample` (passed in: the metrics'
    report.html draws its tiles with this module, so this module imports no metrics).
    Returns the RGB image and the tiles (for tests and callers that want the numbers)."""
    rows = []
    for method in methods:
        row = []
        for sample in samples:
            prediction = predict(method, sample)
            text, passed = caption(score(sample, prediction))
            row.append(Tile(sample, prediction, text, passed))
        rows.append((method.name, row))
    image = grid_image(rows, [s.id for s in samples], tile_width)
    return image, [row for _, row in rows]


def predict(method, sample):
    """A method's Prediction for a sample: ``method.prediction(sample)`` (a resolved method, which
    may read a prediction file) or ``method.predict(sample)`` (a plain Predictor)."""
    fn = getattr(method, "prediction", None)
    return fn(sample) if callable(fn) else method.predict(sample)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB image as PNG, atomically (a crash leaves the old figure or none)."""
    from pvra_viz.io import atomic_write_bytes

    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the figure as PNG")
    atomic_write_bytes(path, data.tobytes())
    return Path(path)
