"""Reading and writing the files of a dataset: PNG images, .npy label maps, JSON and JSON-lines.

Every reader raises :class:`~pvra_viz.datasets.sample.SampleError` naming the file (and the field
or line) at fault, never a bare OpenCV / numpy / json exception. Writers are atomic
(``pvra_viz.io.atomic_write_bytes``): a crash never leaves a half-written file that reads as a good one.
"""

from __future__ import annotations

import contextlib
import contextvars
import io as _pyio
import json
import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from pvra_viz import geometry
from pvra_viz.datasets.sample import SampleError
from pvra_viz.io import atomic_write_bytes

# ---------------------------------------------------------------------------------------------
# Writing

_STAGED = contextvars.ContextVar("pvra_viz_staged_writes", default=False)


@contextlib.contextmanager
def staged_writes():
    """Within this context, :func:`write_bytes` writes files directly (no temporary file, fsync
    and rename each): for a folder that is itself built aside and moved into place when complete,
    which makes the whole dataset atomic and its writing several times faster."""
    token = _STAGED.set(True)
    try:
        yield
    finally:
        _STAGED.reset(token)


def write_bytes(path: Path, data: bytes) -> None:
    """Atomic write (``pvra_viz.io.atomic_write_bytes``), or a plain one inside :func:`staged_writes`."""
    path = Path(path)
    if _STAGED.get():
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)
    else:
        atomic_write_bytes(path, data)


# ---------------------------------------------------------------------------------------------
# Images


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SampleError(f"{path}: {what} file is missing") from None
    except OSError as e:
        raise SampleError(f"{path}: cannot read {what} file: {e.strerror or e}") from None


def decode_image(path: Path, what: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file (by default as stored: bit depth and channels kept); SampleError if unreadable."""
    data = _read_bytes(path, what)
    if not data:
        raise SampleError(f"{path}: {what} file is empty")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as e:
        raise SampleError(f"{path}: {what} file cannot be decoded: {e}") from None
    if img is None or img.size == 0:
        raise SampleError(f"{path}: {what} file is not a readable image (corrupt or truncated)")
    return img


_POOL = None


def background(fn, *args):
    """Run fn(*args) on a small shared thread pool (image decoding releases the GIL); returns a Future."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="pvra-decode")
    return _POOL.submit(fn, *args)


def _forget_pool_in_child() -> None:
    """A forked child (a DataLoader worker) inherits the pool object but not its threads: the pool
    would count them as running and never start new ones, and every read would wait forever."""
    global _POOL
    _POOL = None


os.register_at_fork(after_in_child=_forget_pool_in_child)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an 8-bit colour (BGR on disk), BGRA or grey image."""
    img = decode_image(path, "RGB image")
    return rgb_from_decoded(img, path)


def decode_rgb(path: Path, then=None) -> np.ndarray:
    """:func:`read_rgb`, then ``then(rgb)`` on the same thread (a colour corruption, applied where the
    image decodes so that it overlaps the depth work of the reading thread)."""
    rgb = read_rgb(path)
    return rgb if then is None else then(rgb)


def rgb_from_decoded(img: np.ndarray, path: Path) -> np.ndarray:
    if img.dtype != np.uint8:
        raise SampleError(f"{path}: RGB image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise SampleError(f"{path}: RGB image must have 3 or 4 channels, got shape {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)


def read_depth_m(path: Path, shape: tuple[int, int], depth_scale_mm: float, like: Path | None = None) -> np.ndarray:
    """Depth PNG (uint16, ``value * depth_scale_mm`` = mm) as (H, W) float32 metres, 0 = no measurement."""
    return depth_from_decoded(decode_image(path, "depth image"), path, shape, depth_scale_mm, like)


def depth_from_decoded(img: np.ndarray, path: Path, shape: tuple[int, int], depth_scale_mm: float,
                       like: Path | None = None) -> np.ndarray:
    size = f"{shape[1]}x{shape[0]}"
    if img.ndim != 2 or img.dtype != np.uint16:
        got = f"{img.dtype} with shape {img.shape}"
        raise SampleError(f"{path}: depth image must be single-channel uint16 ({size}), got {got}")
    if img.shape != tuple(shape):
        ref = f" like {like.name}" if like is not None else ""
        raise SampleError(f"{path}: depth image is {img.shape[1]}x{img.shape[0]}, expected {size}{ref}")
    out = img.astype(np.float32)
    out *= np.float32(depth_scale_mm / 1000.0)
    return out


def read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A 0/255 (any non-zero = in) mask PNG as (H, W) bool."""
    img = decode_image(path, "mask")
    if img.ndim == 3:
        img = img[:, :, 0]
    if img.shape != tuple(shape):
        raise SampleError(f"{path}: mask is {img.shape[1]}x{img.shape[0]}, expected {shape[1]}x{shape[0]}")
    return img > 0


def read_label_npy(path: Path, shape: tuple[int, int] | None, n_labels: int) -> np.ndarray:
    """An integer (H, W) label map from .npy (0 = background, 1..n_labels = part index + 1) as uint8."""
    data = _read_bytes(path, "label map")
    try:
        arr = np.load(_pyio.BytesIO(data), allow_pickle=False)
    except Exception as e:  # numpy raises ValueError, EOFError, UnpicklingError... for a bad file
        raise SampleError(f"{path}: label map is not a readable .npy array: {e}") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.dtype.kind not in "ui":
        raise SampleError(f"{path}: label map must be a 2-D integer array, got {getattr(arr, 'dtype', type(arr))} "
                          f"with shape {getattr(arr, 'shape', '?')}")
    if shape is not None and arr.shape != tuple(shape):
        raise SampleError(f"{path}: label map is {arr.shape[1]}x{arr.shape[0]}, expected {shape[1]}x{shape[0]}")
    if arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > n_labels:
            raise SampleError(f"{path}: label map holds values {lo}..{hi}, expected 0..{n_labels} "
                              f"(0 = background, part index + 1)")
    return arr.astype(np.uint8, copy=False)


def encode_png(img: np.ndarray, compression: int = 1) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:  # pragma: no cover - OpenCV fails only for unsupported dtypes
        raise ValueError(f"cannot encode a {img.dtype} {img.shape} image as PNG")
    return buf.tobytes()


def write_rgb_png(path: Path, rgb: np.ndarray) -> None:
    write_bytes(path, encode_png(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))


def write_png(path: Path, img: np.ndarray) -> None:
    write_bytes(path, encode_png(np.ascontiguousarray(img)))


def write_npy(path: Path, arr: np.ndarray) -> None:
    buf = _pyio.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    write_bytes(path, buf.getvalue())


def depth_to_png(depth_m: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """Metres to uint16 ``round(mm / depth_scale)``; values that do not fit become 0 (no measurement)."""
    v = np.rint(depth_m.astype(np.float64) * (1000.0 / depth_scale_mm))
    v[~np.isfinite(v) | (v < 0) | (v > 65535)] = 0
    return v.astype(np.uint16)


# ---------------------------------------------------------------------------------------------
# JSON


def read_json(path: Path, what: str = "JSON file"):
    data = _read_bytes(path, what)
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SampleError(f"{path}: {what} is not valid JSON: {e}") from None


def write_json(path: Path, obj, indent: int | None = 1) -> None:
    write_bytes(path, json.dumps(obj, indent=indent).encode())


_LINE_KEY = re.compile(rb'^\s*\{\s*"(\d+)"\s*:')


def read_bytes_or_error(path: Path) -> tuple[bytes | None, str | None]:
    """A file's bytes, or None and the message a sample that needs it will report."""
    try:
        return path.read_bytes(), None
    except FileNotFoundError:
        return None, f"{path}: file is missing"
    except OSError as e:
        return None, f"{path}: cannot read: {e.strerror or e}"


class JsonLines:
    """Lazy index of a JSON-lines file whose line n is ``{"<n>": value}`` (the 6DAPose convention).

    Building it reads the file once and records where each line starts (no JSON is parsed);
    :meth:`get` parses only the line asked for. A missing file is remembered and reported by
    :meth:`get`, so one bad file does not stop a dataset from opening.
    """

    def __init__(self, path: Path):
        self.path = path
        self.error: str | None = None
        self.keys: dict[int, tuple[int, int, int]] = {}  # sample name -> (start, end, line number)
        self.lines: list[tuple[int, int, int]] = []  # every non-empty line, in order
        data, self.error = read_bytes_or_error(path)
        if data is None:
            return
        start = 0
        for lineno, line in enumerate(data.split(b"\n"), 1):
            end = start + len(line)
            if line.strip():
                span = (start, end, lineno)
                self.lines.append(span)
                m = _LINE_KEY.match(line)
                if m is not None:
                    self.keys.setdefault(int(m.group(1)), span)
            start = end + 1

    def names(self) -> set[int]:
        return set(self.keys)

    def _read(self, span: tuple[int, int, int]) -> bytes:
        try:
            with open(self.path, "rb") as f:
                f.seek(span[0])
                return f.read(span[1] - span[0])
        except OSError as e:
            raise SampleError(f"{self.path}: cannot read: {e.strerror or e}") from None

    def get(self, name: int):
        """The value stored under ``"<name>"``; SampleError naming the file and line otherwise."""
        if self.error is not None:
            raise SampleError(self.error)
        key = str(name)
        span = self.keys.get(name)
        if span is None:
            # The original generator writes sample n on line n: look there to say what is wrong.
            if name < len(self.lines):
                span = self.lines[name]
            else:
                raise SampleError(f"{self.path}: no line holds sample {key} (the file has {len(self.lines)} lines)")
        text = self._read(span)
        where = f"{self.path} line {span[2]}"
        try:
            obj = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SampleError(f"{where}: not valid JSON ({e}); sample {key} cannot be read") from None
        if not isinstance(obj, dict) or key not in obj:
            held = ", ".join(repr(k) for k in obj) if isinstance(obj, dict) else type(obj).__name__
            raise SampleError(f"{where}: does not hold sample {key!r} (holds {held})")
        return obj[key]


class JsonKeyIndex:
    """The sample keys of a BOP-style JSON object file ``{"<im>": ...}`` found without parsing it.

    BOP writes one top-level key per image; the values' own keys are never digits, so a regex over
    the bytes finds the image ids. :meth:`load` parses the whole file once, on first use.
    """

    _KEY = re.compile(rb'"(\d+)"\s*:')

    def __init__(self, path: Path):
        self.path = path
        self.error: str | None = None
        self._data: dict | None = None
        self.key_set: set[int] = set()
        raw, self.error = read_bytes_or_error(path)
        if raw is None:
            return
        self._raw: bytes | None = raw
        self.key_set = {int(m.group(1)) for m in self._KEY.finditer(raw)}

    def load(self) -> dict:
        if self.error is not None:
            raise SampleError(self.error)
        if self._data is None:
            try:
                data = json.loads(self._raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                self.error = f"{self.path}: not valid JSON: {e}"
                raise SampleError(self.error) from None
            if not isinstance(data, dict):
                self.error = f"{self.path}: expected a JSON object keyed by image id, got {type(data).__name__}"
                raise SampleError(self.error)
            self._data, self._raw = data, None
        return self._data

    def get(self, name: int):
        data = self.load()
        key = str(name)
        if key not in data:
            raise SampleError(f"{self.path}: has no entry for image {key!r}")
        return data[key]


# ---------------------------------------------------------------------------------------------
# Fields


def floats(obj, key: str, n: int, where: str) -> np.ndarray:
    """Field ``key`` of a JSON object as n finite floats; SampleError naming the field otherwise."""
    if not isinstance(obj, dict):
        raise SampleError(f"{where}: expected an object with field '{key}', got {type(obj).__name__}")
    if key not in obj:
        raise SampleError(f"{where}: missing field '{key}'")
    try:
        arr = np.asarray(obj[key], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise SampleError(f"{where}: field '{key}' must be {n} finite numbers, got {obj[key]!r}"[:400])
    return arr


def number(obj, key: str, where: str, positive: bool = True) -> float:
    if not isinstance(obj, dict) or key not in obj:
        raise SampleError(f"{where}: missing field '{key}'")
    value = obj[key]
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and value <= 0):
        need = "a positive number" if positive else "a number"
        raise SampleError(f"{where}: field '{key}' must be {need}, got {value!r}")
    return float(value)


def rotation(obj, key: str, where: str, tol: float = 1e-3) -> np.ndarray:
    R = floats(obj, key, 9, where).reshape(3, 3)
    err = geometry.rotation_error(R)
    if err > tol:
        detail = "its determinant is not +1" if math.isinf(err) else f"max |R^T R - I| = {err:.3g}"
        raise SampleError(f"{where}: field '{key}' is not a rotation matrix ({detail})")
    return R


def pose_mm(obj, r_key: str, t_key: str, where: str) -> np.ndarray:
    """A 4x4 pose in metres from a row-major rotation field and a translation field in mm."""
    return geometry.make_T(rotation(obj, r_key, where), floats(obj, t_key, 3, where) / 1000.0)


def intrinsics(obj, key: str, where: str) -> np.ndarray:
    K = floats(obj, key, 9, where).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[2, 0] != 0:
        raise SampleError(f"{where}: field '{key}' is not a pinhole camera matrix "
                          "(fx, fy > 0 and last row 0 0 1), got " + str(K.reshape(-1).tolist()))
    return K
