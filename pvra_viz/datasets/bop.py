"""The BOP layout, one BOP scene per assembly step (scene id = step)::

    <root>/models/obj_000001.ply ...  models_info.json      mm
    <root>/camera.json                                      fx, fy, cx, cy, width, height, depth_scale
    <root>/<split>/<scene:06d>/rgb/<im:06d>.png, depth/<im:06d>.png     depth_mm = value * depth_scale
    <root>/<split>/<scene:06d>/mask/<im>_<gt>.png, mask_visib/<im>_<gt>.png   0/255
    <root>/<split>/<scene:06d>/scene_gt.json       {"<im>": [{"cam_R_m2c", "cam_t_m2c" (mm, optical frame), "obj_id"}]}
    <root>/<split>/<scene:06d>/scene_camera.json   {"<im>": {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}}
    <root>/<split>/<scene:06d>/scene_gt_info.json  {"<im>": [{"bbox_obj", "bbox_visib", "px_count_*", "visib_fract"}]}

The kit is an assembly spec whose parts carry BOP obj ids (``--kit spec.json``); a generated dataset
also carries one as ``kit.json`` (meshes in models/, mm). Labels come from mask_visib/.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from pvra_viz import geometry
from pvra_viz.datasets import files
from pvra_viz.datasets.sample import Dataset, DatasetError, Sample, SampleError, cloud_geometry, role_lut
from pvra_viz.datasets.sixdapose import bop_model_info
from pvra_viz.kits.spec import Kit, KitError, kit_to_spec, load_spec

SCENE_RE = re.compile(r"^\d{6}$")
_IMG_RE = re.compile(r"^(\d+)\.(png|jpg|jpeg)$")
_ID_RE = re.compile(r"^(\d+)/(\d+)$")
KIT_FILE = "kit.json"
PREFERRED_SPLITS = ("train", "train_pbr", "test", "val")

EXPECTED = ("a BOP dataset: <split>/<scene:06d>/ folders (rgb/, depth/, mask_visib/, scene_gt.json, scene_camera.json), "
            "one scene per assembly step, and models/")


def _scene_dirs(split_dir: Path) -> list[Path]:
    try:
        return sorted(p for p in split_dir.iterdir() if SCENE_RE.match(p.name) and p.is_dir()
                      and ((p / "scene_gt.json").is_file() or (p / "scene_camera.json").is_file()))
    except OSError:
        return []


def find_splits(root: Path) -> list[str]:
    try:
        return sorted(p.name for p in root.iterdir() if p.is_dir() and _scene_dirs(p))
    except OSError:
        return []


def looks_like(path: Path) -> bool:
    return bool(find_splits(path)) or (path / "models" / "models_info.json").is_file()


def bop_obj_ids(kit: Kit) -> dict[str, int]:
    """The BOP obj id of each part in the kit's order: its ``obj_id``, else 1 + its index in the order."""
    ids = {}
    for i, name in enumerate(kit.order):
        oid = kit.parts[name].obj_id
        ids[name] = int(oid) if oid is not None else i + 1
    if len(set(ids.values())) != len(ids):
        raise KitError(f"kit '{kit.name}': parts without obj_id collide with others once numbered by order: {ids}")
    return ids


class _Scene:
    def __init__(self, path: Path):
        self.path = path
        self.gt = files.JsonKeyIndex(path / "scene_gt.json")
        self.camera = files.JsonKeyIndex(path / "scene_camera.json")
        names = self.gt.key_set | self.camera.key_set
        self.rgb_ext: dict[int, str] = {}
        try:
            with os.scandir(path / "rgb") as it:
                for entry in it:
                    m = _IMG_RE.match(entry.name)
                    if m:
                        self.rgb_ext.setdefault(int(m.group(1)), entry.name)
        except OSError:
            pass
        names |= set(self.rgb_ext)
        self.names = sorted(names)
        self.position = {n: i for i, n in enumerate(self.names)}


class BopDataset(Dataset):
    layout = "bop"
    LAYOUT_NAME = "BOP"
    ID_FORMAT = "{step:06d}/{name:06d}"
    ID_RE = _ID_RE
    ID_EXAMPLE = "'<scene:06d>/<im:06d>', e.g. '000001/000000'"

    def __init__(self, root: str | Path, kit: Kit | None = None, split: str | None = None):
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: no such folder (expected {EXPECTED})")
        self.root = root
        self.splits = find_splits(root)
        if split is None:
            if not self.splits:
                raise DatasetError(f"{root}: no <split>/<scene:06d>/scene_gt.json found: not {EXPECTED}")
            split = next((s for s in PREFERRED_SPLITS if s in self.splits), self.splits[0])
        elif split not in self.splits:
            have = ", ".join(self.splits) or "none"
            raise DatasetError(f"{root}: no split '{split}' with BOP scenes (splits found: {have})")
        self.split = split
        if kit is None:
            if not (root / KIT_FILE).is_file():
                raise DatasetError(f"{root}: a BOP dataset needs its assembly spec: pass --kit spec.json "
                                   f"(parts matched by obj_id), or put it at {root / KIT_FILE}")
            try:
                kit = load_spec(root / KIT_FILE)
            except KitError as e:
                raise DatasetError(f"{root}: cannot load the dataset's kit: {e}") from e
        self.kit = kit
        try:
            self.obj_ids = bop_obj_ids(kit)
        except KitError as e:
            raise DatasetError(str(e)) from e
        self._part_of_id = {oid: name for name, oid in self.obj_ids.items()}
        scenes = {int(p.name): p for p in _scene_dirs(root / split)}
        self.steps = sorted(s for s in scenes if 1 <= s <= kit.n_steps)
        self.warnings = [f"{scenes[s]}: ignored: scene ids are assembly steps, kit '{kit.name}' has 1..{kit.n_steps}"
                         for s in sorted(set(scenes) - set(self.steps))]
        if not self.steps:
            raise DatasetError(f"{root / split}: no scene is an assembly step of kit '{kit.name}' "
                               f"(scene ids {sorted(scenes)}, steps 1..{kit.n_steps})")
        self._scenes = self._groups = {s: _Scene(scenes[s]) for s in self.steps}
        self._camera_json = None

    @property
    def location(self) -> Path:
        return self.root / self.split

    def _default_depth_scale(self, where: str) -> float:
        if self._camera_json is None:
            path = self.root / "camera.json"
            self._camera_json = files.read_json(path, "camera file") if path.is_file() else {}
        if "depth_scale" not in self._camera_json:
            raise SampleError(f"{where}: missing field 'depth_scale' (and {self.root / 'camera.json'} has none)")
        return files.number(self._camera_json, "depth_scale", str(self.root / "camera.json"))

    def _sample(self, step: int, index: int, cloud, measured=None):
        name = self.name(step, index)
        sc = self._scenes[step]
        rgb_path = sc.path / "rgb" / sc.rgb_ext.get(name, f"{name:06d}.png")
        # Decodes (and takes a colour corruption) while the rest is read.
        rgb_job = files.background(files.decode_rgb, rgb_path, getattr(measured, "colour", None))
        try:
            return self._read(step, index, name, sc, cloud, rgb_path, rgb_job, measured)
        except SampleError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OSError) as e:
            raise SampleError(f"{sc.path} image {name}: {type(e).__name__}: {e}") from e
        finally:
            rgb_job.cancel()

    def _read(self, step: int, index: int, name: int, sc: _Scene, cloud, rgb_path: Path, rgb_job, measured=None):
        cam = sc.camera.get(name)
        where = f"{sc.camera.path} image {name}"
        K = files.intrinsics(cam, "cam_K", where)
        depth_scale = files.number(cam, "depth_scale", where) if isinstance(cam, dict) and "depth_scale" in cam \
            else self._default_depth_scale(where)
        T_world_cam = None
        if isinstance(cam, dict) and "cam_R_w2c" in cam:
            T_world_cam = geometry.invert_T(files.pose_mm(cam, "cam_R_w2c", "cam_t_w2c", where))
        if sc.gt.error is None and name not in sc.gt.key_set:
            raise SampleError(f"{sc.gt.path}: has no entry for image '{name}' (no poses yet: the image is not "
                              "annotated)")
        gts = sc.gt.get(name)
        if not isinstance(gts, list):
            raise SampleError(f"{sc.gt.path} image {name}: expected a list of object poses, got {type(gts).__name__}")

        rgb = None

        def rgb_now() -> np.ndarray:
            nonlocal rgb
            if rgb is None:
                rgb = rgb_job.result()
            return rgb

        depth_path = sc.path / "depth" / f"{name:06d}.png"
        depth_raw = files.decode_image(depth_path, "depth image")
        if depth_raw.ndim != 2:
            files.depth_from_decoded(depth_raw, depth_path, rgb_now().shape[:2], depth_scale, like=rgb_path)
        shape = depth_raw.shape
        depth = files.depth_from_decoded(depth_raw, depth_path, shape, depth_scale)
        labels = np.zeros(shape, np.uint8)
        T_cam_part: dict[str, np.ndarray] = {}
        for j, g in enumerate(gts):
            ew = f"{sc.gt.path} image {name} entry {j}"
            if not isinstance(g, dict) or "obj_id" not in g:
                raise SampleError(f"{ew}: expected an object with fields 'obj_id', 'cam_R_m2c', 'cam_t_m2c'")
            try:
                oid = int(g["obj_id"])
            except (TypeError, ValueError):
                raise SampleError(f"{ew}: field 'obj_id' must be an integer, got {g['obj_id']!r}") from None
            part = self._part_of_id.get(oid)
            if part is None:
                continue  # an object that is not in the kit is background
            ew = f"{ew} (obj_id {oid}, {part})"
            if part in T_cam_part:
                raise SampleError(f"{ew}: part listed twice")
            T_cam_part[part] = files.pose_mm(g, "cam_R_m2c", "cam_t_m2c", ew)
            mask_path = sc.path / "mask_visib" / f"{name:06d}_{j:06d}.png"
            try:
                mask = files.read_mask(mask_path, shape)
            except SampleError:
                # Is the depth the odd one out? The RGB image decides.
                files.depth_from_decoded(depth_raw, depth_path, rgb_now().shape[:2], depth_scale, like=rgb_path)
                raise
            labels[mask] = self.kit.order.index(part) + 1
        if measured is not None:  # a corruption of what the sensor measured, applied before back-projection
            depth, K, labels = measured(depth, K, labels)
        geom = None if cloud is None else cloud_geometry(depth, K, labels, role_lut(self.kit, step), *cloud)
        if rgb_now().shape[:2] != shape:
            files.depth_from_decoded(depth_raw, depth_path, rgb.shape[:2], depth_scale, like=rgb_path)
        sample = Sample(id=f"{step:06d}/{name:06d}", step=step, index=index, kit=self.kit, rgb=rgb, depth_m=depth, K=K,
                        T_cam_part=T_cam_part, labels=labels, source=f"{sc.path} image {name}", T_world_cam=T_world_cam)
        return sample, (None if geom is None else geom.finish(rgb))


# ---------------------------------------------------------------------------------------------
# Writing


def save_bop_json(path: Path, content: dict) -> None:
    """bop_toolkit's save_json format: one top-level key per line, keys in numeric order."""
    items = sorted(content.items(), key=lambda kv: int(kv[0]))
    body = ",\n".join(f'  "{k}": {json.dumps(v, sort_keys=True)}' for k, v in items)
    files.write_bytes(path, ("{\n" + body + ("\n" if items else "") + "}").encode())


def _bbox(mask: np.ndarray) -> list[int]:
    """bop_toolkit's calc_2d_bbox of a mask's pixels: (x, y, w = x_max - x_min, h), [-1] * 4 if empty."""
    from pvra_viz.datasets.gt_info import bbox_2d

    ys, xs = np.nonzero(mask)
    return bbox_2d(xs, ys)


class BopWriter:
    """Writes a dataset in the BOP layout (scene id = step)."""

    layout = "bop"

    def __init__(self, root: str | Path, kit: Kit, depth_scale: float = 0.1, split: str = "train"):
        self.root = Path(root)
        self.kit = kit
        self.depth_scale = float(depth_scale)
        self.split = split
        self.obj_ids = bop_obj_ids(kit)
        self._json: dict[int, dict[str, dict]] = {}
        self._camera_written = False
        self._write_kit()

    def _write_kit(self) -> None:
        kit, models = self.kit, self.root / "models"
        info, mesh_names = {}, {}
        for name, oid in self.obj_ids.items():
            part = kit.parts[name]
            mesh_mm = part.mesh.copy()
            mesh_mm.apply_scale(1000.0)
            fname = f"obj_{oid:06d}.ply"
            files.write_bytes(models / fname, mesh_mm.export(file_type="ply"))
            info[str(oid)] = bop_model_info(part.mesh, part.diameter_m, 1000.0, part)
            mesh_names[name] = f"models/{fname}"
        save_bop_json(models / "models_info.json", info)
        spec = kit_to_spec(kit, mesh_names)
        spec["units"] = "mm"
        spec["parts"] = [p for p in spec["parts"] if p["name"] in mesh_names]
        for p in spec["parts"]:
            p["obj_id"] = self.obj_ids[p["name"]]
        files.write_json(self.root / KIT_FILE, spec)

    def scene_dir(self, step: int) -> Path:
        return self.root / self.split / f"{step:06d}"

    def add_poses(self, step: int, K: np.ndarray, T_world_cam: np.ndarray, T_world_part: dict[str, np.ndarray],
                  gt_info: list[dict] | None = None) -> int:
        js = self._json.setdefault(step, {"scene_gt.json": {}, "scene_camera.json": {}, "scene_gt_info.json": {}})
        im = len(js["scene_camera.json"])
        T_cam_world = geometry.invert_T(T_world_cam)
        gts = []
        for name in self.kit.order:
            if name in T_world_part:
                R, t = geometry.T_to_bop(T_cam_world @ T_world_part[name])
                gts.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": self.obj_ids[name]})
        Rw, tw = geometry.T_to_bop(T_cam_world)
        js["scene_gt.json"][str(im)] = gts
        js["scene_camera.json"][str(im)] = {"cam_K": [float(x) for x in np.asarray(K, float).reshape(-1)],
                                           "cam_R_w2c": Rw, "cam_t_w2c": tw, "depth_scale": self.depth_scale}
        if gt_info is not None:
            js["scene_gt_info.json"][str(im)] = gt_info
        return im

    def add(self, step: int, view) -> int:
        d = self.scene_dir(step)
        depth_png = files.depth_to_png(view.depth_m, self.depth_scale)
        valid = depth_png > 0
        masks, info = [], []
        for name in self.kit.order:
            if name not in view.T_world_part:
                continue
            visib = view.labels == self.kit.order.index(name) + 1
            full = view.amodal_mask(name) | visib
            n_all = int(full.sum())
            n_vis = int(visib.sum())
            masks.append((full, visib))
            info.append({"bbox_obj": _bbox(full), "bbox_visib": _bbox(visib), "px_count_all": n_all,
                         "px_count_valid": int((full & valid).sum()), "px_count_visib": n_vis,
                         "visib_fract": float(n_vis / n_all) if n_all else 0.0})
        im = self.add_poses(step, view.K, view.T_world_cam, view.T_world_part, info)
        files.write_rgb_png(d / "rgb" / f"{im:06d}.png", view.rgb)
        files.write_png(d / "depth" / f"{im:06d}.png", depth_png)
        for j, (full, visib) in enumerate(masks):
            files.write_png(d / "mask" / f"{im:06d}_{j:06d}.png", full.astype(np.uint8) * 255)
            files.write_png(d / "mask_visib" / f"{im:06d}_{j:06d}.png", visib.astype(np.uint8) * 255)
        if not self._camera_written:
            K = np.asarray(view.K, float)
            H, W = view.depth_m.shape
            files.write_json(self.root / "camera.json", {"cx": float(K[0, 2]), "cy": float(K[1, 2]),
                                                         "depth_scale": self.depth_scale, "fx": float(K[0, 0]),
                                                         "fy": float(K[1, 1]), "height": int(H), "width": int(W)})
            self._camera_written = True
        return im

    def close(self) -> None:
        for step, per_file in self._json.items():
            for fname, content in per_file.items():
                if content or fname != "scene_gt_info.json":
                    save_bop_json(self.scene_dir(step) / fname, content)
