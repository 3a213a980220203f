"""Keypoint folders uploaded from the browser as a zip: read safely, in memory, never unpacked.

The zip is what *Download zip* writes (``<kit>/<part>/<file>``, one part or all), a zip of
``<part>/`` folders, or one part's files at its top level. Nothing is extracted: entries are
read into memory and handed to the same reader as Import (:func:`files.read_export_bytes`), so
the same checks run (the mesh's geometry hash, points off the surface, files that disagree).

Refused outright, with the entry named: names that could leave a folder (``..``, absolute paths,
backslashes, drive letters; anything :func:`pvra_viz.io.check_name` refuses), links, encrypted
entries, too many entries, an entry or a total too large to be keypoints (a zip bomb), a zip that
mixes layouts. Entries that are not keypoint files are skipped with a note.
"""

from __future__ import annotations

import io
import re
import stat
import zipfile
from dataclasses import dataclass, field

from pvra_viz.io import UnsafePathError, check_name
from pvra_viz.keypoints.files import DRAFT_NAME, JSON_NAME, KeypointFileError
from pvra_viz.kits.spec import Kit

# The zip itself. A whole kit's export is a few kB (K = 256 for 20 parts: about 1 MB unpacked);
# the app refuses a larger upload while it arrives (pvra_viz.viewer.keypoints.upload_limit).
MAX_UPLOAD_BYTES = 4 * 1024 * 1024
MAX_ENTRIES = 2000
MAX_ENTRY_BYTES = 2 * 1024 * 1024  # one file, uncompressed
MAX_TOTAL_BYTES = 32 * 1024 * 1024  # every file, uncompressed
KEYPOINT_FILES = re.compile(r"^(farthest(_?\d+)?\.txt|corners\.txt|center\.txt|radius\.txt|keypoints\.json)$")
_IGNORED_TOP = ("__MACOSX",)  # what macOS's Finder adds to every zip it makes
_IGNORED_NAMES = (".DS_Store", DRAFT_NAME)  # a draft holds edits in progress, never imported


class UploadError(KeypointFileError):
    """An upload refused as a whole; the message names the zip and, where it is one, the entry."""


@dataclass
class UploadedPart:
    """One part's keypoint files from the zip."""

    part: str
    files: dict[str, bytes]
    where: str  # how messages name them: "<zip>:<folder in the zip>"


@dataclass
class Upload:
    parts: list[UploadedPart]
    notes: list[str] = field(default_factory=list)  # skipped entries and parts


def too_large(zip_name: str, size_bytes: int) -> str:
    """The message for an upload over MAX_UPLOAD_BYTES (said the same whether refused while it
    arrived or after)."""
    return (f"{zip_name}: {size_bytes / 1e6:.1f} MB is too large for keypoint files "
            f"(at most {MAX_UPLOAD_BYTES // (1024 * 1024)} MiB); nothing was loaded")


def _entry_parts(zip_name: str, info: zipfile.ZipInfo) -> list[str]:
    name = info.filename
    if "\\" in name or name.startswith("/") or re.match(r"^[A-Za-z]:", name):
        raise UploadError(f"{zip_name}: entry {name!r} is refused: absolute or Windows paths cannot be uploaded")
    parts = [p for p in name.split("/") if p != ""]
    for p in parts:
        if p in (".", ".."):
            raise UploadError(f"{zip_name}: entry {name!r} is refused: '..' or '.' would leave its folder")
    return parts


def read_upload(zip_name: str, data: bytes, kit: Kit, selected_part: str | None) -> Upload:
    """The parts of ``kit`` that an uploaded zip holds keypoints for. Raises UploadError.

    Layouts (decided by the depth of the keypoint files, which must agree): ``<kit>/<part>/<file>``
    (what the download writes), ``<part>/<file>``, or ``<file>`` (one part's files: they go to
    ``selected_part``, the part open in the editor).
    """
    if len(data) > MAX_UPLOAD_BYTES:
        raise UploadError(too_large(zip_name, len(data)))
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError) as e:
        raise UploadError(f"{zip_name}: not a zip file ({e})") from None
    infos = zf.infolist()
    if len(infos) > MAX_ENTRIES:
        raise UploadError(f"{zip_name}: {len(infos)} entries is too many for keypoint files (at most {MAX_ENTRIES})")
    notes: list[str] = []
    found: list[tuple[list[str], zipfile.ZipInfo]] = []
    total = 0
    for info in infos:
        parts = _entry_parts(zip_name, info)
        if not parts or info.is_dir():
            continue
        if parts[0] in _IGNORED_TOP or parts[-1] in _IGNORED_NAMES:
            continue
        if parts[-1].startswith("."):
            notes.append(f"{zip_name}: skipped {info.filename} (a hidden file)")
            continue
        try:
            for p in parts:
                check_name(p, "name")
        except UnsafePathError:
            raise UploadError(f"{zip_name}: entry {info.filename!r} is refused: use letters, digits, '.', '_' or '-' "
                              "in folder and file names (no leading '.')") from None
        if stat.S_ISLNK(info.external_attr >> 16):
            raise UploadError(f"{zip_name}: entry {info.filename!r} is a link; links cannot be uploaded")
        if info.flag_bits & 0x1:
            raise UploadError(f"{zip_name}: entry {info.filename!r} is encrypted")
        if not KEYPOINT_FILES.match(parts[-1]):
            notes.append(f"{zip_name}: skipped {info.filename} (not a keypoint file)")
            continue
        if info.file_size > MAX_ENTRY_BYTES:
            raise UploadError(f"{zip_name}: entry {info.filename!r} is {info.file_size / 1e6:.1f} MB uncompressed, too "
                              f"large for a keypoint file (at most {MAX_ENTRY_BYTES // (1024 * 1024)} MiB)")
        total += info.file_size
        if total > MAX_TOTAL_BYTES:
            raise UploadError(f"{zip_name}: more than {MAX_TOTAL_BYTES // (1024 * 1024)} MiB uncompressed: "
                              "too large for keypoint files")
        found.append((parts, info))
    if not found:
        raise UploadError(f"{zip_name}: no keypoint files (farthest.txt, farthest_<K>.txt or {JSON_NAME}) in the zip")
    depths = {len(parts) for parts, _ in found}
    if len(depths) > 1 or depths - {1, 2, 3}:
        example = ", ".join(sorted({"/".join(p) for p, _ in found})[:3])
        raise UploadError(f"{zip_name}: expected <kit>/<part>/<file>, <part>/<file> or one part's files at the top "
                          f"level, all alike; found {example}")
    depth = depths.pop()

    groups: dict[tuple[str, ...], dict[str, bytes]] = {}
    for parts, info in found:
        try:
            content = zf.read(info)  # reads at most the declared size; a lying size fails the CRC check
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, RuntimeError, NotImplementedError) as e:
            raise UploadError(f"{zip_name}: entry {info.filename!r} cannot be read: {e}") from None
        groups.setdefault(tuple(parts[:-1]), {})[parts[-1]] = content

    uploaded: list[UploadedPart] = []
    for folder, files in sorted(groups.items()):
        if depth == 1:
            if selected_part is None:
                raise UploadError(f"{zip_name}: one part's files; choose the part to load them into first")
            part = selected_part
        else:
            part = folder[-1]
            if depth == 3 and folder[0] != kit.name:
                notes.append(f"{zip_name}: {folder[0]}/{part}/ was made for kit '{folder[0]}'; "
                             f"read for kit '{kit.name}'")
        if part not in kit.parts:
            notes.append(f"{zip_name}: skipped {'/'.join(folder)}/: kit '{kit.name}' has no part '{part}'")
            continue
        uploaded.append(UploadedPart(part, files, f"{zip_name}:{'/'.join(folder) or '.'}"))
    if not uploaded:
        raise UploadError(f"{zip_name}: no folder in the zip is a part of kit '{kit.name}' "
                          f"({', '.join(kit.parts)}); " + "; ".join(notes))
    names = [u.part for u in uploaded]
    if len(set(names)) != len(names):
        raise UploadError(f"{zip_name}: several folders for the same part ({', '.join(sorted(names))})")
    return Upload(uploaded, notes)
