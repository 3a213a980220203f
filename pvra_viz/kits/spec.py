"""Kits: the CAD models of one progressive assembly plus its assembly spec.

A spec is a JSON file (mesh paths relative to it)::

    {"name": "nema17_reducer", "units": "m",
     "parts": [{"name": "Nema17", "mesh": "Nema17.ply", "obj_id": 1,
                "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                "symmetries_discrete": []}, ...],
     "order": ["Nema17", "sun_gear", "housing", "carrier", "cover"],
     "assembled": {"sun_gear": {"R": [9 floats row-major], "t": [3 floats, mm]}, ...},
     "base": {"sun_gear": "Nema17", ...}}

``units`` is the unit of the mesh files; everything inside a :class:`Kit` is in metres
except where a name says ``_mm``. Symmetry fields follow BOP (offsets and discrete
translations in mm). Step t (1 .. len(order)-1) assembles ``order[t]`` (the target)
onto ``base[order[t]]`` (default: the previous part in order).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh

from pvra_viz import geometry
from pvra_viz.kits.symmetry import symmetry_axis  # the one derivation of a part's axis

UNITS_TO_M = {"m": 1.0, "mm": 1e-3}


class KitError(ValueError):
    """A kit that cannot be loaded; the message names the file and the field."""


@dataclass(frozen=True)
class ContinuousSymmetry:
    """Rotation symmetry about ``axis`` through ``offset_m`` (part frame)."""

    axis: np.ndarray
    offset_m: np.ndarray


@dataclass(eq=False)
class Part:
    """One CAD model of a kit. Mesh in metres, in the part's own frame."""

    name: str
    mesh: trimesh.Trimesh
    T_root_part: np.ndarray = field(default_factory=lambda: np.eye(4))  # assembled pose in order[0]'s frame
    obj_id: int | None = None
    mesh_path: Path | None = None
    symmetries_continuous: list[ContinuousSymmetry] = field(default_factory=list)
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)  # 4x4, metres
    insertion_axis_declared: np.ndarray | None = None  # the spec's 'insertion_axis' (unit, part frame), if any

    @cached_property
    def insertion_axis(self) -> np.ndarray:
        """Unit direction (part frame) along which the part is inserted onto its base: the spec's
        ``insertion_axis``; else the axis of its symmetry as
        :func:`pvra_viz.kits.symmetry.symmetry_axis` derives it (the continuous one's, else the
        smallest discrete rotation's), else the part's z. Errors are split along it (metrics.decompose)."""
        if self.insertion_axis_declared is not None:
            return np.asarray(self.insertion_axis_declared, dtype=float)
        sym = symmetry_axis(self)
        if sym is not None:
            axis, _, order = sym
            if order == 0:  # continuous: the declared direction, sign included
                return axis
            # A discrete rotation's axis has no sign of its own: the largest component positive.
            return axis if axis[int(np.argmax(np.abs(axis)))] > 0 else -axis
        return np.array([0.0, 0.0, 1.0])

    @cached_property
    def diameter_m(self) -> float:
        """Exact maximum distance between two vertices (the farthest pair lies on the hull)."""
        from scipy.spatial import ConvexHull
        from scipy.spatial.distance import pdist

        v = np.asarray(self.mesh.vertices)
        try:
            v = v[ConvexHull(v).vertices]
        except Exception:  # flat or degenerate: fall back to all vertices
            pass
        return float(pdist(v).max()) if len(v) > 1 else 0.0

    @property
    def diameter_mm(self) -> float:
        return self.diameter_m * 1000.0

    @cached_property
    def bbox_min(self) -> np.ndarray:
        return np.asarray(self.mesh.bounds[0], dtype=float)

    @cached_property
    def bbox_max(self) -> np.ndarray:
        return np.asarray(self.mesh.bounds[1], dtype=float)

    @cached_property
    def bbox_corners(self) -> np.ndarray:
        """(8, 3) bounding-box corners in the part frame, PVN3D order."""
        return geometry.box_corners(self.bbox_min, self.bbox_max)

    @cached_property
    def mesh_sha256(self) -> str:
        """sha256 of the geometry (float32 vertices, faces), not of the file's bytes: the same
        mesh written again (a dataset's model_meshes/, another PLY encoding) keeps its identity."""
        return geometry_sha256(self.mesh)

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_continuous or self.symmetries_discrete)

    def symmetry_transforms(self, max_step_rad: float = 0.01) -> np.ndarray:
        """(S, 4, 4) symmetry transforms in metres, identity first (bop_toolkit's rule).

        Continuous symmetries are discretised into ceil(pi / max_step_rad) steps and
        combined with every discrete one, as bop_toolkit's get_symmetry_transformations.
        """
        discrete = [np.eye(4)] + [np.asarray(S, float) for S in self.symmetries_discrete]
        continuous = [np.eye(4)]
        for sym in self.symmetries_continuous:
            n = int(math.ceil(math.pi / max_step_rad))
            continuous = [geometry.rotation_about_axis(sym.axis, 2 * math.pi * i / n, sym.offset_m) for i in range(n)]
            break  # BOP supports one continuous axis; more would be all rotations
        return np.stack([C @ D for D in discrete for C in continuous])


@dataclass(frozen=True)
class Step:
    """Assembly step t: ``target`` goes onto ``base``; ``assembled`` stand already."""

    index: int
    target: str
    base: str
    assembled: tuple[str, ...]
    pending: tuple[str, ...]  # parts still to come after the target


@dataclass(eq=False)
class Kit:
    name: str
    parts: dict[str, Part]
    order: list[str]
    base: dict[str, str]
    source: Path | None = None

    @property
    def steps(self) -> list[Step]:
        return [self.step(t) for t in range(1, len(self.order))]

    @property
    def n_steps(self) -> int:
        return len(self.order) - 1

    def step(self, t: int) -> Step:
        if not 1 <= t < len(self.order):
            raise KitError(f"kit '{self.name}': step {t} does not exist (steps are 1..{len(self.order) - 1})")
        target = self.order[t]
        return Step(t, target, self.base[target], tuple(self.order[:t]), tuple(self.order[t + 1 :]))

    def T_base_target(self, target: str) -> np.ndarray:
        """The target's assembled pose in the frame of its base part."""
        base = self.parts[self.base[target]]
        return geometry.invert_T(base.T_root_part) @ self.parts[target].T_root_part

    def part_by_obj_id(self, obj_id: int) -> Part:
        for part in self.parts.values():
            if part.obj_id == obj_id:
                return part
        raise KitError(f"kit '{self.name}': no part has obj_id {obj_id}")


def geometry_sha256(mesh: trimesh.Trimesh) -> str:
    """The mesh's identity for keypoint files and checkpoints. Vertices are hashed as float32:
    PLY files store float32, so a mesh and its copy written into a dataset (model_meshes/)
    hash the same, while any real edit (far above 1e-8 m) changes the hash."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Loading


def load_kit_path(path: str | Path) -> Kit:
    """Load a kit from disk: a spec JSON file, a folder holding kit.json / spec.json, or a 6DAPose
    dataset folder. The built-in kit's name is known one level up, in :mod:`pvra_viz.kits.catalog`
    (the demo kit is built from this module's types, so this module cannot import it)."""
    path = Path(path)
    if path.is_file():
        return load_spec(path)
    if path.is_dir():
        if (path / "gt_assembly_poses.json").is_file() and (path / "model_meshes").is_dir():
            return load_6dapose_kit(path)
        for name in ("kit.json", "spec.json"):
            if (path / name).is_file():
                return load_spec(path / name)
        raise KitError(
            f"{path}: not a kit folder: expected a spec file (kit.json) or a 6DAPose dataset "
            "(model_meshes/ and gt_assembly_poses.json)"
        )
    raise KitError(f"{path}: no such file or folder (expected 'demo', a spec .json or a 6DAPose dataset folder)")


def load_mesh(path: Path, scale_to_m: float, where: str) -> trimesh.Trimesh:
    """Read a mesh file, check it is usable, and scale it to metres."""
    if not path.is_file():
        raise KitError(f"{where}: mesh file not found: {path}")
    try:
        # process=False first: trimesh's processing would silently drop NaN vertices.
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds for a broken file
        raise KitError(f"{where}: cannot read mesh {path}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise KitError(f"{where}: mesh {path} is empty (no vertices or faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise KitError(f"{where}: mesh {path} has NaN or infinite vertex coordinates")
    mesh.process()  # merge duplicate vertices (the real meshes are watertight only after that)
    if scale_to_m != 1.0:
        mesh.apply_scale(scale_to_m)
    return mesh


def _field(d: dict, key: str, where: str, kind: type | tuple[type, ...]):
    if key not in d:
        raise KitError(f"{where}: missing field '{key}'")
    value = d[key]
    if not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise KitError(f"{where}: field '{key}' must be {names}, got {type(value).__name__}")
    return value


def _floats(value, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise KitError(f"{where}: expected {n} finite numbers, got {value!r}")
    return arr


def _rotation(value, where: str) -> np.ndarray:
    R = _floats(value, 9, where).reshape(3, 3)
    err = geometry.rotation_error(R)
    if err > 1e-4:
        detail = "determinant is not +1" if math.isinf(err) else f"max |R^T R - I| = {err:.3g}"
        raise KitError(f"{where}: not a rotation matrix (orthonormal, det +1): {detail}")
    return R


def _symmetries(entry: dict, where: str) -> tuple[list[ContinuousSymmetry], list[np.ndarray]]:
    """BOP's symmetry fields of a part (offsets and translations in mm), checked: KitError naming
    the field for a missing axis, a zero one, or a discrete one that is not a rigid motion (a
    scaling would enter MSSD silently)."""
    cont, disc = [], []
    for key in ("symmetries_continuous", "symmetries_discrete"):
        if not isinstance(entry.get(key, []), list):
            raise KitError(f"{where} field '{key}': expected a list, got {type(entry[key]).__name__}")
    for j, s in enumerate(entry.get("symmetries_continuous", [])):
        sw = f"{where} field 'symmetries_continuous[{j}]'"
        if not isinstance(s, dict):
            raise KitError(f"{sw}: expected an object with 'axis' and 'offset'")
        axis = _floats(s.get("axis"), 3, f"{sw}.axis")
        if np.linalg.norm(axis) < 1e-9:
            raise KitError(f"{sw}.axis: must not be zero")
        cont.append(ContinuousSymmetry(axis / np.linalg.norm(axis), _floats(s.get("offset", [0, 0, 0]), 3, f"{sw}.offset") / 1000.0))
    for j, s in enumerate(entry.get("symmetries_discrete", [])):
        sw = f"{where} field 'symmetries_discrete[{j}]'"
        T = _floats(s, 16, sw).reshape(4, 4)
        _rotation(T[:3, :3], sw)
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise KitError(f"{sw}: last row must be 0 0 0 1")
        T[:3, 3] /= 1000.0
        disc.append(T)
    return cont, disc


def load_spec(spec_path: str | Path) -> Kit:
    """Load and validate an assembly spec JSON file. Raises KitError naming file and field."""
    spec_path = Path(spec_path)
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise KitError(f"{spec_path}: cannot read: {e}") from e
    except json.JSONDecodeError as e:
        raise KitError(f"{spec_path}: not valid JSON: {e}") from e
    if not isinstance(spec, dict):
        raise KitError(f"{spec_path}: expected a JSON object at the top level")
    f = str(spec_path)
    name = _field(spec, "name", f, str)
    units = spec.get("units", "m")
    if units not in UNITS_TO_M:
        raise KitError(f"{f}: field 'units': expected 'm' or 'mm', got {units!r}")
    scale = UNITS_TO_M[units]

    parts: dict[str, Part] = {}
    for i, p in enumerate(_field(spec, "parts", f, list)):
        where = f"{f}: parts[{i}]"
        if not isinstance(p, dict):
            raise KitError(f"{where}: expected an object")
        pname = _field(p, "name", where, str)
        where = f"{f}: parts[{i}] ('{pname}')"
        if pname in parts:
            raise KitError(f"{where}: duplicate part name")
        mesh_rel = _field(p, "mesh", where, str)
        mesh_path = (spec_path.parent / mesh_rel).resolve()
        mesh = load_mesh(mesh_path, scale, f"{where} field 'mesh'")
        obj_id = p.get("obj_id")
        if obj_id is not None and (not isinstance(obj_id, int) or isinstance(obj_id, bool)):
            raise KitError(f"{where}: field 'obj_id' must be an integer, got {obj_id!r}")
        cont, disc = _symmetries(p, where)
        insertion = None
        if "insertion_axis" in p:
            insertion = _floats(p["insertion_axis"], 3, f"{where} field 'insertion_axis' (a direction in the part's frame)")
            if np.linalg.norm(insertion) < 1e-9:
                raise KitError(f"{where} field 'insertion_axis': must not be zero (a direction in the part's frame)")
            insertion = insertion / np.linalg.norm(insertion)
        parts[pname] = Part(pname, mesh, obj_id=obj_id, mesh_path=mesh_path, symmetries_continuous=cont,
                            symmetries_discrete=disc, insertion_axis_declared=insertion)

    order = _field(spec, "order", f, list)
    assembled = spec.get("assembled", {})
    if not isinstance(assembled, dict):
        raise KitError(f"{f}: field 'assembled' must be an object")
    for part_name, pose in assembled.items():
        where = f"{f}: field 'assembled.{part_name}'"
        if part_name not in parts:
            raise KitError(f"{where}: '{part_name}' is not in 'parts'")
        if not isinstance(pose, dict):
            raise KitError(f"{where}: expected an object with 'R' and 't'")
        R = _rotation(pose.get("R"), f"{where}.R")
        t_mm = _floats(pose.get("t"), 3, f"{where}.t")
        parts[part_name].T_root_part = geometry.make_T(R, t_mm / 1000.0)
    return build_kit(name, parts, order, spec.get("base", {}), source=spec_path, where=f, assembled_given=set(assembled))


def build_kit(name: str, parts: dict[str, Part], order: list, base: dict, source: Path | None = None,
              where: str = "kit", assembled_given: set[str] | None = None) -> Kit:
    """Check order and bases and make the Kit (shared by every loader)."""
    ids = [p.obj_id for p in parts.values() if p.obj_id is not None]
    if len(ids) != len(set(ids)):
        raise KitError(f"{where}: field 'parts': obj_id values must be unique, got {ids}")
    if len(order) < 2:
        raise KitError(f"{where}: field 'order': needs at least two parts (one step), got {order!r}")
    for i, pname in enumerate(order):
        if pname not in parts:
            raise KitError(f"{where}: field 'order[{i}]': part '{pname}' is not in 'parts' ({', '.join(parts)})")
    if len(set(order)) != len(order):
        raise KitError(f"{where}: field 'order': a part is listed twice: {order!r}")
    if assembled_given is not None:
        for pname in order[1:]:
            if pname not in assembled_given:
                raise KitError(f"{where}: field 'assembled': missing the assembled pose of '{pname}'")
    if not isinstance(base, dict):
        raise KitError(f"{where}: field 'base' must be an object")
    full_base = {order[t]: order[t - 1] for t in range(1, len(order))}
    for target, b in base.items():
        if target not in full_base:
            raise KitError(f"{where}: field 'base.{target}': '{target}' is not assembled in any step of 'order'")
        if b not in parts:
            raise KitError(f"{where}: field 'base.{target}': base part '{b}' is not in 'parts'")
        full_base[target] = b
    # A cycle (a -> b -> a) reads as its own error: it is the likelier mistake than a late base.
    for target in full_base:
        seen, cur = [target], full_base[target]
        while cur in full_base:
            if cur in seen:
                cycle = " -> ".join(seen[seen.index(cur):] + [cur])
                raise KitError(f"{where}: field 'base': cycle {cycle}")
            seen.append(cur)
            cur = full_base[cur]
    position = {p: i for i, p in enumerate(order)}
    for target, b in full_base.items():
        if b not in position or position[b] >= position[target]:
            when = f"at step {position[b]}" if b in position else "never"
            raise KitError(
                f"{where}: field 'base.{target}': base '{b}' must be assembled before its target "
                f"'{target}' (step {position[target]}), but it is assembled {when}"
            )
    return Kit(name, parts, list(order), full_base, source=source)


def load_6dapose_kit(root: str | Path) -> Kit:
    """A kit from a 6DAPose dataset: model_meshes/<part>.ply (metres) + gt_assembly_poses.json.

    The order is the order of obj ids; symmetries come from models_info.json where it
    declares them (BOP fields), otherwise none are declared.
    """
    root = Path(root)
    poses_path = root / "gt_assembly_poses.json"
    try:
        poses = json.loads(poses_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise KitError(f"{poses_path}: cannot read: {e}") from e
    if not isinstance(poses, dict):
        raise KitError(f"{poses_path}: expected an object keyed by part, got {type(poses).__name__}")
    info_path = root / "models_info.json"
    info = {}
    if info_path.is_file():
        try:
            info = json.loads(info_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise KitError(f"{info_path}: cannot read: {e}") from e
        if not isinstance(info, dict):
            raise KitError(f"{info_path}: expected an object keyed by obj id, got {type(info).__name__}")
    parts: dict[str, Part] = {}
    keyed = []
    for key, entry in poses.items():
        where = f"{poses_path}: entry '{key}'"
        if not isinstance(entry, dict):
            raise KitError(f"{where}: expected an object with 'obj_id', 'obj_name' and the assembled pose")
        try:
            obj_id = int(entry.get("obj_id", key))
        except (TypeError, ValueError):
            raise KitError(f"{where}: field 'obj_id' must be an integer, got {entry.get('obj_id')!r}") from None
        keyed.append((obj_id, key, entry, where))
    for obj_id, key, entry, where in sorted(keyed):
        mesh_name = _field(entry, "obj_name", where, str)
        pname = Path(mesh_name).stem
        if Path(mesh_name).name != mesh_name:
            raise KitError(f"{where}: field 'obj_name' must be a file name in model_meshes/, got {mesh_name!r}")
        mesh_path = root / "model_meshes" / mesh_name
        mesh = load_mesh(mesh_path, 1.0, f"{where} field 'obj_name'")
        R = _rotation(entry.get("R_wrt_bottom_casing"), f"{where} field 'R_wrt_bottom_casing'")
        t = _floats(entry.get("t_wrt_bottom_casing"), 3, f"{where} field 't_wrt_bottom_casing'")
        sym = info.get(str(obj_id), {})
        if not isinstance(sym, dict):
            raise KitError(f"{info_path}: entry '{obj_id}': expected an object, got {type(sym).__name__}")
        cont, disc = _symmetries(sym, f"{info_path}: entry '{obj_id}'")
        parts[pname] = Part(pname, mesh, geometry.make_T(R, t / 1000.0), obj_id=obj_id, mesh_path=mesh_path,
                            symmetries_continuous=cont, symmetries_discrete=disc)
    return build_kit(root.name, parts, list(parts), {}, source=root, where=str(poses_path))


def kit_to_spec(kit: Kit, mesh_names: dict[str, str] | None = None) -> dict:
    """The spec dict of a kit (mesh paths as given, default '<part>.ply'; units m)."""
    mesh_names = mesh_names or {p: f"{p}.ply" for p in kit.parts}
    parts = []
    for p in kit.parts.values():
        entry = {"name": p.name, "mesh": mesh_names[p.name]}
        if p.obj_id is not None:
            entry["obj_id"] = p.obj_id
        entry["symmetries_continuous"] = [{"axis": s.axis.tolist(), "offset": (s.offset_m * 1000).tolist()} for s in p.symmetries_continuous]
        entry["symmetries_discrete"] = [_discrete_to_bop(S) for S in p.symmetries_discrete]
        if p.insertion_axis_declared is not None:
            entry["insertion_axis"] = np.asarray(p.insertion_axis_declared, dtype=float).tolist()
        parts.append(entry)
    assembled = {}
    for pname in kit.order[1:]:
        R, t = geometry.T_to_bop(kit.parts[pname].T_root_part)
        assembled[pname] = {"R": R, "t": t}
    return {"name": kit.name, "units": "m", "parts": parts, "order": kit.order, "assembled": assembled, "base": dict(kit.base)}


def _discrete_to_bop(S_m: np.ndarray) -> list[float]:
    S = np.array(S_m, dtype=float)
    S[:3, 3] *= 1000.0
    return S.reshape(-1).tolist()


def write_kit(kit: Kit, folder: str | Path) -> Path:
    """Write a kit as kit.json + one PLY per part (metres). Returns the spec path."""
    from pvra_viz.io import atomic_write_bytes

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for p in kit.parts.values():
        atomic_write_bytes(folder / f"{p.name}.ply", p.mesh.export(file_type="ply"))
    spec_path = folder / "kit.json"
    atomic_write_bytes(spec_path, json.dumps(kit_to_spec(kit), indent=1).encode())
    return spec_path
