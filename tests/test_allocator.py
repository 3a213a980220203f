"""pvra_viz.allocator: after keep_freed_memory(), a freed image-sized block comes back without new
page faults (the default gives it back to the system and faults it in again)."""

from __future__ import annotations

import subprocess
import sys

import pytest

FAULTS = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from pvra_viz.allocator import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()  # once per process, True where it took
z = np.ones((480, 640), np.float32)


def frame():  # a frame's arithmetic: several 1.2 MB temporaries alive at once, then all freed
    a = z * 2
    b = a + z
    c = b - a
    return float((c * b).sum())


for _ in range(3):  # warm up (the first allocations fault in any case)
    frame()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    frame()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_kept_memory_serves_image_temporaries_without_page_faults():
    default, kept = _faults("default"), _faults("keep")
    assert default > 20 * 300  # 300 pages a temporary: the freed ones were trimmed and fault in again
    assert kept < 0.05 * default
