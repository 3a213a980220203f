"""The 6DAPose layout (the PVRA paper's Nema17 dataset), read and written exactly as the original
generator (KulunuOS/6DAPose, render_icp_data.py) has it::

    <root>/model_meshes/<part>.ply, stage_<s>.ply      metres
    <root>/model_pointcloud/<part>.ply                  surface samples of each part
    <root>/gt_assembly_poses.json                       {"<i>": {"obj_id", "obj_name", "R_wrt_bottom_casing", "t_wrt_bottom_casing" (mm)}}
    <root>/models_info.json                             BOP fields per "<i>", diameters in metres
    <root>/stage_<s>/rgb/<n>.png, depth/<n>.png         n = 0, 1, ... not zero-padded; depth uint16, mm * depth_scale
    <root>/stage_<s>/seg_maps/<n>_seg_map.npy           uint8, part index + 1, 0 = background
    <root>/stage_<s>/masks/<n>.png                      a grey picture of the seg map (overflowing values; not read)
    <root>/stage_<s>/scene_gt.json, scene_w_gt.json, scene_camera.json     JSON lines: line n = {"<n>": ...}

Frame traps (see the project's formats notes): ``dptopt_cam_*_w2c`` hold T_world_depthoptical and
``cam_*_w2c`` the camera *body* (base_link) pose in the world, despite their names; ``scene_gt.json``
poses are in the body frame. The optical-frame pose of a part is
``inv(T_world_depthoptical) @ T_world_part`` with T_world_part from ``scene_w_gt.json``.
Obj ids are strings indexing the kit's order (0 = the first part).

A generated dataset also carries ``kit.json`` (an assembly spec over model_meshes/), which keeps
what the original files cannot say (the base of each step, symmetries); a real one does not, and
the kit then comes from model_meshes/ + gt_assembly_poses.json.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import trimesh

from pvra_viz import geometry
from pvra_viz.datasets import files
from pvra_viz.datasets.sample import Dataset, DatasetError, Sample, SampleError, cloud_geometry, role_lut
from pvra_viz.io import check_name
from pvra_viz.kits.spec import Kit, KitError, kit_to_spec, load_6dapose_kit, load_spec

STAGE_RE = re.compile(r"^stage_(\d+)$")
_RGB_RE = re.compile(r"^(\d+)\.png$")
_ID_RE = re.compile(r"^stage_(\d+)/(\d+)$")
KIT_FILE = "kit.json"

EXPECTED = ("a 6DAPose dataset: stage_<s>/ folders (rgb/, depth/, seg_maps/, scene_camera.json, scene_w_gt.json) "
            "next to model_meshes/ and gt_assembly_poses.json")


def looks_like(path: Path) -> bool:
    if (path / "gt_assembly_poses.json").is_file() and (path / "model_meshes").is_dir():
        return True
    try:
        return any(STAGE_RE.match(p.name) and p.is_dir() for p in path.iterdir())
    except OSError:
        return False


def load_dataset_kit(root: Path) -> Kit:
    """The kit of a 6DAPose folder: its kit.json if it has one, else model_meshes/ + gt_assembly_poses.json."""
    try:
        if (root / KIT_FILE).is_file():
            return load_spec(root / KIT_FILE)
        if not (root / "gt_assembly_poses.json").is_file() or not (root / "model_meshes").is_dir():
            raise DatasetError(f"{root}: 6DAPose dataset without its kit: expected model_meshes/ and "
                               "gt_assembly_poses.json (or pass a kit)")
        return load_6dapose_kit(root)
    except KitError as e:
        raise DatasetError(f"{root}: cannot load the dataset's kit: {e}") from e


class _Stage:
    """Index of one stage_<s>/ folder: which samples exist and where their JSON lines are."""

    def __init__(self, path: Path):
        self.path = path
        self.camera = files.JsonLines(path / "scene_camera.json")
        self.world = files.JsonLines(path / "scene_w_gt.json")
        self.body = files.JsonLines(path / "scene_gt.json") if self.world.error else None
        names: set[int] = set()
        try:
            with os.scandir(path / "rgb") as it:
                for entry in it:
                    m = _RGB_RE.match(entry.name)
                    if m:
                        names.add(int(m.group(1)))
        except OSError:
            pass
        poses = self.world if self.body is None else self.body
        for jl in (self.camera, poses):
            names |= jl.names()
            names |= set(range(len(jl.lines)))  # line n holds sample n in the original layout
        self.names = sorted(names)
        self.position = {n: i for i, n in enumerate(self.names)}


class SixDAPoseDataset(Dataset):
    layout = "6dapose"
    LAYOUT_NAME = "6DAPose"
    ID_FORMAT = "stage_{step}/{name}"
    ID_RE = _ID_RE
    ID_EXAMPLE = "'stage_<s>/<n>', e.g. 'stage_1/0'"

    def __init__(self, root: str | Path, kit: Kit | None = None):
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: no such folder (expected {EXPECTED})")
        stages = {}
        for p in root.iterdir():
            m = STAGE_RE.match(p.name)
            if m and p.is_dir():
                stages[int(m.group(1))] = p
        if not stages:
            raise DatasetError(f"{root}: no stage_<s>/ folder: not {EXPECTED}")
        self.root = root
        self.kit = kit if kit is not None else load_dataset_kit(root)
        self.steps = sorted(s for s in stages if 1 <= s <= self.kit.n_steps)
        self.warnings = [f"{stages[s]}: ignored: kit '{self.kit.name}' has steps 1..{self.kit.n_steps}"
                         for s in sorted(set(stages) - set(self.steps))]
        if not self.steps:
            raise DatasetError(f"{root}: none of its stage folders ({', '.join(sorted(p.name for p in stages.values()))}) "
                               f"is a step of kit '{self.kit.name}' (steps 1..{self.kit.n_steps})")
        self._stages = self._groups = {s: _Stage(stages[s]) for s in self.steps}

    def _part_of(self, obj_id, where: str) -> str:
        try:
            i = int(obj_id)
        except (TypeError, ValueError):
            raise SampleError(f"{where}: field 'obj_id' must be an integer (as a string), got {obj_id!r}") from None
        if not 0 <= i < len(self.kit.order):
            raise SampleError(f"{where}: obj_id {obj_id!r} does not index the kit's order "
                              f"({len(self.kit.order)} parts: 0..{len(self.kit.order) - 1})")
        return self.kit.order[i]

    def _sample(self, step: int, index: int, cloud, measured=None):
        name = self.name(step, index)
        st = self._stages[step]
        try:
            return self._read(step, index, name, st, cloud, measured)
        except SampleError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OSError) as e:  # a file shaped in a way not foreseen
            raise SampleError(f"{st.path} sample {name}: {type(e).__name__}: {e}") from e

    def _read(self, step: int, index: int, name: int, st: _Stage, cloud, measured=None):
        rgb_path = st.path / "rgb" / f"{name}.png"
        # Decodes (and takes a colour corruption) while the rest is read.
        rgb_job = files.background(files.decode_rgb, rgb_path, getattr(measured, "colour", None))
        try:
            return self._read_rest(step, index, name, st, rgb_path, rgb_job, cloud, measured)
        finally:
            rgb_job.cancel()

    def _read_rest(self, step, index, name, st, rgb_path, rgb_job, cloud, measured=None):
        depth_path = st.path / "depth" / f"{name}.png"
        depth_raw = files.decode_image(depth_path, "depth image")
        cam = st.camera.get(name)
        where = f"{st.camera.path} sample {name}"
        K = files.intrinsics(cam, "dpt_cam_K", where)
        depth_scale = files.number(cam, "depth_scale", where)
        T_world_cam = files.pose_mm(cam, "dptopt_cam_R_w2c", "dptopt_cam_t_w2c", where)
        T_cam_world = geometry.invert_T(T_world_cam)
        extras = {}
        if "cam_R_w2c" in cam or st.body is not None:
            extras["T_world_body"] = files.pose_mm(cam, "cam_R_w2c", "cam_t_w2c", where)

        if st.body is None:
            poses_file, entries = st.world.path, st.world.get(name)
            to_cam = T_cam_world
        else:  # no scene_w_gt.json: body-frame poses composed with the body pose
            poses_file, entries = st.body.path, st.body.get(name)
            to_cam = T_cam_world @ extras["T_world_body"]
        if not isinstance(entries, list):
            raise SampleError(f"{poses_file} sample {name}: expected a list of object poses, got {type(entries).__name__}")
        T_cam_part: dict[str, np.ndarray] = {}
        for j, entry in enumerate(entries):
            ew = f"{poses_file} sample {name} entry {j}"
            if not isinstance(entry, dict) or "obj_id" not in entry:
                raise SampleError(f"{ew}: expected an object with fields 'obj_id', 'cam_R_m2c', 'cam_t_m2c'")
            part = self._part_of(entry["obj_id"], ew)
            ew = f"{ew} (obj_id {entry['obj_id']!r}, {part})"
            if part in T_cam_part:
                raise SampleError(f"{ew}: part listed twice")
            T_cam_part[part] = to_cam @ files.pose_mm(entry, "cam_R_m2c", "cam_t_m2c", ew)

        seg_path = st.path / "seg_maps" / f"{name}_seg_map.npy"
        labels = files.read_label_npy(seg_path, None, len(self.kit.order))
        rgb = None
        if depth_raw.ndim != 2 or depth_raw.shape != labels.shape:  # the RGB image says which one is wrong
            rgb = rgb_job.result()
            depth = files.depth_from_decoded(depth_raw, depth_path, rgb.shape[:2], depth_scale, like=rgb_path)
            labels = files.read_label_npy(seg_path, rgb.shape[:2], len(self.kit.order))
        depth = files.depth_from_decoded(depth_raw, depth_path, labels.shape, depth_scale)
        if measured is not None:  # a corruption of what the sensor measured, applied before back-projection
            depth, K, labels = measured(depth, K, labels)
        # Depth and labels agree: back-project while the RGB image is still being decoded.
        geom = None if cloud is None else cloud_geometry(depth, K, labels, role_lut(self.kit, step), *cloud)
        if rgb is None:
            rgb = rgb_job.result()
        if rgb.shape[:2] != depth.shape:
            raise SampleError(f"{rgb_path}: RGB image is {rgb.shape[1]}x{rgb.shape[0]}, but its depth image and label "
                              f"map are {depth.shape[1]}x{depth.shape[0]}")
        sample = Sample(id=f"stage_{step}/{name}", step=step, index=index, kit=self.kit, rgb=rgb, depth_m=depth, K=K,
                        T_cam_part=T_cam_part, labels=labels, source=f"{st.path} sample {name}",
                        T_world_cam=T_world_cam, extras=extras)
        return sample, (None if geom is None else geom.finish(rgb))


# ---------------------------------------------------------------------------------------------
# Writing


def _mask_picture(labels: np.ndarray, n_parts: int) -> np.ndarray:
    """The original's masks/<n>.png: per part 1.05 * ceil(255 (i + 1) / n), wrapped to uint8."""
    lut = np.zeros(256, np.uint8)
    for i in range(n_parts):
        lut[i + 1] = int(1.05 * np.ceil(255 * (i + 1) / n_parts)) % 256
    return lut[labels]


def bop_model_info(mesh: trimesh.Trimesh, diameter: float, scale: float, part) -> dict:
    """BOP models_info fields of a mesh (lengths multiplied by ``scale``; symmetries in mm)."""
    lo, hi = mesh.bounds * scale
    info = {"diameter": float(diameter * scale),
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
    if part.symmetries_continuous:
        info["symmetries_continuous"] = [{"axis": [float(a) for a in s.axis], "offset": [float(o) * 1000.0 for o in s.offset_m]}
                                         for s in part.symmetries_continuous]
    if part.symmetries_discrete:
        out = []
        for S in part.symmetries_discrete:
            S = np.array(S, float)
            S[:3, 3] *= 1000.0
            out.append([float(x) for x in S.reshape(-1)])
        info["symmetries_discrete"] = out
    return info


def _line(key: int, value) -> str:
    return json.dumps({str(key): value}) + "\n"


def _rt(T: np.ndarray) -> tuple[list[float], list[float]]:
    return geometry.T_to_bop(T)


class SixDAPoseWriter:
    """Writes a dataset in the 6DAPose layout: kit files at once, images per view, JSON lines at close."""

    layout = "6dapose"

    def __init__(self, root: str | Path, kit: Kit, depth_scale: float = 1.0, pointcloud_points: int = 30000, seed: int = 0):
        self.root = Path(root)
        self.kit = kit
        self.depth_scale = float(depth_scale)
        self._lines: dict[int, dict[str, list[str]]] = {}
        for name in kit.parts:
            check_name(name, "part name")
        self._write_kit(pointcloud_points, seed)

    def _write_kit(self, n_points: int, seed: int) -> None:
        kit, root = self.kit, self.root
        meshes = root / "model_meshes"
        for p in kit.parts.values():
            files.write_bytes(meshes / f"{p.name}.ply", p.mesh.export(file_type="ply"))
        for s in range(1, kit.n_steps + 1):
            union = trimesh.util.concatenate([kit.parts[n].mesh.copy().apply_transform(kit.parts[n].T_root_part)
                                              for n in kit.order[:s]])
            files.write_bytes(meshes / f"stage_{s}.ply", union.export(file_type="ply"))
        if n_points > 0:
            for i, name in enumerate(kit.order):
                pts, _ = trimesh.sample.sample_surface(kit.parts[name].mesh, n_points, seed=seed + i)
                cloud = trimesh.PointCloud(np.asarray(pts, np.float32))
                files.write_bytes(root / "model_pointcloud" / f"{name}.ply", cloud.export(file_type="ply"))
        poses, info = {}, {}
        for i, name in enumerate(kit.order):
            part = kit.parts[name]
            R, t = _rt(part.T_root_part)
            poses[str(i)] = {"obj_id": str(i), "obj_name": f"{name}.ply", "R_wrt_bottom_casing": R, "t_wrt_bottom_casing": t}
            info[str(i)] = bop_model_info(part.mesh, part.diameter_m, 1.0, part)
        files.write_json(root / "gt_assembly_poses.json", poses)
        files.write_json(root / "models_info.json", info)
        spec = kit_to_spec(kit, {p: f"model_meshes/{p}.ply" for p in kit.parts})
        files.write_json(root / KIT_FILE, spec)

    def stage_dir(self, step: int) -> Path:
        return self.root / f"stage_{step}"

    def add_poses(self, step: int, K: np.ndarray, K_rgb: np.ndarray | None, T_world_body: np.ndarray,
                  T_world_cam: np.ndarray, T_world_part: dict[str, np.ndarray]) -> int:
        """Append one sample's JSON lines; returns its number n."""
        lines = self._lines.setdefault(step, {"scene_gt.json": [], "scene_w_gt.json": [], "scene_camera.json": []})
        n = len(lines["scene_camera.json"])
        T_body_world = geometry.invert_T(T_world_body)
        body, world = [], []
        for i, name in enumerate(self.kit.order):
            if name not in T_world_part:
                continue
            Rb, tb = _rt(T_body_world @ T_world_part[name])
            Rw, tw = _rt(T_world_part[name])
            body.append({"obj_id": str(i), "cam_R_m2c": Rb, "cam_t_m2c": tb})
            world.append({"obj_id": str(i), "cam_R_m2c": Rw, "cam_t_m2c": tw})
        Ro, to = _rt(T_world_cam)
        Rc, tc = _rt(T_world_body)
        camera = {"dpt_cam_K": [float(x) for x in np.asarray(K, float).reshape(-1)],
                  "cam_K": [float(x) for x in np.asarray(K if K_rgb is None else K_rgb, float).reshape(-1)],
                  "depth_scale": self.depth_scale,
                  "dptopt_cam_R_w2c": Ro, "dptopt_cam_t_w2c": to,
                  "cam_R_w2c": Rc, "cam_t_w2c": tc}
        lines["scene_gt.json"].append(_line(n, body))
        lines["scene_w_gt.json"].append(_line(n, world))
        lines["scene_camera.json"].append(_line(n, camera))
        return n

    def add(self, step: int, view) -> int:
        n = self.add_poses(step, view.K, None, view.T_world_body, view.T_world_cam, view.T_world_part)
        d = self.stage_dir(step)
        files.write_rgb_png(d / "rgb" / f"{n}.png", view.rgb)
        files.write_png(d / "depth" / f"{n}.png", files.depth_to_png(view.depth_m, self.depth_scale))
        files.write_npy(d / "seg_maps" / f"{n}_seg_map.npy", view.labels.astype(np.uint8))
        files.write_png(d / "masks" / f"{n}.png", _mask_picture(view.labels, len(self.kit.order)))
        return n

    def close(self) -> None:
        for step, per_file in self._lines.items():
            for fname, lines in per_file.items():
                files.write_bytes(self.stage_dir(step) / fname, "".join(lines).encode())
