"""Keep freed image-sized memory in the process instead of giving it back to the system at once.

glibc's malloc serves a block of 128 KiB or more (a 640x480 float32 image is 1.2 MB) from a fresh
``mmap`` and returns it to the system when it is freed; the threshold then rises with the blocks
freed, but heap memory above 128 KiB is still trimmed back. So every temporary image of a frame's
arithmetic (numpy's and OpenCV's) comes back as new pages, and each new page costs a page fault
(zeroing, and on a virtual machine an exit to the hypervisor). Measured on the 2-core AMD EPYC VM
(BENCHMARKS.md, "Robustness"): a depth corruption's edge detection took 4.2 ms with the default
and 0.7 ms with the memory kept; the whole corruption 5.8 ms against 1.9 ms.

:func:`keep_freed_memory` raises both thresholds (a block below 64 MiB comes from the heap; the
heap is trimmed once 128 MiB at its top are free), so a frame's temporaries reuse the pages of the
previous frame's. The price: up to 128 MiB freed but still resident in a busy process. The
commands and the app call it once at start (``pvra-viz``, ``python app.py``, the evaluation's
worker processes); a library user may call it, or not. Where malloc is not glibc's, it does
nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

MMAP_THRESHOLD_BYTES = 64 * 1024 * 1024
TRIM_THRESHOLD_BYTES = 128 * 1024 * 1024
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; True where they were set."""
    global _done
    if _done is None:
        _done = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc (musl, macOS, Windows): the default stays
            return False
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
        _done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
            mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _done


__all__ = ["keep_freed_memory", "MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES"]
