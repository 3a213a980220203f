"""Where results of background work reach a panel: one thread per panel that applies them in order.

Why: a ``Future``'s done-callbacks run on the thread that finishes it, a pool worker. A callback
that takes a panel's lock there stalls the worker until the lock is free; if the panel holds
that lock while it waits for the same worker (or the worker is shared by every tab), nothing
moves again. So workers never take a panel lock: they post to the panel's Applier, whose thread
takes it. Rule for callers: never wait for the applier (``flush``) while holding a lock that
applied work takes.
"""

from __future__ import annotations

import queue
import threading
import traceback
from concurrent.futures import Future
from typing import Callable

_STOP = object()


class Applier:
    """Runs posted callables one at a time, in order, on its own daemon thread."""

    def __init__(self, name: str) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def post(self, fn: Callable[..., object], *args) -> None:
        """Run ``fn(*args)`` on the applier thread soon; returns at once (dropped once closed)."""
        if not self._closed:
            self._queue.put((fn, args))

    def on_done(self, fn: Callable[[Future], object]) -> Callable[[Future], None]:
        """A done-callback for ``future.add_done_callback`` that hands the future to ``fn`` here."""
        return lambda future: self.post(fn, future)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything posted so far has run (tests, shutdown). False on timeout."""
        done = threading.Event()
        self.post(done.set)
        return done.wait(timeout)

    def close(self) -> None:
        self._closed = True
        self._queue.put(_STOP)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            fn, args = item
            try:
                fn(*args)
            except Exception:  # one failed update must not stop the ones after it
                traceback.print_exc()
