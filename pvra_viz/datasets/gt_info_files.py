"""``pvra-viz gt-info``'s work: scene_gt_info.json, mask/ and mask_visib/ of every scene of a BOP
dataset split, from its scene_gt.json, scene_camera.json and depth images (the rendering is
:mod:`pvra_viz.datasets.gt_info`).

The files go into the scenes themselves, where BOP keeps them, beside files that are not ours: a
file of those names is replaced only when this command wrote it (listed unchanged in the scene's
``.pvra-viz-gt-info.json``) or with ``overwrite``; otherwise nothing at all is written and the
error names the files. Every file is written atomically. One unreadable image is that image's
error (listed, its entry left out); the other images are written.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pvra_viz import geometry, manifest
from pvra_viz.datasets import files
from pvra_viz.datasets.gt_info import DELTA_MM, ModelCaster, image_info
from pvra_viz.datasets.sample import DatasetError, SampleError

COMMAND = "gt-info"


@dataclass
class GtInfoResult:
    scenes: int = 0
    images: int = 0
    poses: int = 0
    failures: list[str] = field(default_factory=list)  # one line per image that could not be done


def model_casters(root: Path, kit=None) -> Callable[[int], ModelCaster]:
    """obj_id -> its ModelCaster: the kit's part of that obj_id (metres), else ``models/obj_<id>.ply``
    (BOP's mm). Loaded once each. KeyError-free: a missing model is a SampleError naming it."""
    from pvra_viz.datasets.bop import bop_obj_ids

    by_id = {}
    if kit is not None:
        by_id = {oid: name for name, oid in bop_obj_ids(kit).items()}
    cache: dict[int, ModelCaster] = {}

    def get(obj_id: int) -> ModelCaster:
        if obj_id in cache:
            return cache[obj_id]
        if obj_id in by_id:
            caster = ModelCaster.of_mesh(kit.parts[by_id[obj_id]].mesh)
        else:
            path = root / "models" / f"obj_{obj_id:06d}.ply"
            if not path.is_file():
                where = f"kit '{kit.name}' has no part with obj_id {obj_id} and " if kit is not None else ""
                raise SampleError(f"{where}{path}: no model file for obj_id {obj_id}")
            try:
                import trimesh

                mesh = trimesh.load(path, force="mesh", process=False)
            except Exception as e:  # a broken PLY: trimesh raises many kinds
                raise SampleError(f"{path}: cannot read the model: {type(e).__name__}: {e}") from None
            caster = ModelCaster(np.asarray(mesh.vertices, float) / 1000.0, np.asarray(mesh.faces))  # BOP models: mm
        cache[obj_id] = caster
        return caster

    return get


def _scene_images(scene: Path) -> tuple[dict, dict]:
    gt = files.read_json(scene / "scene_gt.json", "scene_gt.json")
    camera = files.read_json(scene / "scene_camera.json", "scene_camera.json")
    for name, doc in (("scene_gt.json", gt), ("scene_camera.json", camera)):
        if not isinstance(doc, dict):
            raise DatasetError(f"{scene / name}: expected an object keyed by image id, got {type(doc).__name__}")
    return gt, camera


def _outputs(gt: dict) -> list[str]:
    rels = ["scene_gt_info.json"]
    for im, poses in gt.items():
        n = len(poses) if isinstance(poses, list) and str(im).isdigit() else 0  # a bad key: that image's error
        rels += [f"{folder}/{int(im):06d}_{j:06d}.png" for j in range(n) for folder in ("mask", "mask_visib")]
    return rels


def write_gt_info(root: str | Path, split: str, kit=None, delta_mm: float = DELTA_MM, overwrite: bool = False,
                  progress: bool = False) -> GtInfoResult:
    """Write scene_gt_info.json and the masks of every scene of ``root/split``. DatasetError (nothing
    written) for a split without scenes, an unreadable scene file, or files this command did not write."""
    from tqdm import tqdm

    from pvra_viz.datasets.bop import _scene_dirs, save_bop_json

    root = Path(root)
    scenes = _scene_dirs(root / split)
    if not scenes:
        raise DatasetError(f"{root / split}: no <scene:06d>/ folder with scene_gt.json (expected a BOP split)")
    scenes = [s for s in scenes if (s / "scene_gt.json").is_file()]
    if not scenes:
        raise DatasetError(f"{root / split}: no scene has a scene_gt.json (poses to render); annotate or import "
                           "poses first")
    plans = []
    refused = []
    for scene in scenes:
        try:
            gt, camera = _scene_images(scene)
        except SampleError as e:
            raise DatasetError(str(e)) from None
        rels = _outputs(gt)
        if not overwrite:
            refused += [str(scene / rel) for rel in manifest.foreign_files(scene, COMMAND, rels)]
        plans.append((scene, gt, camera))
    if refused:
        shown = ", ".join(refused[:3]) + (f" and {len(refused) - 3} more" if len(refused) > 3 else "")
        raise DatasetError(f"{len(refused)} file(s) that pvra-viz gt-info did not write would be replaced: {shown}; "
                           "pass --overwrite to replace them. Nothing was changed.")
    casters = model_casters(root, kit)
    default_scale = None
    result = GtInfoResult(scenes=len(plans))
    total = sum(len(gt) for _, gt, _ in plans)
    bar = tqdm(total=total, desc="gt-info", unit="image", disable=not progress, leave=False)
    try:
        for scene, gt, camera in plans:
            info, written = {}, []
            for im_key in sorted(gt, key=lambda k: int(k) if str(k).isdigit() else -1):
                bar.update(1)
                where = f"{scene} image {im_key}"
                try:
                    if not str(im_key).isdigit():
                        raise SampleError(f"{scene / 'scene_gt.json'}: key {im_key!r}: expected an image id "
                                          "(a whole number, as BOP writes it)")
                    im = int(im_key)
                    poses = gt[im_key]
                    if not isinstance(poses, list):
                        raise SampleError(f"{scene / 'scene_gt.json'} image {im_key}: expected a list of poses")
                    cam = camera.get(im_key)
                    K = files.intrinsics(cam, "cam_K", f"{scene / 'scene_camera.json'} image {im_key}")
                    if isinstance(cam, dict) and "depth_scale" in cam:
                        scale = files.number(cam, "depth_scale", f"{scene / 'scene_camera.json'} image {im_key}")
                    else:
                        if default_scale is None:
                            default_scale = files.number(files.read_json(root / "camera.json", "camera file"),
                                                         "depth_scale", str(root / "camera.json"))
                        scale = default_scale
                    depth_path = scene / "depth" / f"{im:06d}.png"
                    raw = files.decode_image(depth_path, "depth image")
                    depth = files.depth_from_decoded(raw, depth_path, raw.shape[:2], scale)
                    T = [geometry.T_from_bop(*_pose(p, f"{scene / 'scene_gt.json'} image {im_key} entry {j}"))
                         for j, p in enumerate(poses)]
                    models = [casters(int(p["obj_id"])) for p in poses]
                    infos = image_info(models, T, K, depth, delta_mm)
                except (SampleError, ValueError, TypeError, KeyError) as e:
                    result.failures.append(str(e) if isinstance(e, SampleError) else f"{where}: {type(e).__name__}: {e}")
                    continue
                for j, pi in enumerate(infos):
                    for folder, mask in (("mask", pi.mask), ("mask_visib", pi.mask_visib)):
                        rel = f"{folder}/{im:06d}_{j:06d}.png"
                        files.write_png(scene / rel, mask.astype(np.uint8) * 255)
                        written.append(rel)
                info[str(im)] = [pi.entry for pi in infos]
                result.images += 1
                result.poses += len(infos)
            save_bop_json(scene / "scene_gt_info.json", info)
            manifest.record_files(scene, COMMAND, ["scene_gt_info.json", *written])
    finally:
        bar.close()
    return result


def _pose(p, where: str) -> tuple[list, list]:
    if not isinstance(p, dict) or "obj_id" not in p:
        raise SampleError(f"{where}: expected an object with fields 'obj_id', 'cam_R_m2c', 'cam_t_m2c'")
    R = files.rotation(p, "cam_R_m2c", where)
    t = files.floats(p, "cam_t_m2c", 3, where)
    return R.reshape(-1).tolist(), t.tolist()
