"""open3d on one thread where its results must not depend on thread timing.

open3d parallelises RANSAC's hypotheses and ICP's correspondence sums over its threads, and the
order in which the threads' partial results meet changes the last bits of the answer (a tie in
RANSAC, a different pose in ICP) from one call to the next. Where a result is scored, compared or
trained on, run it on one thread: the same input then gives the same bits.

open3d's thread count is one global setting, and the app calls open3d from several Python threads
(the prediction worker, the evaluation job). So the blocks are counted: the first to enter saves
the setting, the last to leave restores it, and no block can restore a value another one set.
The price of one global setting: while a block is open, open3d calls in other Python threads run
on one thread too (slower, never different).
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

_lock = threading.Lock()
_inside = 0
_saved: int | None = None


@contextmanager
def single_threaded():
    """open3d's calls inside the block run on one thread; the setting comes back after the last
    such block (in any Python thread) ends."""
    import open3d as o3d

    global _inside, _saved
    with _lock:
        if _inside == 0:
            _saved = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(1)
        _inside += 1
    try:
        yield
    finally:
        with _lock:
            _inside -= 1
            if _inside == 0:
                o3d.utility.set_max_threads(_saved)
