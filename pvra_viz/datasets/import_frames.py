"""Frames as they come off a camera, made a BOP scene (``pvra-viz import-frames``).

Input: a folder of colour and depth images (``rgb/`` or ``color/`` or ``colour/`` beside ``depth/``,
paired by file stem; or one folder of ``<stem>_color.<ext>`` / ``<stem>_rgb.<ext>`` beside
``<stem>_depth.png``) and one camera file: BOP's ``camera.json`` (``fx, fy, cx, cy, width,
height, depth_scale``) or ``{"cam_K": [9 floats], "width", "height", "depth_scale"}``; depth_scale
is mm per depth unit, as BOP states it.

Output: a BOP dataset (``camera.json``, ``models/`` and ``kit.json`` of the kit, and
``<split>/<step:06d>/`` with ``rgb/``, ``depth/``, ``scene_camera.json``, an empty
``scene_gt.json`` for the poses to come, and ``frames.json``: which original file each image is).
The originals are copied, never changed. Another step's frames go into the same output as its
own scene.

What real recordings get wrong is named before anything is written: intrinsics missing, not a
pinhole camera, or not the images' size; depth in the wrong unit (the median depth of the first
frames is far outside a table-top camera's 0.15-3 m, and a depth scale 10, 100 or 1000 times
larger or smaller would put it inside: that one is suggested); colour and depth of different
sizes in every frame. One unreadable frame, or one whose colour and depth sizes differ, is that
frame's error: listed, left out, the others imported.
"""

from __future__ import annotations

import math
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pvra_viz.datasets import files
from pvra_viz.datasets.sample import DatasetError, SampleError

COLOUR_DIRS = ("rgb", "color", "colour", "image")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
PLAUSIBLE_MM = (150.0, 3000.0)   # a table-top RGB-D camera: the table 0.15 .. 3 m away
UNIT_FACTORS = (10.0, 100.0, 1000.0, 0.1, 0.01, 0.001)
_PAIRED = re.compile(r"^(?P<stem>.+?)[_-](?P<kind>color|colour|rgb|depth)$", re.IGNORECASE)


@dataclass
class Frame:
    stem: str
    colour: Path
    depth: Path


@dataclass
class ImportResult:
    scene: Path
    frames: int = 0
    failures: list[str] = field(default_factory=list)


def _natural(text: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def find_frames(folder: Path) -> list[Frame]:
    """The (colour, depth) pairs of a recording folder, in natural order of their stems."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder (expected colour and depth images)")
    colour_dir = next((folder / d for d in COLOUR_DIRS if (folder / d).is_dir()), None)
    if colour_dir is not None and (folder / "depth").is_dir():
        colours = {p.stem: p for p in colour_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS}
        depths = {p.stem: p for p in (folder / "depth").iterdir() if p.suffix.lower() == ".png"}
    else:
        colours, depths = {}, {}
        for p in folder.iterdir():
            m = _PAIRED.match(p.stem)
            if m and p.suffix.lower() in IMAGE_EXTS:
                (depths if m["kind"].lower() == "depth" else colours)[m["stem"]] = p
    if not colours and not depths:
        raise DatasetError(f"{folder}: no frames found: expected rgb/ (or color/) beside depth/ with images paired "
                           "by name, or files named <stem>_color.png and <stem>_depth.png")
    unpaired = sorted(set(colours) ^ set(depths), key=_natural)
    if unpaired and not (set(colours) & set(depths)):
        raise DatasetError(f"{folder}: no colour image has a depth image of the same name (e.g. {unpaired[0]!r})")
    return [Frame(stem, colours[stem], depths[stem]) for stem in sorted(set(colours) & set(depths), key=_natural)]


def read_camera(path: Path) -> tuple[np.ndarray, int, int, float]:
    """(K, width, height, depth_scale mm per unit) of a camera file; DatasetError naming the field."""
    path = Path(path)
    try:
        cam = files.read_json(path, "camera file")
        where = str(path)
        if isinstance(cam, dict) and "cam_K" in cam:
            K = files.intrinsics(cam, "cam_K", where)
        else:
            K = np.array([[files.number(cam, "fx", where), 0, files.number(cam, "cx", where)],
                          [0, files.number(cam, "fy", where), files.number(cam, "cy", where)], [0, 0, 1]], float)
        width, height = (int(files.number(cam, k, where)) for k in ("width", "height"))
        depth_scale = files.number(cam, "depth_scale", where)
    except SampleError as e:
        raise DatasetError(f"{e} (a camera file has fx, fy, cx, cy or cam_K, width, height and depth_scale in "
                           "mm per depth unit)") from None
    if not (0 <= K[0, 2] < width and 0 <= K[1, 2] < height):
        raise DatasetError(f"{path}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) is outside the {width}x{height} "
                           "image: are width and height, or cx and cy, swapped?")
    return K, width, height, depth_scale


def check_depth_unit(median_mm: float, depth_scale: float, where: str) -> None:
    """DatasetError when the median depth is not a table-top camera's and another unit would be."""
    lo, hi = PLAUSIBLE_MM
    if lo <= median_mm <= hi:
        return
    fits = [f for f in UNIT_FACTORS if lo <= median_mm * f <= hi]
    suggestion = ""
    if fits:
        f = min(fits, key=lambda f: abs(math.log(median_mm * f / 600.0)))
        suggestion = (f"; with depth_scale {depth_scale * f:g} ({f:g} x) it would be {median_mm * f:.0f} mm: pass "
                      f"--depth-scale {depth_scale * f:g} if that is the sensor's unit")
    raise DatasetError(f"{where}: depth in the wrong unit? The median depth is {median_mm:.1f} mm with depth_scale "
                       f"{depth_scale:g} mm per unit, outside a table-top camera's {lo:.0f}-{hi:.0f} mm{suggestion}")


def _read_pair(frame: Frame, width: int, height: int) -> np.ndarray:
    """The frame's raw depth (uint16), checking both images; SampleError naming the file otherwise."""
    colour = files.decode_image(frame.colour, "colour image")
    depth = files.decode_image(frame.depth, "depth image")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise SampleError(f"{frame.depth}: expected a single-channel 16-bit depth PNG, got {depth.dtype} with "
                          f"{1 if depth.ndim == 2 else depth.shape[2]} channel(s)")
    if colour.shape[:2] != depth.shape:
        raise SampleError(f"{frame.colour} is {colour.shape[1]}x{colour.shape[0]} but {frame.depth} is "
                          f"{depth.shape[1]}x{depth.shape[0]}: colour and depth must be registered at one size")
    if depth.shape != (height, width):
        raise SampleError(f"{frame.depth} is {depth.shape[1]}x{depth.shape[0]}, the camera file says {width}x{height}")
    return depth


def _check_split(split: str) -> None:
    from pvra_viz.io import UnsafePathError, check_name

    try:
        check_name(split, "--split")
    except UnsafePathError as e:
        raise DatasetError(f"{e}. Nothing was changed.") from None


def _check_same_camera(out: Path, width: int, height: int) -> None:
    try:
        camera_now = files.read_json(out / "camera.json", "camera file")
    except SampleError as e:
        raise DatasetError(f"{e}; it was written by the first import into {out}. Nothing was changed.") from None
    if not isinstance(camera_now, dict) or [camera_now.get(k) for k in ("width", "height")] != [width, height]:
        got = f"{camera_now.get('width')}x{camera_now.get('height')}" if isinstance(camera_now, dict) else "not an object"
        raise DatasetError(f"{out / 'camera.json'}: the folder's camera is {got}, these frames {width}x{height}: "
                           "import them into another folder. Nothing was changed.")


def _check_same_kit(out: Path, kit) -> None:
    """Every scene of one output shares its kit.json and models/ (the obj ids): a later import with
    another kit would silently renumber the parts of the scenes annotated before."""
    from pvra_viz.datasets.bop import KIT_FILE, bop_obj_ids

    path = out / KIT_FILE
    if not path.is_file():
        return
    try:
        spec = files.read_json(path, "kit file")
        had = (spec["name"], {p["name"]: int(p["obj_id"]) for p in spec["parts"]})
    except (SampleError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read the kit the first import wrote ({e}). Nothing was changed.") from None
    now = (kit.name, {name: int(oid) for name, oid in bop_obj_ids(kit).items()})
    if had != now:
        raise DatasetError(f"{path}: {out} was imported with kit '{had[0]}' (parts {', '.join(had[1])}), not "
                           f"kit '{now[0]}' (parts {', '.join(now[1])}): import these frames into another folder. "
                           "Nothing was changed.")


def _check_only_imported(out: Path, scene: Path) -> None:
    """--overwrite replaces the frames an import wrote; a scene that holds more (poses annotated
    since, gt-info's masks, a draft) is refused, so that an import never deletes a user's work."""
    from pvra_viz import manifest

    rels = [p.relative_to(out).as_posix() for p in sorted(scene.rglob("*")) if p.is_file()]
    theirs = manifest.foreign_files(out, "import-frames", rels)
    if theirs:
        shown = ", ".join(r.split("/", 2)[-1] for r in theirs[:4]) + (f" and {len(theirs) - 4} more" if len(theirs) > 4 else "")
        raise DatasetError(f"{scene}: holds files import-frames did not write or that changed since ({shown}): "
                           "annotations or masks made on these frames. --overwrite would delete them; move the "
                           "scene aside first, or import into another --split or folder. Nothing was changed.")


def import_frames(folder: Path, camera: Path, out: Path, kit, step: int, split: str = "train",
                  depth_scale: float | None = None, overwrite: bool = False) -> ImportResult:
    """Import a recording folder as scene ``step`` of the BOP dataset ``out`` (new, or a previous
    import's). DatasetError, nothing written, for what makes the whole recording unusable."""
    from pvra_viz import manifest
    from pvra_viz.datasets.bop import BopWriter

    if step not in range(1, kit.n_steps + 1):
        raise DatasetError(f"--step {step}: kit '{kit.name}' has assembly steps 1..{kit.n_steps}")
    _check_split(split)
    frames = find_frames(folder)
    K, width, height, scale = read_camera(camera)
    if depth_scale is not None:
        scale = float(depth_scale)
    depths, failures = {}, []
    for frame in frames:
        try:
            depths[frame.stem] = _read_pair(frame, width, height)
        except SampleError as e:
            failures.append(str(e))
    if not depths:
        raise DatasetError(f"{folder}: no frame could be imported: {failures[0] if failures else 'none found'}")
    firsts = [d[d > 0] for d in list(depths.values())[:5]]
    valid = np.concatenate(firsts) if firsts else np.zeros(0)
    if valid.size == 0:
        raise DatasetError(f"{folder}: the first frames have no depth at all (every pixel 0)")
    check_depth_unit(float(np.median(valid)) * scale, scale, str(frames[0].depth.parent))

    out = Path(out)
    scene = out / split / f"{step:06d}"
    if out.exists() and any(out.iterdir()):
        if not (out / manifest.manifest_name("import-frames")).is_file():
            raise DatasetError(f"{out}: holds files pvra-viz import-frames did not write; choose a new or empty "
                               "folder. Nothing was changed.")
        if scene.exists() and not overwrite:
            raise DatasetError(f"{scene}: step {step} was imported already; pass --overwrite to import it again. "
                               "Nothing was changed.")
        _check_same_camera(out, width, height)
        _check_same_kit(out, kit)
        if scene.exists():
            _check_only_imported(out, scene)
    staging = scene.parent / f".{scene.name}.importing"  # the new scene, renamed into place when complete
    if staging.exists():
        shutil.rmtree(staging)  # a stopped import's
    BopWriter(out, kit, depth_scale=scale, split=split)  # models/, kit.json
    files.write_json(out / "camera.json", {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": scale,
                                           "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": height,
                                           "width": width})
    cameras, origins, written = {}, {}, []
    for im, frame in enumerate(f for f in frames if f.stem in depths):
        ext = frame.colour.suffix.lower().replace(".jpeg", ".jpg")
        for rel, source in ((f"rgb/{im:06d}{ext}", frame.colour), (f"depth/{im:06d}.png", frame.depth)):
            files.write_bytes(staging / rel, source.read_bytes())
            written.append(f"{split}/{step:06d}/{rel}")
        cameras[str(im)] = {"cam_K": [float(x) for x in K.reshape(-1)], "depth_scale": scale}
        origins[str(im)] = {"colour": str(frame.colour.resolve()), "depth": str(frame.depth.resolve())}
    from pvra_viz.datasets.bop import save_bop_json

    save_bop_json(staging / "scene_camera.json", cameras)
    save_bop_json(staging / "scene_gt.json", {})
    files.write_json(staging / "frames.json", {"source": str(Path(folder).resolve()), "step": step, "images": origins})
    if scene.exists():  # --overwrite of a scene that holds only what the last import wrote
        old = scene.parent / f".{scene.name}.replaced"
        if old.exists():
            shutil.rmtree(old)
        scene.rename(old)
        staging.rename(scene)
        shutil.rmtree(old)
    else:
        staging.rename(scene)
    # Only what it wrote is listed: gt-info's masks and the annotations added later are not its.
    written += [f"{split}/{step:06d}/{name}" for name in ("scene_camera.json", "scene_gt.json", "frames.json")]
    written += ["camera.json", "kit.json", *(p.relative_to(out).as_posix() for p in (out / "models").iterdir())]
    manifest.record_files(out, "import-frames", written)
    return ImportResult(scene=scene, frames=len(cameras), failures=failures)
