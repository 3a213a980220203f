"""PVN3D keypoint files and keypoints.json: export, import, zip. Metres, in the part's frame.

One folder per kit and part, ``<root>/<kit>/<part>/``:

- ``farthest.txt`` (when K = 8, upstream PVN3D's name) and ``farthest_<K>.txt`` (the PVRA
  author's fork): one ``x y z`` line per keypoint, read by PVN3D with ``numpy.loadtxt``;
- ``corners.txt`` (8 bbox corners, index 4*bx + 2*by + bz), ``center.txt`` (bbox centre),
  ``radius.txt`` (half the bbox diagonal);
- ``keypoints.json``: what the text files cannot say (kit, part, the mesh's geometry hash and
  units, K, method and seed, per keypoint its origin and surface location) and the sha256 of
  each text file written with it.

The mesh is identified by ``mesh.geometry_sha256``: the sha256 of its float32 vertices and its
faces (:func:`pvra_viz.kits.spec.geometry_sha256`), not of the mesh file's bytes, so
``sha256sum`` of the file gives another value. Files written before it was named so call it
``mesh.sha256`` (the same hash); the reader takes either.

Numbers are written with Python's shortest round-trip repr, so export then import is exact.
Every file is written atomically (temporary file, fsync, rename), the text files first and
keypoints.json last: a crash at any moment leaves each file either old or new and whole, and
an import notices a text file that does not match the keypoints.json beside it. Kit and part
names go through :func:`pvra_viz.io.safe_join`, so no name can write outside the root.
"""

from __future__ import annotations

import hashlib
import io as _io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pvra_viz.io import UnsafePathError, atomic_write_bytes, check_name, safe_join
from pvra_viz.keypoints.annotation import (ORIGIN_FPS, ORIGIN_IMPORTED, ORIGINS, Keypoint, KeypointSet)
from pvra_viz.keypoints.fps import FPSSettings
from pvra_viz.keypoints.limits import K_MAX, KeypointCountError, check_k
from pvra_viz.keypoints.surface import MeshSurface
from pvra_viz.kits.spec import Kit, Part

FORMAT = "pvra-viz-keypoints"
FORMAT_VERSION = 1
JSON_NAME = "keypoints.json"
MESH_HASH_FIELD = "geometry_sha256"  # keypoints.json's mesh.<this>: the geometry hash
OLD_MESH_HASH_FIELD = "sha256"  # its name in files written before (the same hash, misleadingly named)
DRAFT_NAME = "keypoints.draft.json"
_FARTHEST = re.compile(r"^farthest_?(\d+)\.txt$")


class KeypointFileError(ValueError):
    """A keypoint folder or file that cannot be read; the message names the file."""


def annotation_dir(root: str | Path, kit_name: str, part_name: str) -> Path:
    """``<root>/<kit>/<part>``, refusing names that would leave root (UnsafePathError)."""
    return safe_join(root, check_name(kit_name, "kit name"), check_name(part_name, "part name"))


def recorded_geometry_sha256(meta: dict | None) -> str | None:
    """The geometry hash of the mesh the keypoints were made on, as a keypoints.json records it:
    ``mesh.geometry_sha256``, or ``mesh.sha256`` in a file written before that name."""
    mesh = (meta or {}).get("mesh") or {}
    return mesh.get(MESH_HASH_FIELD) or mesh.get(OLD_MESH_HASH_FIELD)


def farthest_names(k: int) -> list[str]:
    return ["farthest.txt", f"farthest_{k}.txt"] if k == 8 else [f"farthest_{k}.txt"]


def format_rows(rows: np.ndarray) -> str:
    """``x y z`` lines (or one number per line for 1-D input), shortest exact float repr."""
    a = np.asarray(rows, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    return "".join(" ".join(repr(float(x)) for x in row) + "\n" for row in a)


def bbox_files(part: Part) -> dict[str, str]:
    lo, hi = part.bbox_min, part.bbox_max
    return {
        "corners.txt": format_rows(part.bbox_corners),
        "center.txt": format_rows(((lo + hi) / 2.0)[None]),
        "radius.txt": format_rows(np.array([float(np.linalg.norm(hi - lo) / 2.0)])),
    }


def kit_mesh_units(kit: Kit | None) -> str:
    """Units of the kit's mesh files: the spec's ``units`` field, metres otherwise."""
    if kit is not None and kit.source is not None and Path(kit.source).is_file():
        try:
            units = json.loads(Path(kit.source).read_text()).get("units", "m")
            return units if isinstance(units, str) else "m"
        except (OSError, ValueError, AttributeError):
            return "m"
    return "m"


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9eE.,\s]+?)\s+\]")


def dumps_compact(obj) -> str:
    """Indented JSON with lists of numbers kept on one line (xyz, barycentrics)."""
    text = json.dumps(obj, indent=1)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)


def export_files(kit_name: str, part: Part, state: KeypointSet, mesh_units: str = "m",
                 surface: MeshSurface | None = None) -> dict[str, bytes]:
    """The file names and bytes of an export, keypoints.json last (the order they are written in)."""
    if state.k == 0:
        raise KeypointFileError(f"part '{part.name}' has no keypoints to export")
    pts = state.points
    texts = {name: format_rows(pts) for name in farthest_names(state.k)}
    texts.update(bbox_files(part))
    surface = surface or MeshSurface(part.mesh)
    _, faces, bary, dist = surface.closest(pts)
    kps = []
    for i, kp in enumerate(state.keypoints):
        if kp.face >= 0 and kp.barycentric is not None:
            on = surface.point_at(kp.face, np.asarray(kp.barycentric))
            loc = {"face": kp.face, "barycentric": list(kp.barycentric),
                   "distance_m": float(np.linalg.norm(on - kp.xyz))}
        else:
            loc = {"face": int(faces[i]), "barycentric": [float(x) for x in bary[i]], "distance_m": float(dist[i])}
        kps.append({"index": i, "xyz_m": list(kp.position), "origin": kp.origin, "fixed": kp.fixed, "surface": loc})
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "kit": kit_name, "part": part.name,
        "mesh": {"file": None if part.mesh_path is None else Path(part.mesh_path).name,
                 MESH_HASH_FIELD: part.mesh_sha256, "units": mesh_units},
        "units": "m", "frame": f"the frame of part '{part.name}' (its mesh's coordinates)",
        "k": state.k,
        "method": state.settings.to_dict(),
        "keypoints": kps,
        "files": {name: hashlib.sha256(text.encode()).hexdigest() for name, text in texts.items()},
    }
    out = {name: text.encode() for name, text in texts.items()}
    out[JSON_NAME] = (dumps_compact(meta) + "\n").encode()
    return out


def write_export(root: str | Path, kit_name: str, part: Part, state: KeypointSet, mesh_units: str = "m",
                 surface: MeshSurface | None = None, notes: list[str] | None = None) -> list[Path]:
    """Write the files into ``<root>/<kit>/<part>/``, each atomically; returns the paths written.

    The folder then holds one consistent set: a file the previous export wrote (keypoints.json
    records it with its sha256) that this one does not (``farthest.txt`` after K went from 8 to
    12) is removed first, unless it was changed since; any other file is the user's and stays.
    A file this export rewrites that was edited by hand since (or that no export wrote) is kept
    beside it as ``<name>.edited-<time>`` first: never overwritten silently. What was left or
    kept, and why, is appended to ``notes``.
    """
    folder = annotation_dir(root, kit_name, part.name)
    files = export_files(kit_name, part, state, mesh_units, surface)
    notes = notes if notes is not None else []
    recorded = _recorded_files(folder)  # what the previous export wrote, read once
    _keep_hand_edits(folder, files, recorded, notes)
    # Removed before the new files are written: a crash in between leaves the old keypoints.json,
    # which still holds every old keypoint, rather than a new one next to a file it does not list.
    for path in _previous_export_files(folder, set(files), recorded, notes):
        path.unlink(missing_ok=True)
    paths = []
    for name, data in files.items():
        path = safe_join(folder, name)
        atomic_write_bytes(path, data)
        paths.append(path)
    return paths


def _recorded_files(folder: Path) -> dict:
    """``files`` of the folder's keypoints.json (name -> sha256 as the export wrote it), or {}."""
    try:
        recorded = json.loads((folder / JSON_NAME).read_text(encoding="utf-8")).get("files")
    except (OSError, ValueError, AttributeError):
        recorded = None  # no previous export (or not one this reader understands)
    return recorded if isinstance(recorded, dict) else {}


def _keep_hand_edits(folder: Path, files: dict[str, bytes], recorded: dict, notes: list[str]) -> None:
    """Rename aside each text file about to be rewritten whose bytes are neither what the previous
    export recorded nor what this one writes: a hand edit (read_export lets it win), kept."""
    from datetime import datetime

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for name, data in files.items():
        if name == JSON_NAME:
            continue
        path = safe_join(folder, name)
        try:
            now = path.read_bytes()
        except FileNotFoundError:
            continue
        if now == data or hashlib.sha256(now).hexdigest() == recorded.get(name):
            continue
        kept = path.with_name(f"{name}.edited-{stamp}")
        path.replace(kept)
        notes.append(f"{path}: changed by hand since the previous export (or not written by one); kept as "
                     f"{kept.name}, and the export's keypoints written in its place")


def _previous_export_files(folder: Path, keep: set[str], recorded: dict, notes: list[str]) -> list[Path]:
    """Files of the previous export (recorded in its keypoints.json, unchanged since) not in ``keep``."""
    out = []  # nothing recorded: nothing removed
    for name, sha in sorted(recorded.items()):
        if name in keep or not isinstance(name, str) or not (_FARTHEST.match(name) or name == "farthest.txt"
                                                              or name in ("corners.txt", "center.txt", "radius.txt")):
            continue
        try:
            path = safe_join(folder, name)
            unchanged = hashlib.sha256(path.read_bytes()).hexdigest() == sha
        except FileNotFoundError:
            continue
        except (OSError, UnsafePathError):
            unchanged = False
        if unchanged:
            out.append(path)
        else:
            notes.append(f"{folder / name}: left as it is (changed since the previous export wrote it); "
                         f"this export's K = {_k_of(keep)} is in {JSON_NAME}")
    for name in sorted(set(_farthest_files(p.name for p in folder.glob("farthest*.txt")).values()) - keep - set(recorded)):
        notes.append(f"{folder / name}: not written by an export, left as it is; this export's keypoints "
                     f"are in {', '.join(n for n in sorted(keep) if n.startswith('farthest'))}")
    return out


def _k_of(names: set[str]) -> str:
    ks = [m.group(1) for n in names if (m := _FARTHEST.match(n))]
    return ks[0] if ks else "?"


def zip_bytes(exports: list[tuple[str, str, dict[str, bytes]]]) -> bytes:
    """A zip of ``(kit, part, files)`` entries as ``<kit>/<part>/<file>`` (names checked)."""
    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for kit_name, part_name, files in exports:
            check_name(kit_name, "kit name")
            check_name(part_name, "part name")
            for name, data in files.items():
                zf.writestr(f"{kit_name}/{part_name}/{check_name(name, 'file name')}", data)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# Import


@dataclass
class Imported:
    """Keypoints read back from a folder, and what the reader noticed."""

    state: KeypointSet
    meta: dict | None  # keypoints.json, if there was one (checked by check_meta)
    source: Path  # the farthest file read (or keypoints.json)
    warnings: list[str] = field(default_factory=list)

    @property
    def mesh_sha256(self) -> str | None:
        """The geometry hash of the mesh the keypoints were made on, as keypoints.json records it
        (``mesh.geometry_sha256``, or the older name ``mesh.sha256``); compare with Part.mesh_sha256."""
        return recorded_geometry_sha256(self.meta)


MAX_KEYPOINT_FILE_BYTES = 1024 * 1024  # 256 rows of 'x y z' are about 20 kB


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def _check_xyz(value, what: str) -> None:
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(x) for x in value)):
        raise ValueError(f"{what} must be 3 finite numbers [x, y, z], got {value!r}"[:300])


def check_meta(meta, json_path: Path) -> dict:
    """``meta`` (a parsed keypoints.json) if every field the reader uses has the right type, else
    KeypointFileError naming the file, the field and what was expected."""
    def bad(field_name: str, expected: str, got=None) -> KeypointFileError:
        shown = "" if got is None else f", got {got!r}"[:200]
        return KeypointFileError(f"{json_path}: field '{field_name}' must be {expected}{shown}")

    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise KeypointFileError(f"{json_path}: not a pvra-viz keypoints file (field 'format' must be {FORMAT!r})")
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise bad("version", f"a whole number (the format version, 1 to {FORMAT_VERSION})", version)
    if version > FORMAT_VERSION:
        raise KeypointFileError(f"{json_path}: format version {version} is newer than this reader ({FORMAT_VERSION})")
    if "k" not in meta:
        raise KeypointFileError(f"{json_path}: field 'k' is missing (the number of keypoints, 1 to {K_MAX})")
    try:
        k = check_k(meta["k"], f"{json_path}: field 'k'")
    except KeypointCountError as e:
        raise KeypointFileError(str(e)) from None
    for name in ("kit", "part"):
        if meta.get(name) is not None and not isinstance(meta[name], str):
            raise bad(name, "a name (a string)", meta[name])
    if "mesh" in meta:
        mesh = meta["mesh"]
        if not isinstance(mesh, dict):
            raise bad("mesh", f"an object {{file, {MESH_HASH_FIELD}, units}}", mesh)
        for name in ("file", MESH_HASH_FIELD, OLD_MESH_HASH_FIELD, "units"):
            if mesh.get(name) is not None and not isinstance(mesh[name], str):
                raise bad(f"mesh.{name}", "a string or null", mesh[name])
    if "files" in meta:
        recorded = meta["files"]
        if not isinstance(recorded, dict) or not all(isinstance(v, str) for v in recorded.values()):
            raise bad("files", "an object {file name: sha256}", recorded)
    kps = meta.get("keypoints")
    if not isinstance(kps, list):
        raise bad("keypoints", "a list of keypoints {index, xyz_m, origin, fixed, surface}", kps)
    if len(kps) != k:
        raise KeypointFileError(f"{json_path}: field 'keypoints' holds {len(kps)} keypoints, field 'k' says {k}")
    for i, kp in enumerate(kps):
        where = f"keypoints[{i}]"
        if not isinstance(kp, dict):
            raise bad(where, "an object {index, xyz_m, origin, fixed, surface}", kp)
        try:
            _check_xyz(kp.get("xyz_m"), "it")
        except ValueError as e:
            raise KeypointFileError(f"{json_path}: field '{where}.xyz_m': {e}") from None
        if kp.get("origin") is not None and not isinstance(kp["origin"], str):
            raise bad(f"{where}.origin", f"one of {', '.join(ORIGINS)}", kp["origin"])
        if kp.get("fixed") is not None and not isinstance(kp["fixed"], bool):
            raise bad(f"{where}.fixed", "true or false", kp["fixed"])
        loc = kp.get("surface")
        if loc is not None:
            if not isinstance(loc, dict):
                raise bad(f"{where}.surface", "an object {face, barycentric, distance_m} or null", loc)
            if "face" in loc:
                face, bary = loc["face"], loc.get("barycentric")
                if isinstance(face, bool) or not isinstance(face, int) or face < 0:
                    raise bad(f"{where}.surface.face", "a face index (a whole number, 0 or more)", face)
                try:
                    _check_xyz(bary, "it")
                except ValueError as e:
                    raise KeypointFileError(f"{json_path}: field '{where}.surface.barycentric': {e}") from None
    return meta


def parse_points(data: bytes, where: str | Path) -> np.ndarray:
    """One ``x y z`` line per keypoint (PVN3D's numpy.loadtxt format); ``where`` names the file in errors.

    At most K_MAX rows: a longer file is refused before it is parsed (the live checks are K x K)."""
    lines = data.count(b"\n")
    if len(data) > MAX_KEYPOINT_FILE_BYTES or lines > 4 * K_MAX:
        raise KeypointFileError(f"{where}: too large for a keypoint file ({len(data)} bytes, {lines} lines): "
                                f"at most {K_MAX} keypoints per part")
    try:
        a = np.loadtxt(_io.BytesIO(data), dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise KeypointFileError(f"{where}: cannot read keypoints (one 'x y z' line per keypoint): {e}") from e
    if a.shape[1] != 3 or len(a) == 0:
        raise KeypointFileError(f"{where}: expected lines of 3 numbers (x y z), got an array of shape {a.shape}")
    if len(a) > K_MAX:
        raise KeypointFileError(f"{where}: {len(a)} keypoints is out of bounds: pvra-viz allows 1 to {K_MAX} per part")
    if not np.all(np.isfinite(a)):
        raise KeypointFileError(f"{where}: contains NaN or infinite coordinates")
    return a


def read_points(path: Path) -> np.ndarray:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise KeypointFileError(f"{path}: cannot read keypoints (one 'x y z' line per keypoint): {e}") from e
    return parse_points(data, path)


def _farthest_files(names) -> dict[int, str]:
    """K -> file name for every farthest*.txt; farthest.txt counts as K = 8 (upstream)."""
    found: dict[int, str] = {}
    for name in sorted(names):
        if name == "farthest.txt":
            found.setdefault(8, name)
        else:
            m = _FARTHEST.match(name)
            if m and int(m.group(1)) > 0:
                found[int(m.group(1))] = name
    return found


def read_export(folder: str | Path, part: Part | None = None, k: int | None = None) -> Imported:
    """Read keypoints from a folder written by :func:`write_export` or a plain PVN3D one.

    With keypoints.json, K, origins and the FPS settings come from it; the farthest file wins
    where the two disagree (a warning says so). Without it, every keypoint is ``imported``.
    With ``part``, warns when the mesh's geometry hash differs from the one the keypoints were made on
    or when the points do not lie on its surface (wrong units or frame).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise KeypointFileError(f"{folder}: no such folder")
    names = [p.name for p in folder.iterdir() if p.is_file()]

    def read(name: str) -> bytes:
        with open(folder / name, "rb") as f:  # never more than a keypoint file can be
            data = f.read(MAX_KEYPOINT_FILE_BYTES + 1)
        if len(data) > MAX_KEYPOINT_FILE_BYTES:
            raise KeypointFileError(f"{folder / name}: larger than {MAX_KEYPOINT_FILE_BYTES // 1024} KiB: "
                                    f"not a keypoint file (at most {K_MAX} keypoints per part)")
        return data

    return read_export_files(folder, names, read, part, k)


def read_export_bytes(where: str | Path, files: dict[str, bytes], part: Part | None = None,
                      k: int | None = None) -> Imported:
    """:func:`read_export` on files held in memory (an upload); ``where`` names them in messages."""
    return read_export_files(Path(where), list(files), files.__getitem__, part, k)


def read_export_files(folder: Path, names: list[str], read, part: Part | None = None, k: int | None = None) -> Imported:
    """The reader behind :func:`read_export`: ``names`` are the files there, ``read(name)`` their bytes."""
    present = set(names)
    warnings: list[str] = []
    meta = None
    json_path = folder / JSON_NAME
    if JSON_NAME in present:
        try:
            meta = json.loads(read(JSON_NAME).decode("utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise KeypointFileError(f"{json_path}: not valid JSON: {e}") from e
        meta = check_meta(meta, json_path)

    files = _farthest_files(present)
    if k is None:
        if meta is not None:
            k = meta["k"]
        elif files:
            k = 8 if 8 in files else min(files)
            if len(files) > 1:
                others = ", ".join(name for kk, name in sorted(files.items()) if kk != k)
                warnings.append(f"{folder}: several keypoint files; read {files[k]} (also there: {others})")
    pts = None
    source = json_path
    source_bytes = b""
    if k is not None:
        for name in farthest_names(k) + [f"farthest{k}.txt"]:
            if name in present:
                source = folder / name
                try:
                    source_bytes = read(name)
                except OSError as e:
                    raise KeypointFileError(f"{source}: cannot read keypoints: {e}") from e
                pts = parse_points(source_bytes, source)
                break
    if pts is None and meta is None:
        raise KeypointFileError(f"{folder}: no keypoint file (farthest.txt, farthest_<K>.txt or {JSON_NAME})")

    json_kps = None
    if meta is not None:
        try:
            json_kps = meta["keypoints"]
            json_pts = np.array([kp["xyz_m"] for kp in json_kps], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError) as e:
            raise KeypointFileError(f"{json_path}: field 'keypoints' is malformed: {e}") from e
        if pts is None:
            warnings.append(f"{folder}: {farthest_names(k)[-1]} is missing; keypoints read from {JSON_NAME}")
            pts = json_pts
        else:
            recorded = (meta.get("files") or {}).get(source.name)
            actual = hashlib.sha256(source_bytes).hexdigest()
            if len(json_pts) != len(pts) or not np.array_equal(json_pts, pts) or (recorded and recorded != actual):
                warnings.append(f"{source}: differs from {JSON_NAME} (edited by hand, or an export was interrupted); "
                                f"using {source.name}")
                if len(json_pts) != len(pts):
                    json_kps = None
        if part is not None:
            sha = recorded_geometry_sha256(meta)
            if sha and sha != part.mesh_sha256:
                warnings.append(f"the mesh of part '{part.name}' has changed since these keypoints were made "
                                f"(geometry hash {sha[:12]}... in {JSON_NAME}, now {part.mesh_sha256[:12]}...): check them")
            if meta.get("part") not in (None, part.name):
                warnings.append(f"{json_path}: made for part '{meta.get('part')}', read for '{part.name}'")

    settings = FPSSettings()
    if meta is not None:
        try:
            settings = FPSSettings.from_dict(meta.get("method") or {})
        except (ValueError, TypeError) as e:
            warnings.append(f"{json_path}: field 'method': {e}; using the defaults")
    surface = MeshSurface(part.mesh) if part is not None else None
    kps = []
    near = surface.closest(pts) if surface is not None else None
    for i, p in enumerate(pts):
        origin, fixed, face, bary = ORIGIN_IMPORTED, False, -1, None
        if json_kps is not None:
            e = json_kps[i]
            origin = e.get("origin", ORIGIN_FPS) if e.get("origin") in ORIGINS else ORIGIN_IMPORTED
            fixed = bool(e.get("fixed", False))
            loc = e.get("surface") or {}
            if np.array_equal(np.asarray(e.get("xyz_m"), float), p) and "face" in loc:
                face, bary = int(loc["face"]), tuple(float(x) for x in loc["barycentric"])
        if face < 0 and near is not None:
            face, bary = int(near[1][i]), tuple(float(x) for x in near[2][i])
        if surface is not None and not (0 <= face < len(surface.faces)):
            face, bary = int(near[1][i]), tuple(float(x) for x in near[2][i])
        kps.append(Keypoint(i, tuple(float(x) for x in p), origin, fixed, face, bary))
    if near is not None and len(pts):
        med = float(np.median(near[3]))
        if med > 0.01 * part.diameter_m:
            hint = " (millimetres instead of metres?)" if np.abs(pts).max() > 20 * max(part.diameter_m, 1e-9) else ""
            warnings.append(f"{source}: the keypoints are not on the surface of '{part.name}' (median distance "
                            f"{med * 1000:.2f} mm): wrong units or frame{hint}?")
    return Imported(KeypointSet(tuple(kps), settings), meta, source, warnings)
