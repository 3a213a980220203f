"""Prediction records: what a method said about each sample, on disk (format version 1).

A records file is JSON lines, one :class:`~pvra_viz.predictors.Prediction` per line::

    {"format": "pvra-viz-prediction", "version": 1, "sample_id": "stage_1/0", "method": "pvra",
     "T_cam_target": {"R": [9 floats, row-major], "t": [3 floats, mm]},
     "T_cam_assembled": {"R": [...], "t": [...]} or null,
     "T_cam_base": {"R": [...], "t": [...]} or null,
     "time_s": 0.21 or null, "failure": null or "why there is no pose", "info": {...},
     "arrays": {"file": "preds.npz", "prefix": "r000000"} or null}

Poses are in the sample's optical camera frame, BOP style (R row-major, t in mm), like every
file of the project. The per-point arrays (``pixel``, ``role``, ``role_prob`` and, where the
writer keeps them, ``xyz``, keypoints, votes, voters, inliers) live in a side ``.npz`` beside the
records file (same folder, a plain file name), under ``<prefix>.<field>``. ``pixel`` is stored as
int32 when it fits and read back as int64; every other array keeps its dtype. ``info`` holds plain
JSON values (numpy scalars and arrays are converted).

Writers are atomic (both files are written aside and renamed into place, the ``.npz`` first), and
readers raise :class:`RecordError` naming the file and line at fault.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from pvra_viz import geometry
from pvra_viz.io import UnsafePathError, check_name
from pvra_viz.predictors import Prediction

RECORD_FORMAT = "pvra-viz-prediction"
RECORD_VERSION = 1
POSE_FIELDS = ("T_cam_target", "T_cam_assembled", "T_cam_base")
# Every array field of Prediction (the poses aside), in the order of the dataclass.
ARRAY_FIELDS = tuple(f.name for f in fields(Prediction)
                     if f.name not in POSE_FIELDS and "ndarray" in str(f.type))
# What a writer keeps by default: enough for SSA, the roles layer and the keypoints in the viewer;
# votes are large (N x K x 3 per sample) and kept only when asked.
DEFAULT_ARRAYS = ("pixel", "role", "role_prob", "keypoints_target_cam", "keypoints_assembled_cam")
ROTATION_TOLERANCE = 1e-4  # max |R^T R - I|, as for kit files


class RecordError(ValueError):
    """A records file (or its .npz) that cannot be read; the message names the file and line."""


# The start of a failure a non-finite number in a prediction file gives; the report lists them.
NON_FINITE = "non-finite number"


class NonFiniteRecord(RecordError):
    """A well-formed record with a NaN or inf where a number goes: :class:`RecordFile` makes it that
    sample's failure (the message) and reads the rest of the file."""


def side_npz_path(records_path: str | Path) -> Path:
    """Where a records file's arrays go: ``preds.jsonl`` -> ``preds.npz`` (same folder)."""
    p = Path(records_path)
    return p.with_name(p.stem + ".npz") if p.suffix else p.with_name(p.name + ".npz")


# ---------------------------------------------------------------------------------------------
# Encoding


def _pose_to_json(T: np.ndarray | None) -> dict | None:
    if T is None:
        return None
    R, t_mm = geometry.T_to_bop(np.asarray(T, dtype=float))
    return {"R": R, "t": t_mm}


def _plain(value):
    """JSON-ready copy of ``info`` values (numpy scalars and arrays become numbers and lists)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    raise TypeError(f"{type(value).__name__} is not a plain JSON value")


def prediction_to_record(prediction: Prediction, arrays: dict | None = None) -> dict:
    """The JSON object of one record (``arrays``: the reference to its side-file arrays, or None)."""
    try:
        info = _plain(prediction.info or {})
    except TypeError as e:
        raise RecordError(f"sample {prediction.sample_id!r}: info cannot be written as JSON: {e}") from None
    return {
        "format": RECORD_FORMAT, "version": RECORD_VERSION,
        "sample_id": prediction.sample_id, "method": prediction.method,
        **{name: _pose_to_json(getattr(prediction, name)) for name in POSE_FIELDS},
        "time_s": None if prediction.time_s is None else float(prediction.time_s),
        "failure": prediction.failure, "info": info, "arrays": arrays,
    }


def _arrays_of(prediction: Prediction, keep: Sequence[str]) -> dict[str, np.ndarray]:
    out = {}
    for name in keep:
        value = getattr(prediction, name)
        if value is None:
            continue
        a = np.asarray(value)
        if name == "pixel":
            a = a.astype(np.int64, copy=False)
            if a.size == 0 or (a.min() >= 0 and a.max() < 2**31):
                a = a.astype(np.int32)
        out[name] = a
    return out


class RecordWriter:
    """Write records one by one; nothing is visible at ``path`` until :meth:`close` succeeds.

    ``with RecordWriter("preds.jsonl") as w: w.add(prediction)``. On an exception inside the
    ``with`` block the temporary files are removed and any previous records file is left as it was.
    ``arrays``: the array fields to keep (default :data:`DEFAULT_ARRAYS`; ``ARRAY_FIELDS`` for all).
    """

    def __init__(self, path: str | Path, arrays: Sequence[str] = DEFAULT_ARRAYS):
        unknown = set(arrays) - set(ARRAY_FIELDS)
        if unknown:
            raise ValueError(f"unknown array fields {sorted(unknown)} (choose from {', '.join(ARRAY_FIELDS)})")
        self.path = Path(path)
        self.npz_path = side_npz_path(self.path)
        self.arrays = tuple(arrays)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp_lines = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        self._lines = os.fdopen(fd, "w", encoding="utf-8")
        fd, self._tmp_npz = tempfile.mkstemp(prefix=f".{self.npz_path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        # Stored, not deflated: probabilities and points hardly compress, and deflating even the
        # pixel indices costs more time per record than the rest of the write.
        self._zip = zipfile.ZipFile(self._tmp_npz, "w", compression=zipfile.ZIP_STORED)
        self._count = 0
        self._n_arrays = 0
        self._ids: set[str] = set()
        self._closed = False

    def add(self, prediction: Prediction) -> None:
        if prediction.sample_id in self._ids:
            raise RecordError(f"{self.path}: a second record for sample {prediction.sample_id!r}")
        self._ids.add(prediction.sample_id)
        arrays = _arrays_of(prediction, self.arrays)
        ref = None
        if arrays:
            prefix = f"r{self._count:06d}"
            for name, a in arrays.items():
                with self._zip.open(f"{prefix}.{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(a), allow_pickle=False)
                self._n_arrays += 1
            ref = {"file": self.npz_path.name, "prefix": prefix}
        self._lines.write(json.dumps(prediction_to_record(prediction, ref), allow_nan=False) + "\n")
        self._count += 1

    def close(self) -> Path:
        """Finish both files and move them into place. Returns the records file's path."""
        if self._closed:
            return self.path
        self._closed = True
        self._zip.close()
        self._lines.flush()
        os.fsync(self._lines.fileno())
        self._lines.close()
        mode = 0o666 & ~_umask()
        for tmp in (self._tmp_npz, self._tmp_lines):
            os.chmod(tmp, mode)
        if self._n_arrays:
            with open(self._tmp_npz, "rb") as f:
                os.fsync(f.fileno())
            os.replace(self._tmp_npz, self.npz_path)  # arrays first: a records file never points at missing arrays
        else:
            os.unlink(self._tmp_npz)
        os.replace(self._tmp_lines, self.path)
        return self.path

    def abort(self) -> None:
        if self._closed:
            return
        self._closed = True
        for closer in (self._zip.close, self._lines.close):
            try:
                closer()
            except Exception:
                pass
        for tmp in (self._tmp_npz, self._tmp_lines):
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_OUR_NPZ_KEY = re.compile(r"r\d{6}\.[a-z_]+\.npy\Z")


def _is_records_file(path: Path) -> bool:
    """Its first record says it is a pvra-viz prediction record."""
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    record = json.loads(line)
                    return isinstance(record, dict) and record.get("format") == RECORD_FORMAT
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        pass
    return False


def _references(path: Path, npz_name: str) -> bool:
    """Some record of ``path`` keeps its arrays in ``npz_name``."""
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                ref = json.loads(line).get("arrays") if line.strip() else None
                if isinstance(ref, dict) and ref.get("file") == npz_name:
                    return True
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        pass
    return False


def _is_our_npz(path: Path) -> bool:
    """A zip whose every member is one a RecordWriter writes (r000000.<field>.npy)."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False
    return bool(names) and all(_OUR_NPZ_KEY.match(n) for n in names)


def check_records_target(path: str | Path, overwrite: bool = False) -> None:
    """RecordError unless a records file may be written at ``path`` and its arrays beside it
    (:func:`side_npz_path`) without replacing anything of the user's: both new, or, with
    ``overwrite``, a prediction records file and the arrays file it (or a writer) made. Reads only."""
    path = Path(path)
    npz = side_npz_path(path)
    hint = "; nothing was changed (choose another --out, or move it away)"
    for p in (path, npz):
        if p.exists() and not p.is_file():
            raise RecordError(f"{p}: exists and is not a file{hint}")
    if path.exists():
        if not overwrite:
            raise RecordError(f"{path}: exists (pass --overwrite to replace it)")
        if not _is_records_file(path):
            raise RecordError(f"{path}: is not a pvra-viz prediction records file, and --overwrite replaces only "
                              f"one{hint}")
    if npz.exists():
        ours = (path.exists() and _references(path, npz.name)) or _is_our_npz(npz)
        if not overwrite:
            raise RecordError(f"{npz}: exists (the arrays file written beside {path.name}; pass --overwrite to "
                              "replace it)" if ours else f"{npz}: exists, and the arrays of {path.name} would replace "
                              f"it{hint}")
        if not ours:
            raise RecordError(f"{npz}: exists and is not the arrays file of a prediction records file, yet "
                              f"{path.name}'s arrays would replace it{hint}")


def write_records(path: str | Path, predictions: Iterable[Prediction], arrays: Sequence[str] = DEFAULT_ARRAYS) -> Path:
    """Write every prediction to a records file (and its side .npz), atomically."""
    with RecordWriter(path, arrays) as writer:
        for p in predictions:
            writer.add(p)
    return writer.path


# ---------------------------------------------------------------------------------------------
# Decoding


def _pose_from_json(value, where: str) -> np.ndarray | None:
    if value is None:
        return None
    if not isinstance(value, dict) or "R" not in value or "t" not in value:
        raise RecordError(f"{where}: expected null or an object with 'R' (9 numbers, row-major) and 't' (3 numbers, mm)")
    R = _numbers(value["R"], 9, f"{where}.R").reshape(3, 3)
    t = _numbers(value["t"], 3, f"{where}.t")
    err = geometry.rotation_error(R)
    if err > ROTATION_TOLERANCE:
        detail = "its determinant is not +1" if math.isinf(err) else f"max |R^T R - I| = {err:.3g}"
        raise RecordError(f"{where}.R: not a rotation matrix (orthonormal, det +1): {detail}")
    return geometry.make_T(R, t / 1000.0)


def _numbers(value, n: int, where: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == n and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    arr = np.asarray(value, dtype=float) if ok else None
    if arr is None:
        raise RecordError(f"{where}: expected {n} finite numbers, got {json.dumps(value)[:80]}")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteRecord(f"{where}: {NON_FINITE} ({json.dumps(value)[:80]})")
    return arr


def record_to_prediction(record: dict, where: str) -> Prediction:
    """A Prediction from one decoded record, without its arrays (see :class:`RecordFile`)."""
    if not isinstance(record, dict):
        raise RecordError(f"{where}: expected a JSON object")
    if record.get("format") != RECORD_FORMAT:
        raise RecordError(f"{where}: field 'format' must be {RECORD_FORMAT!r}, got {record.get('format')!r} "
                          "(not a pvra-viz prediction record)")
    version = record.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise RecordError(f"{where}: field 'version' must be a positive integer, got {version!r}")
    if version > RECORD_VERSION:
        raise RecordError(f"{where}: format version {version} is newer than this pvra-viz reads "
                          f"(version {RECORD_VERSION}): update pvra-viz")
    for key in ("sample_id", "method"):
        if not isinstance(record.get(key), str) or not record[key]:
            raise RecordError(f"{where}: field '{key}' must be a non-empty string, got {record.get(key)!r}")
    poses = {name: _pose_from_json(record.get(name), f"{where}: field '{name}'") for name in POSE_FIELDS}
    time_s = record.get("time_s")
    if time_s is not None and (not isinstance(time_s, (int, float)) or isinstance(time_s, bool)):
        raise RecordError(f"{where}: field 'time_s' must be a number of seconds or null, got {time_s!r}")
    if time_s is not None and not math.isfinite(time_s):
        raise NonFiniteRecord(f"{where}: field 'time_s': {NON_FINITE} ({time_s!r})")
    failure = record.get("failure")
    if failure is not None and not isinstance(failure, str):
        raise RecordError(f"{where}: field 'failure' must be a string or null, got {failure!r}")
    info = record.get("info", {})
    if not isinstance(info, dict):
        raise RecordError(f"{where}: field 'info' must be an object, got {type(info).__name__}")
    return Prediction(sample_id=record["sample_id"], method=record["method"], **poses,
                      time_s=None if time_s is None else float(time_s), failure=failure, info=info)


class RecordFile:
    """An opened records file: every record parsed and checked, arrays read on demand.

    ``ids`` lists the sample ids in file order; ``get(sample_id)`` returns the Prediction with its
    arrays. Raises RecordError (naming file and line) for a bad line, a second record of one
    sample, or arrays that its .npz does not hold.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._records: dict[str, tuple[Prediction, dict | None, int]] = {}
        self._npz: dict[str, np.lib.npyio.NpzFile] = {}
        self._keys: dict[str, dict[str, list[str]]] = {}
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise RecordError(f"{self.path}: no such prediction records file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise RecordError(f"{self.path}: cannot read: {e}") from None
        for lineno, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            where = f"{self.path}: line {lineno}"
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise RecordError(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from None
            ref = record.get("arrays") if isinstance(record, dict) else None
            try:
                prediction = record_to_prediction(record, where)
            except NonFiniteRecord as e:  # that sample's failure, with its reason; the rest is read
                prediction = Prediction(sample_id=record["sample_id"], method=record["method"], T_cam_target=None,
                                        T_cam_assembled=None, failure=str(e), info={"bad_line": lineno})
                ref = None
            if prediction.sample_id in self._records:
                first = self._records[prediction.sample_id][2]
                raise RecordError(f"{where}: a second record for sample {prediction.sample_id!r} (the first is on line {first})")
            if ref is not None:
                self._check_ref(ref, where)
            self._records[prediction.sample_id] = (prediction, ref, lineno)
        if not self._records:
            raise RecordError(f"{self.path}: no records (expected one JSON object per line, see pvra_viz/predictors/records.py)")

    def _check_ref(self, ref, where: str) -> None:
        if not isinstance(ref, dict) or not isinstance(ref.get("file"), str) or not isinstance(ref.get("prefix"), str):
            raise RecordError(f"{where}: field 'arrays' must be null or {{\"file\": NAME.npz, \"prefix\": STR}}")
        try:
            check_name(ref["file"], "arrays file")
        except UnsafePathError as e:
            raise RecordError(f"{where}: field 'arrays.file': {e}") from None
        self._open_npz(ref["file"], where)
        if ref["prefix"] not in self._keys[ref["file"]]:
            raise RecordError(f"{where}: {self.path.parent / ref['file']} holds no arrays '{ref['prefix']}.*'")

    def _open_npz(self, name: str, where: str):
        npz = self._npz.get(name)
        if npz is None:
            path = self.path.parent / name
            try:
                npz = np.load(path, allow_pickle=False)
            except FileNotFoundError:
                raise RecordError(f"{where}: its arrays file {path} does not exist") from None
            except (OSError, ValueError, zipfile.BadZipFile) as e:
                raise RecordError(f"{where}: cannot read its arrays file {path}: {e}") from None
            self._npz[name] = npz
            keys: dict[str, list[str]] = {}  # prefix -> its array keys, once (not a scan per record)
            for key in npz.files:
                prefix, _, _ = key.partition(".")
                keys.setdefault(prefix, []).append(key)
            self._keys[name] = keys
        return npz

    @property
    def ids(self) -> list[str]:
        return list(self._records)

    def __contains__(self, sample_id: str) -> bool:
        return sample_id in self._records

    def __len__(self) -> int:
        return len(self._records)

    def line_of(self, sample_id: str) -> int:
        return self._records[sample_id][2]

    def get(self, sample_id: str) -> Prediction:
        """The record of a sample with its arrays (KeyError if the file has none)."""
        base, ref, lineno = self._records[sample_id]
        prediction = Prediction(**{f.name: getattr(base, f.name) for f in fields(Prediction)})
        prediction.info = dict(base.info)
        if ref is None:
            return prediction
        where = f"{self.path}: line {lineno}"
        npz = self._open_npz(ref["file"], where)
        prefix = ref["prefix"] + "."
        for key in self._keys[ref["file"]].get(ref["prefix"], []):
            if key.startswith(prefix):
                name = key[len(prefix):]
                if name not in ARRAY_FIELDS:
                    raise RecordError(f"{where}: arrays file holds {key!r}, not a Prediction array field")
                try:
                    a = npz[key]
                except (OSError, ValueError, zipfile.BadZipFile) as e:
                    raise RecordError(f"{where}: cannot read array {key!r} of {self.path.parent / ref['file']}: {e}") from None
                setattr(prediction, name, a.astype(np.int64) if name == "pixel" else a)
        _check_shapes(prediction, where)
        return prediction

    def __iter__(self) -> Iterator[Prediction]:
        for sample_id in self._records:
            yield self.get(sample_id)

    def close(self) -> None:
        for npz in self._npz.values():
            npz.close()
        self._npz.clear()
        self._keys.clear()


def _check_shapes(p: Prediction, where: str) -> None:
    n = None if p.pixel is None else len(p.pixel)
    if p.pixel is not None and p.pixel.ndim != 1:
        raise RecordError(f"{where}: array 'pixel' must be 1-D, got shape {p.pixel.shape}")
    for name, per_point in (("role", ()), ("role_prob", (3,)), ("xyz", (3,))):
        a = getattr(p, name)
        if a is None:
            continue
        if a.shape[1:] != per_point or (n is not None and len(a) != n):
            want = f"({n if n is not None else 'N'}{''.join(f', {d}' for d in per_point)})"
            raise RecordError(f"{where}: array '{name}' has shape {a.shape}, expected {want} like 'pixel'")


def read_records(path: str | Path) -> list[Prediction]:
    """Every Prediction of a records file, with its arrays."""
    f = RecordFile(path)
    try:
        return list(f)
    finally:
        f.close()
