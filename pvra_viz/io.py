"""File-boundary helpers shared by every writer: atomic writes and safe path joins."""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

# Names that become folders or files (kit, part, sample names) keep to this alphabet.
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class UnsafePathError(ValueError):
    """A user-supplied name that would leave the folder it was meant for."""


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    A crash at any point leaves either the old file or the new one, never a half-written one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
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
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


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
