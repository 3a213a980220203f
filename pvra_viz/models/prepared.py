"""Prepared views on disk: each training view's candidates, roles and keypoint targets
(:func:`pvra_viz.models.data.make_view`) computed once and read memory-mapped by every process.

Preparing a view (plane removal, normals, the resized image, the targets) costs tens of
milliseconds and its result about 1 MB (``small``) to 3 MB (``paper``): kept in memory, the real
6DAPose set (8,620 views) needs 8-19 GB in every training process. On disk, the pages a process
reads are the file's (the kernel's page cache, shared by all processes and given back under
pressure), not the process's own: a trainer's private memory no longer grows with the dataset.

Layout of a cache root (``--cache``, default :func:`default_cache_root`)::

    .pvra-viz-cache.json           what the folder is (a root that lacks it and is not empty is refused)
    <dataset>-<key>/info.json      the dataset and the settings that shaped the views (the key hashes them)
    <dataset>-<key>/views/<step>_<index>.view   one view: a JSON header, then its arrays (64-byte aligned)
    <dataset>-<key>/views/<step>_<index>.skip   a sample that could not be read: the reason, in words

The key hashes the dataset's files (names, sizes, modification times; linked folders followed),
its BOP split, the kit's contents (:func:`kit_fingerprint`), the preprocessing settings
(:data:`SETTINGS`), the keypoints and the file format: a changed file or setting makes a new
folder, never a stale read. Each view is written atomically, so a stopped preparation resumes
where it stopped; one process prepares at a time (a lock), the others wait and then read.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvra_viz.models import preprocess
from pvra_viz.models.config import ModelConfig
from pvra_viz.models.views import View, make_view

FORMAT = "pvra-viz-prepared-views"
VERSION = 2  # 2: the table plane from numpy's MSAC, not open3d's RANSAC (other candidates: a new key)
ROOT_MARKER = ".pvra-viz-cache.json"
_MAGIC = b"PVRAVIEW"
_ALIGN = 64
# The config fields that shape a prepared view (the network's own sizes do not).
SETTINGS = ("n_points", "k_keypoints", "image_scale", "plane_distance_m", "plane_samples", "max_candidates",
            "offset_targets")


class PreparedError(ValueError):
    """A cache that cannot be used; the message names the file or folder and what is wrong."""


def default_cache_root() -> Path:
    """$PVRA_VIZ_CACHE/prepared, else ~/.cache/pvra-viz/prepared (``pvra_viz.io.user_cache_dir``)."""
    from pvra_viz.io import user_cache_dir

    return user_cache_dir() / "prepared"


def dataset_fingerprint(root: Path) -> str:
    """sha256 of every file under ``root`` (relative name, size, modification time in ns), hidden
    entries left out: a file added, removed or rewritten changes it."""
    h = hashlib.sha256()
    seen = set()  # the folders walked, by their real path: a link back up is not walked twice
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):  # the readers follow links too
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(f for f in filenames if not f.startswith(".")):
            full = os.path.join(dirpath, name)
            try:
                st = os.stat(full)
                h.update(f"{os.path.relpath(full, root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
            except OSError:  # a broken link: the sample that needs it is skipped, named, when read
                h.update(f"{os.path.relpath(full, root)}\0missing\n".encode())
    return h.hexdigest()


def kit_fingerprint(kit) -> str:
    """sha256 of what a kit gives a view: the parts' geometry, symmetries, insertion axes and
    diameters, the assembled poses, the bases. A kit spec kept outside the dataset folder (which
    the files' fingerprint does not see) edited since makes another cache, never a stale read."""
    from pvra_viz.kits.spec import kit_to_spec

    spec = kit_to_spec(kit, {name: part.mesh_sha256 for name, part in kit.parts.items()})
    spec["diameters_m"] = {name: float(part.diameter_m) for name, part in kit.parts.items()}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def view_settings(cfg: ModelConfig, keypoints) -> dict:
    return {"format": FORMAT, "version": VERSION, **{k: getattr(cfg, k) for k in SETTINGS},
            "keypoints": hashlib.sha256(json.dumps(keypoints.to_config(), sort_keys=True).encode()).hexdigest()}


def _file_name(key: tuple[int, int]) -> str:
    return f"{key[0]}_{key[1]:06d}"


# -- one view as bytes ------------------------------------------------------------------------------

def encode_view(v: View) -> bytes:
    """A view as the bytes of a ``.view`` file (the arrays exactly, the pixel index as uint32)."""
    c = v.cands
    if c.width * c.height >= 2 ** 32:
        raise PreparedError(f"{v.sample_id}: an image of {c.width} x {c.height} pixels is too large to prepare")
    arrays = {"pixel": c.pixel.astype(np.uint32), "xyz": c.xyz, "normals": c.normals, "rgb": c.rgb,
              "image": c.image, "role": v.role, "kp_target": v.kp_target, "kp_assembled": v.kp_assembled,
              "twist": np.asarray(v.twist, np.float32),
              **({"plane": np.asarray(c.plane, np.float64)} if c.plane is not None else {})}
    arrays = {k: np.ascontiguousarray(a) for k, a in arrays.items()}
    layout, offset = {}, 0
    for name, a in arrays.items():
        layout[name] = [a.dtype.str, list(a.shape), offset]
        offset += -(-a.nbytes // _ALIGN) * _ALIGN
    header = json.dumps({"arrays": layout, "n_off": int(c.n_off), "width": int(c.width), "height": int(c.height),
                         "diameter_m": float(v.diameter_m), "step": int(v.step), "sample_id": v.sample_id,
                         "twist_weight": float(v.twist_weight)}).encode()
    start = -(-(len(_MAGIC) + 4 + len(header)) // _ALIGN) * _ALIGN
    out = bytearray(start + offset)
    out[:len(_MAGIC)] = _MAGIC
    out[len(_MAGIC):len(_MAGIC) + 4] = struct.pack("<I", len(header))
    out[len(_MAGIC) + 4:len(_MAGIC) + 4 + len(header)] = header
    for name, a in arrays.items():
        at = start + layout[name][2]
        out[at:at + a.nbytes] = a.tobytes()
    return bytes(out)


def read_view(path: Path) -> View:
    """The view of a ``.view`` file, its arrays read-only views of the file's pages (memory-mapped:
    what the process reads is page cache, shared, not its own memory)."""
    try:
        buf = np.memmap(path, np.uint8, "r")
        if bytes(buf[:len(_MAGIC)]) != _MAGIC:
            raise ValueError("not a prepared view")
        (n,) = struct.unpack("<I", bytes(buf[len(_MAGIC):len(_MAGIC) + 4]))
        head = json.loads(bytes(buf[len(_MAGIC) + 4:len(_MAGIC) + 4 + n]))
        start = -(-(len(_MAGIC) + 4 + n) // _ALIGN) * _ALIGN
        a = {}
        for name, (dtype, shape, offset) in head["arrays"].items():
            count = int(np.prod(shape, dtype=np.int64))
            a[name] = np.frombuffer(buf, np.dtype(dtype), count, start + offset).reshape(shape)
        cands = preprocess.Candidates(pixel=a["pixel"].astype(np.int64), xyz=a["xyz"], normals=a["normals"],
                                      rgb=a["rgb"], n_off=head["n_off"], image=a["image"], width=head["width"],
                                      height=head["height"], plane=np.array(a["plane"]) if "plane" in a else None)
        # The small arrays copied (tensors are made of them); the large ones stay pages of the file.
        return View(cands, a["role"], np.array(a["kp_target"]), np.array(a["kp_assembled"]), head["diameter_m"],
                    head["step"], head["sample_id"], np.array(a["twist"]), head["twist_weight"])
    except (OSError, ValueError, KeyError, TypeError, struct.error) as e:  # KeyError: a field the header lacks
        raise PreparedError(f"{path}: unreadable prepared view ({type(e).__name__}: {e}); delete it and run "
                            "pvra-viz prepare again") from None


# -- the cache of one dataset -----------------------------------------------------------------------

@dataclass
class PreparedViews:
    """The prepared views of one dataset under one set of settings."""

    folder: Path
    keys: list[tuple[int, int]]  # the dataset's keys, in its order

    @property
    def views_dir(self) -> Path:
        return self.folder / "views"

    def path(self, i: int, suffix: str = ".view") -> Path:
        return self.views_dir / (_file_name(self.keys[i]) + suffix)

    def missing(self, indices=None) -> list[int]:
        """The indices (into ``keys``) neither prepared nor known to be unreadable."""
        have = {p.name for p in os.scandir(self.views_dir)} if self.views_dir.is_dir() else set()
        pick = range(len(self.keys)) if indices is None else indices
        return [i for i in pick if _file_name(self.keys[i]) + ".view" not in have
                and _file_name(self.keys[i]) + ".skip" not in have]

    def view(self, i: int) -> View | None:
        """View ``i`` (an index into ``keys``), None for a sample that could not be read."""
        path = self.path(i)
        if not path.is_file():
            if self.path(i, ".skip").is_file():
                return None
            raise PreparedError(f"{path}: view {self.keys[i]} is not prepared; run pvra-viz prepare")
        return read_view(path)

    def skipped(self, indices=None) -> list[str]:
        """The reasons of the samples that could not be read, one line each."""
        pick = range(len(self.keys)) if indices is None else indices
        return [self.path(i, ".skip").read_text(encoding="utf-8").strip() for i in pick
                if self.path(i, ".skip").is_file()]


def open_prepared(dataset, cfg: ModelConfig, keypoints, root: str | Path | None = None) -> PreparedViews:
    """The cache folder of ``dataset`` under these settings (created with its info.json; its views
    may still be missing: :func:`prepare` fills them)."""
    from pvra_viz.io import atomic_write_text, check_name

    root = Path(root) if root is not None else default_cache_root()
    _claim_root(root)
    settings = view_settings(cfg, keypoints)
    fingerprint = dataset_fingerprint(Path(dataset.root))
    ident = {"layout": dataset.layout, "split": getattr(dataset, "split", None), "kit": dataset.kit.name,
             "order": list(dataset.kit.order), "kit_sha256": kit_fingerprint(dataset.kit), "files": fingerprint,
             "settings": settings}
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
    stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(dataset.root).name)[:40] or "data"
    folder = root / check_name(f"{stem}-{key}", "cache folder")
    (folder / "views").mkdir(parents=True, exist_ok=True)
    info = folder / "info.json"
    if not info.is_file():
        atomic_write_text(info, json.dumps({"format": FORMAT, "version": VERSION, "dataset": str(Path(dataset.root).resolve()),
                                            **ident, "views": dataset_size(dataset)}, indent=1) + "\n")
    return PreparedViews(folder, list(dataset.keys()))


def dataset_size(dataset) -> int:
    return sum(dataset.count(s) for s in dataset.steps)


def _claim_root(root: Path) -> None:
    """Make ``root`` a cache root, or check that it is one: a folder that holds anything and not
    the marker is someone else's, and nothing is written into it."""
    from pvra_viz.io import atomic_write_text

    marker = root / ROOT_MARKER
    if marker.is_file():
        return
    # Another process claiming the same new root at this moment: its marker's temporary file.
    in_progress = f".{ROOT_MARKER}."
    if root.exists() and (not root.is_dir() or any(not p.name.startswith(in_progress) for p in root.iterdir())):
        raise PreparedError(f"--cache {root}: this folder holds files that are not a pvra-viz cache (no {ROOT_MARKER}); "
                            f"name an empty or new folder")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(marker, json.dumps({"format": "pvra-viz-cache", "version": 1}) + "\n")


# -- filling it -------------------------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(data: str, kit, cfg: dict, keypoints: dict) -> None:
    from pvra_viz.allocator import keep_freed_memory
    from pvra_viz.datasets import open_dataset
    from pvra_viz.models.targets import KitKeypoints

    keep_freed_memory()
    _forked_init()
    _WORKER.update(dataset=open_dataset(data, kit=kit), cfg=ModelConfig.from_dict(cfg),
                   keypoints=KitKeypoints.from_config(keypoints))


def _forked_init() -> None:
    # The jobs are the parallelism. Making a view needs no torch (models/views.py); a job forked
    # from a training process has it, and its threads would then contend with the other jobs'.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _prepare_in_worker(folder: str, items: list[tuple[int, tuple[int, int]]]) -> int:
    return _prepare_views(Path(folder), _WORKER["dataset"], _WORKER["cfg"], _WORKER["keypoints"], items)


def _prepare_views(folder: Path, dataset, cfg: ModelConfig, keypoints, items) -> int:
    """Prepare ``items`` ((index, key) pairs; the index seeds the candidates' draw); returns how many."""
    from pvra_viz.datasets.sample import SampleError
    from pvra_viz.io import atomic_write_bytes, atomic_write_text

    for i, key in items:
        name = folder / "views" / _file_name(key)
        try:
            v = make_view(dataset.sample(*key), cfg, keypoints, seed=i)
        except SampleError as e:  # one bad sample is that sample's: listed, skipped by training
            atomic_write_text(name.with_suffix(".skip"), f"{e}\n")
            continue
        atomic_write_bytes(name.with_suffix(".view"), encode_view(v))
    return len(items)


def prepare(dataset, cfg: ModelConfig, keypoints, root: str | Path | None = None, indices=None, jobs: int = 1,
            progress: bool = True, data: str | None = None, kit=None) -> PreparedViews:
    """Prepare the views of ``dataset`` that are missing from its cache (``indices``: only those,
    by position in ``dataset.keys()``) and return the cache. ``jobs`` > 1 prepares in that many
    processes, which open the dataset from ``data`` (its folder) and ``kit`` (as
    :func:`pvra_viz.datasets.open_dataset` takes it: a name or a spec file; None, the dataset's
    own). One process prepares a cache at a time:
    another waits for it here, then finds nothing missing."""
    from pvra_viz.io import file_lock, remove_stale_temp_files

    prepared = open_prepared(dataset, cfg, keypoints, root)
    with file_lock(prepared.folder / "prepare"):
        remove_stale_temp_files(prepared.views_dir)
        todo = prepared.missing(indices)
        if not todo:
            return prepared
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"preparing {prepared.folder.name}", unit="view", file=sys.stderr)
        items = [(i, prepared.keys[i]) for i in todo]
        try:
            if jobs <= 1:
                for k in range(0, len(items), 8):
                    n = _prepare_views(prepared.folder, dataset, cfg, keypoints, items[k:k + 8])
                    if bar is not None:
                        bar.update(n)
            else:
                _prepare_in_processes(prepared.folder, items, jobs, bar, data or str(dataset.root),
                                      None if kit is None else str(kit), dataset, cfg, keypoints)
        finally:
            if bar is not None:
                bar.close()
    return prepared


def _prepare_in_processes(folder: Path, items, jobs: int, bar, data: str, kit, dataset, cfg: ModelConfig,
                          keypoints) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # Chunks of a few views: the progress bar moves and the jobs stay balanced to the end.
    chunk = max(1, min(16, len(items) // (jobs * 8) or 1))
    chunks = [items[k:k + chunk] for k in range(0, len(items), chunk)]
    if "fork" in multiprocessing.get_all_start_methods():
        # Forked, the jobs start in milliseconds with this process's dataset and modules (a spawned
        # interpreter spends seconds importing torch and open3d again, as long as 150 views take).
        # The decode pool forgets its threads in a child (datasets/files.py) and open3d runs on one.
        _WORKER.update(dataset=dataset, cfg=cfg, keypoints=keypoints)
        ctx, init, initargs = multiprocessing.get_context("fork"), _forked_init, ()
    else:
        ctx, init = multiprocessing.get_context("spawn"), _worker_init
        initargs = (data, kit, cfg.to_dict(), keypoints.to_config())
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=init, initargs=initargs) as pool:
        pending = {pool.submit(_prepare_in_worker, str(folder), c) for c in chunks}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    n = f.result()
                    if bar is not None:
                        bar.update(n)
        except BaseException:
            for f in pending:
                f.cancel()
            raise
        finally:
            _WORKER.clear()  # the forked jobs' copy of the dataset: not kept alive in this process
