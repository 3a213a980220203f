"""File-boundary helpers shared by every writer: atomic writes and safe path joins."""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
from pathlib import Path
from typing import ContextManager, Iterator

# Names that become folders or files (kit, part, sample names) keep to this alphabet.
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # used with fullmatch: "$" would let "name\n" through


class UnsafePathError(ValueError):
    """A user-supplied name that would leave the folder it was meant for."""


# Temporary files of atomic writes end with this, so a crashed writer's leftovers are recognisable
# (and nothing of the user's, such as "notes.tmp", is ever taken for one).
TEMP_SUFFIX = ".pvra-tmp"
# Read once at import: reading it later means setting it for a moment, which races with other
# threads creating files (one could get a world-writable file).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, rename over ``path``, fsync the folder.

    A crash at any point leaves either the old file or the new one, never a half-written one; a
    temporary file left by a killed writer is removed by the next write into that folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(path.parent)
    fd, tmp = _locked_temp_file(path)
    try:
        # mkstemp makes 0600 files; give the result the mode a plain open() would (umask applied),
        # or keep the mode of the file it replaces.
        try:
            mode = path.stat().st_mode & 0o777
        except FileNotFoundError:
            mode = 0o666 & ~_UMASK
        f = os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    try:
        with f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
            os.replace(tmp, path)
        # The rename lives in the folder's entry: without this a power cut can still undo it.
        _fsync_dir(path.parent)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _locked_temp_file(path: Path) -> tuple[int, str]:
    """A new temporary file beside ``path``, locked (the lock is held until the fd closes, or the
    process dies: it tells the clean-up that the file is in use)."""
    while True:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
        fcntl.flock(fd, fcntl.LOCK_EX)
        # Between mkstemp and flock another writer's clean-up may have taken the file for a dead
        # writer's and removed it: then make another.
        try:
            if os.stat(tmp).st_ino == os.fstat(fd).st_ino:
                return fd, tmp
        except FileNotFoundError:
            pass
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    dir_fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Remove the temporary files of atomic writes whose writer is gone (killed mid-write).

    A live writer holds its temporary file's lock for the whole write and the kernel drops it when
    the writer dies, so a temporary file that can be locked is a dead writer's. Returns what was
    removed. Never raises: a clean-up problem must not fail the write that triggered it.
    """
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        if not (entry.name.startswith(".") and entry.name.endswith(TEMP_SUFFIX)):
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            fd = os.open(entry.path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)  # a live writer holds it
            continue
        try:
            os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


@contextlib.contextmanager
def _file_lock(path: str | Path) -> Iterator[None]:
    lock_path = str(path) + ".lock"
    Path(lock_path).parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        # Closing releases the lock. The lock file is left in place on purpose: removing it would
        # let a waiter lock the old inode while a newcomer locks a new one.
        os.close(fd)


def file_lock(path: str | Path) -> ContextManager[None]:
    """Exclusive lock for a read-merge-write of ``path``, across processes and threads.

    Blocks until an exclusive ``fcntl.flock`` on the side file ``path + ".lock"`` is held; released
    on exit. Every open of the lock file is its own lock, so two threads of one process exclude
    each other too. Keep the critical section to the read, the merge and the (atomic) write.
    """
    return _file_lock(path)


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a plain file-name component, else raise UnsafePathError."""
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or name in (".", ".."):
        raise UnsafePathError(
            f"{what} {name!r} cannot be used as a folder name: use letters, digits, '.', '_' or '-' "
            "(no '/', no leading '.')"
        )
    return name


def safe_join(root: str | Path, *names: str) -> Path:
    """``root / name1 / name2 ...`` where every name is checked and the result stays under root."""
    root_resolved = Path(root).resolve()
    path = root_resolved.joinpath(*(check_name(n) for n in names)).resolve()
    if path != root_resolved and root_resolved not in path.parents:
        raise UnsafePathError(f"{path} is outside {root_resolved}")
    return path


def user_cache_dir() -> Path:
    """Where pvra-viz keeps generated data: $PVRA_VIZ_CACHE, else $XDG_CACHE_HOME/pvra-viz or ~/.cache/pvra-viz."""
    if os.environ.get("PVRA_VIZ_CACHE"):
        return Path(os.environ["PVRA_VIZ_CACHE"]).expanduser()  # "~/x" from an env file that does not expand it
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "pvra-viz"


def remove_if_empty(folder: str | Path) -> bool:
    """Remove ``folder`` if it is an empty folder (what a failed run made and never wrote into);
    anything in it, or any error, keeps it. True when it was removed."""
    try:
        Path(folder).rmdir()  # rmdir refuses a folder with anything in it
    except OSError:
        return False
    return True


def read_report_json(folder: str | Path, name: str, format_name: str, what: str) -> dict:
    """The JSON object ``folder/name`` whose field 'format' is ``format_name``; ValueError naming the
    file and saying it is not ``what`` (e.g. "a pvra-viz evaluation report") otherwise."""
    import json

    path = Path(folder) / name
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{folder}: no {name} (not the output folder of {what})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from None
    if not isinstance(data, dict) or data.get("format") != format_name:
        raise ValueError(f"{path}: not {what} (field 'format' is not {format_name!r})")
    return data
