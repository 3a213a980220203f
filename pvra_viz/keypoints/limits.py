"""The bound on K (keypoints per part), checked at every door: upload, import, draft, CLI, editor,
checkpoint config.

PVRA uses K = 8 (PVN3D's default; the author's fork also has 12 and 16). The live checks build a
K x K distance matrix and every tab draws K spheres, so an unbounded K (an upload of 100,000
rows) would take the server down; 256 is far above any useful count and still cheap.
"""

from __future__ import annotations

K_MIN = 1
K_MAX = 256


class KeypointCountError(ValueError):
    """K outside K_MIN..K_MAX; the message names where the count came from."""


def check_k(k: object, where: str) -> int:
    """``k`` as an int if it is a whole number in K_MIN..K_MAX, else KeypointCountError naming ``where``."""
    if isinstance(k, bool) or not isinstance(k, int):
        raise KeypointCountError(f"{where}: K must be a whole number from {K_MIN} to {K_MAX}, got {k!r}")
    if not K_MIN <= k <= K_MAX:
        raise KeypointCountError(f"{where}: K = {k} is out of bounds: pvra-viz allows {K_MIN} to {K_MAX} "
                                 "keypoints per part")
    return k
