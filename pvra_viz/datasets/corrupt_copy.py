"""A corrupted copy of a dataset, in its own layout, for methods outside pvra-viz: the same files
with the colour and depth images, the intrinsics a method is given and, under an occluder, the
per-pixel labels as :class:`~pvra_viz.datasets.corrupted.CorruptedDataset` reads them. The
ground-truth poses are copied unchanged; ``corruption.json`` at the top says what was done.

6DAPose: ``stage_<s>/rgb``, ``depth`` (mm x depth_scale), ``seg_maps`` and ``scene_camera.json``'s
``*cam_K`` equal to the clean K. BOP: ``rgb`` (its own extension), ``depth``, ``mask_visib``,
``scene_camera.json``'s ``cam_K`` and, when present, ``scene_gt_info.json``'s visible counts.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from pvra_viz import manifest
from pvra_viz.datasets.corrupted import CorruptedDataset
from pvra_viz.datasets.files import depth_to_png, write_bytes
from pvra_viz.datasets.sample import SampleError
from pvra_viz.datasets.gt_info import bbox_2d

MANIFEST_COMMAND = "corrupt"


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError("cannot encode a PNG image")
    return buf.tobytes()


def _image_bytes(rgb: np.ndarray, path: Path) -> bytes:
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if path.suffix.lower() in (".jpg", ".jpeg"):
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise OSError(f"{path}: cannot encode a JPEG image")
        return buf.tobytes()
    return _png(bgr)


def _depth_bytes(depth_m: np.ndarray, depth_scale: float) -> bytes:
    return _png(depth_to_png(np.asarray(depth_m), depth_scale))  # beyond the PNG's range: no measurement


def _with_K(entry: dict, clean_K: np.ndarray, K: np.ndarray) -> dict:
    """``entry`` with every ``*cam_K`` field that holds the clean K set to ``K``."""
    out = dict(entry)
    for key, value in entry.items():
        if key.endswith("cam_K") and np.allclose(np.asarray(value, float).reshape(-1), clean_K.reshape(-1)):
            out[key] = [float(x) for x in K.reshape(-1)]
    return out


def write_corrupted_copy(dataset: CorruptedDataset, out: str | Path,
                         progress: Callable[[int, int], None] | None = None) -> tuple[Path, list[str]]:
    """Copy ``dataset``'s clean folder to ``out`` and rewrite what the corruption changes, sample by
    sample; returns ``out`` and the samples that could not be read (copied as they were, listed in
    corruption.json). ``out``: new, empty, or a previous corrupted copy (its manifest). The copy is
    built beside ``out`` and moved into place when complete: a failure leaves ``out`` as it was."""
    import os

    from pvra_viz.datasets.files import staged_writes

    out = manifest.check_replaceable(out, MANIFEST_COMMAND, "pvra-viz corrupt")
    src = Path(dataset.inner.root)
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise ValueError(f"--out {out}: inside the dataset it corrupts ({src}); choose a folder outside it")
    building = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(building, ignore_errors=True)
    try:
        with staged_writes():
            skipped = _build(dataset, src, building, progress)
        # Again: the build takes minutes, and a file put into out meanwhile is not ours to delete.
        manifest.check_replaceable(out, MANIFEST_COMMAND, "pvra-viz corrupt")
        if out.exists():
            shutil.rmtree(out)  # empty, or a previous copy the manifest vouches for
        building.rename(out)
    finally:
        shutil.rmtree(building, ignore_errors=True)
    manifest.record_folder(out, MANIFEST_COMMAND)
    return out, skipped


def _build(dataset: CorruptedDataset, src: Path, out: Path, progress) -> list[str]:
    """Build the copy in ``out``; returns the samples that could not be read (left as they were)."""
    inner = dataset.inner
    shutil.copytree(src, out, ignore=shutil.ignore_patterns(".pvra-viz-*.json"))
    keys = list(inner.keys())
    cameras: dict[Path, dict[int, dict]] = {}  # scene_camera.json of a folder -> sample -> its changed entry
    infos: dict[Path, dict[int, np.ndarray]] = {}  # BOP scene folder -> image -> labels under an occluder
    skipped = []
    for done, (step, index) in enumerate(keys, start=1):
        try:
            clean = inner.sample(step, index)
            sample = dataset.sample(step, index)
        except SampleError as e:  # one bad sample: its files stay as they were (as unreadable), listed
            skipped.append(str(e))
            if progress is not None:
                progress(done, len(keys))
            continue
        name = inner.name(step, index)
        if inner.layout == "6dapose":
            folder = out / Path(inner._stages[step].path).relative_to(src)
            entry = inner._stages[step].camera.get(name)
            write_bytes(folder / "rgb" / f"{name}.png", _image_bytes(sample.rgb, folder / "rgb" / f"{name}.png"))
            write_bytes(folder / "depth" / f"{name}.png", _depth_bytes(sample.depth_m, float(entry["depth_scale"])))
            if not np.array_equal(sample.labels, clean.labels):
                seg = folder / "seg_maps" / f"{name}_seg_map.npy"
                original = np.load(seg, allow_pickle=False)
                np.save(seg, sample.labels.astype(original.dtype, copy=False), allow_pickle=False)
        else:
            scene = inner._scenes[step]
            folder = out / Path(scene.path).relative_to(src)
            entry = scene.camera.get(name)
            rgb_path = folder / "rgb" / scene.rgb_ext.get(name, f"{name:06d}.png")
            write_bytes(rgb_path, _image_bytes(sample.rgb, rgb_path))
            # The root camera.json only where the entry has no scale of its own (it may not exist).
            scale = float(entry["depth_scale"]) if "depth_scale" in entry \
                else float(inner._default_depth_scale(str(scene.camera.path)))
            write_bytes(folder / "depth" / f"{name:06d}.png", _depth_bytes(sample.depth_m, scale))
            if not np.array_equal(sample.labels, clean.labels):
                for j, g in enumerate(scene.gt.get(name)):
                    part = inner._part_of_id.get(int(g["obj_id"]))
                    if part is not None:
                        mask = (sample.labels == sample.part_label(part)).astype(np.uint8) * 255
                        write_bytes(folder / "mask_visib" / f"{name:06d}_{j:06d}.png", _png(mask))
                infos.setdefault(folder, {})[name] = sample.labels
        if not np.array_equal(sample.K, clean.K):
            cameras.setdefault(folder / "scene_camera.json", {})[name] = _with_K(entry, clean.K, sample.K)
        if progress is not None:
            progress(done, len(keys))
    for path, changed in cameras.items():
        _rewrite_camera(path, changed, inner.layout)
    for folder, labels in infos.items():
        _rewrite_gt_info(folder, labels, inner)
    c = dataset.corruption
    (out / "corruption.json").write_text(json.dumps(
        {"corruption": c.name, "family": c.family, "severity": dataset.severity, "seed": dataset.seed,
         "source": str(src), "skipped": skipped}, indent=1) + "\n")
    return skipped


def _rewrite_camera(path: Path, changed: dict[int, dict], layout: str) -> None:
    if layout == "6dapose":  # JSON lines, line n = {"<n>": entry}
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            obj = json.loads(line)
            key = next(iter(obj))
            if int(key) in changed:
                lines[i] = json.dumps({key: changed[int(key)]})
        path.write_text("\n".join(lines) + "\n")
    else:
        data = json.loads(path.read_text())
        for name, entry in changed.items():
            data[str(name)] = entry
        path.write_text(json.dumps(data, indent=1))


def _rewrite_gt_info(folder: Path, labels_of: dict[int, np.ndarray], inner) -> None:
    """BOP's visible pixel counts and visible fraction where an occluder changed the labels."""
    path = folder / "scene_gt_info.json"
    if not path.is_file():
        return
    info = json.loads(path.read_text())
    gt = json.loads((folder / "scene_gt.json").read_text())
    for name, labels in labels_of.items():
        for j, (g, entry) in enumerate(zip(gt.get(str(name), []), info.get(str(name), []))):
            part = inner._part_of_id.get(int(g["obj_id"]))
            if part is None:
                continue
            visible = labels == inner.kit.order.index(part) + 1
            entry["px_count_visib"] = int(visible.sum())
            total = entry.get("px_count_all") or 0
            entry["visib_fract"] = float(entry["px_count_visib"] / total) if total else 0.0
            if visible.any():
                v, u = np.nonzero(visible)
                entry["bbox_visib"] = bbox_2d(u, v)  # bop_toolkit's calc_2d_bbox
            else:
                entry["bbox_visib"] = [-1, -1, -1, -1]
    path.write_text(json.dumps(info, indent=1))
