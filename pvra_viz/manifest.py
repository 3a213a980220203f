"""Output manifests: which files in a folder a pvra-viz command wrote, so a later run replaces only those.

A command that writes a folder (``evaluate --out``, ``synth --out``) leaves a manifest in it,
``.pvra-viz-<command>.json``, listing every file it wrote (path relative to the folder, size,
mtime and sha256). A later run may replace the folder only if it is new or empty, or if it holds
that manifest and nothing else than the files it lists, each unchanged since it was written.
A file the user added, or one of ours the user edited, makes the folder refused, and nothing in
it is touched. File names are never the test: a folder whose only file is the user's own
``report.md`` is not an evaluation.

The manifest lists what is on disk after the command's writes (:func:`record_folder`), not a fixed
list of names, so a command that starts writing a new file needs no change here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from datetime import datetime
from pathlib import Path

from pvra_viz.io import atomic_write_text

MANIFEST_FORMAT = "pvra-viz-output-manifest"
MANIFEST_VERSION = 1
_TEMPORARY = re.compile(r"\..+\.[^.]+\.(?:pvra-)?tmp\Z")  # what an interrupted atomic write leaves (.NAME.RANDOM.pvra-tmp; .tmp before)


class OutputDirError(ValueError):
    """A folder a command will not write into; the message names it and says why (``why``: the reason alone)."""

    def __init__(self, message: str, why: str | None = None):
        super().__init__(message)
        self.why = why or message


def manifest_name(command: str) -> str:
    return f".pvra-viz-{command}.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _entries(folder: Path, skip: str) -> tuple[list[str], list[str], list[str]]:
    """(files, empty folders, other entries) under ``folder``, as relative posix paths; symlinks
    and special files are other entries (we never write them)."""
    files, empty, others = [], [], []
    for dirpath, dirnames, filenames in os.walk(folder):
        rel_dir = Path(dirpath).relative_to(folder)
        for d in list(dirnames):
            if os.path.islink(os.path.join(dirpath, d)):
                dirnames.remove(d)
                others.append((rel_dir / d).as_posix())
        if rel_dir != Path(".") and not dirnames and not filenames:
            empty.append(rel_dir.as_posix() + "/")
        for name in filenames:
            rel = (rel_dir / name).as_posix()
            full = os.path.join(dirpath, name)
            if rel == skip:
                continue
            if os.path.islink(full) or not os.path.isfile(full):
                others.append(rel)
            else:
                files.append(rel)
    return sorted(files), sorted(empty), sorted(others)


def record_folder(folder: str | Path, command: str, with_times: bool = True) -> Path:
    """Write the manifest of ``folder``: every regular file in it now (the command's own writes:
    the folder held only its files before, see :func:`check_replaceable`). Returns its path.
    ``with_times=False`` leaves out the write time and the files' mtimes (sizes and hashes only),
    for a command whose output must be the same bytes for the same input (synth with a seed)."""
    folder = Path(folder)
    name = manifest_name(command)
    files, empty, _ = _entries(folder, skip=name)
    listed = {}
    for rel in files:
        if _TEMPORARY.fullmatch(Path(rel).name):
            continue
        p = folder / rel
        st = p.stat()
        listed[rel] = {"size": st.st_size, "sha256": _sha256(p)}
        if with_times:
            listed[rel]["mtime_ns"] = st.st_mtime_ns
    doc = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "command": command}
    if with_times:
        doc["written"] = datetime.now().astimezone().isoformat(timespec="seconds")
    doc.update(files=listed, empty_folders=empty)
    path = folder / name
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    return path


def _shown(names: list[str], n: int = 5) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def check_replaceable(folder: str | Path, command: str, what: str | None = None) -> Path:
    """The folder, if ``command`` may write into it (replacing its previous output); else
    OutputDirError naming the folder and what in it is not the command's. Reads only."""
    folder = Path(folder)
    what = what or f"pvra-viz {command}"
    name = manifest_name(command)
    if folder.exists() and not folder.is_dir():
        raise OutputDirError(f"{folder}: is a file, not a folder")
    if not folder.is_dir() or not any(folder.iterdir()):
        return folder
    files, empty, others = _entries(folder, skip=name)
    def refuse(why: str) -> OutputDirError:
        return OutputDirError(f"{folder}: not a previous output of {what}: the folder {why}; choose a new or "
                              "empty folder. Nothing was changed.", why)

    try:
        doc = json.loads((folder / name).read_text(encoding="utf-8"))
        listed = doc["files"]
        if doc.get("format") != MANIFEST_FORMAT or doc.get("command") != command or not isinstance(listed, dict):
            raise ValueError("not this command's manifest")
    except FileNotFoundError:
        raise refuse(f"has no {name} listing what {what} wrote, so it holds files {what} did not write: "
                     f"{_shown(files + empty + others)}") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise refuse(f"has a {name} that cannot be read: {e}") from None
    known_empty = set(doc.get("empty_folders") or [])
    foreign = others + [d for d in empty if d not in known_empty] + [f for f in files if f not in listed
                        and not (_TEMPORARY.fullmatch(Path(f).name) and _temporary_of(f) in listed)]
    if foreign:
        raise refuse(f"also holds files {what} did not write: {_shown(foreign)}")
    changed = [f for f in files if f in listed and not _unchanged(folder / f, listed[f])]
    if changed:
        raise refuse(f"has files changed since {what} wrote them: {_shown(changed)}")
    return folder


def _temporary_of(rel: str) -> str:
    """``a/.x.csv.abc123.tmp`` -> ``a/x.csv``."""
    p = Path(rel)
    return (p.parent / p.name[1:].rsplit(".", 2)[0]).as_posix()


def _unchanged(path: Path, entry) -> bool:
    try:
        st = path.stat()
        if st.st_size != entry["size"]:
            return False
        if "mtime_ns" in entry and st.st_mtime_ns == entry["mtime_ns"]:
            return True
        return _sha256(path) == entry["sha256"]  # copied (new mtime) but the same bytes
    except (OSError, KeyError, TypeError):
        return False


def new_unique_dir(parent: str | Path, stem: str) -> Path:
    """Create and return a new folder ``parent/stem-YYYYmmdd-HHMMSS-micro[-n]`` that no other run
    (thread or process) has: mkdir without exist_ok is atomic, so two callers never share one."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    base = f"{stem}-{datetime.now().strftime('%Y%m%d-%H%M%S-%f')}"
    for n in range(10000):
        path = parent / (base if n == 0 else f"{base}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise OutputDirError(f"{parent}: could not create a new folder named {base}-N")


# -- files a command writes into a folder it does not own (gt-info into a dataset's scene) --------

def _listed_files(folder: Path, command: str) -> dict:
    try:
        doc = json.loads((folder / manifest_name(command)).read_text(encoding="utf-8"))
        listed = doc["files"]
        if doc.get("format") != MANIFEST_FORMAT or doc.get("command") != command or not isinstance(listed, dict):
            return {}
        return listed
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def foreign_files(folder: str | Path, command: str, rels: list[str]) -> list[str]:
    """Those of ``rels`` (paths relative to ``folder``) that exist and were not written by
    ``command`` as they are now (not in its manifest there, or changed since): the files it must
    not replace. Reads only."""
    folder = Path(folder)
    listed = _listed_files(folder, command)
    return [rel for rel in rels if (folder / rel).exists() and not _unchanged(folder / rel, listed.get(rel))]


def record_files(folder: str | Path, command: str, rels: list[str]) -> Path:
    """Add ``rels`` (just written by ``command`` into ``folder``) to its manifest there, beside the
    files of the folder's owner; entries of files that are gone are dropped."""
    folder = Path(folder)
    listed = {rel: entry for rel, entry in _listed_files(folder, command).items() if (folder / rel).is_file()}
    for rel in rels:
        p = folder / rel
        st = p.stat()
        listed[rel] = {"size": st.st_size, "sha256": _sha256(p), "mtime_ns": st.st_mtime_ns}
    doc = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "command": command,
           "written": datetime.now().astimezone().isoformat(timespec="seconds"), "files": dict(sorted(listed.items()))}
    path = folder / manifest_name(command)
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    return path
