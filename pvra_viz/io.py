"""File-boundary helpers shared by every writer: atomic writes and safe path joins."""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
import time
from pathlib import Path
from typing import ContextManager, Iterator

# Names that become folders or files (kit, part, sample names) keep to this alphabet.
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class UnsafePathError(ValueError):
    """A user-supplied name that would leave the folder it was meant for."""


# Temporary files of atomic writes end with this, so a crashed writer's leftovers are recognisable
# (and nothing of the user's, such as "notes.tmp", is ever taken for one).
TEMP_SUFFIX = ".pvra-tmp"
# A temporary file younger than this is never removed by the clean-up, even if unlocked: the writer
# locks it right after creating it, and this covers that instant.
STALE_TEMP_AGE_S = 60.0


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, rename over ``path``, fsync the folder.

    A crash at any point leaves either the old file or the new one, never a half-written one; a
    temporary file left by a killed writer is removed by the next write into that folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        # Held until the fd closes (or the process dies): tells the clean-up this file is in use.
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        # mkstemp makes 0600 files; give the result the mode a plain open() would (umask applied),
        # or keep the mode of the file it replaces.
        try:
            mode = path.stat().st_mode & 0o777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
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


def _fsync_dir(folder: Path) -> None:
    dir_fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temp_files(folder: str | Path, min_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
    """Remove temporary files of atomic writes whose writer is gone (killed mid-write).

    A file is stale when it is older than ``min_age_s`` and no process holds its lock (a live
    writer holds it for the whole write; the kernel drops it when the writer dies). Returns what
    was removed. Never raises: a clean-up problem must not fail the write that triggered it.
    """
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        if not (entry.name.startswith(".") and entry.name.endswith(TEMP_SUFFIX)):
            continue
        try:
            if not entry.is_file(follow_symlinks=False) or now - entry.stat().st_mtime < min_age_s:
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
    if not isinstance(name, str) or not _SAFE_NAME.match(name) or name in (".", ".."):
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
        return Path(os.environ["PVRA_VIZ_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pvra-viz"
