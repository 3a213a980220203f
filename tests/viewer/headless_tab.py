"""A browser tab without a browser: a websocket client that speaks viser's subprotocol, so the app
builds a real ClientSession (real GUI handles, real panels) that a test drives from Python.

Setting ``handle.value`` from Python fires its callbacks in the caller's thread (see
../shared/notes/viser.md), which is how a test presses buttons here. Nothing is drawn.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Iterator

import msgspec.msgpack
import viser
from viser import _messages
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect


@contextlib.contextmanager
def headless_tab(app, timeout_s: float = 60.0) -> Iterator[object]:
    """The ClientSession of a new websocket connection to ``app``, closed on exit."""
    with headless_socket_tab(app, timeout_s) as (session, _send):
        yield session


@contextlib.contextmanager
def headless_socket_tab(app, timeout_s: float = 60.0):
    """(ClientSession, send): ``send(message)`` puts a viser message on the wire as this tab, as a
    page (or any program on loopback) can."""
    before = set(app.sessions)
    port = app.server.get_port()
    ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                 origin=f"http://127.0.0.1:{port}", max_size=None, open_timeout=timeout_s)

    def drain() -> None:  # read what the server sends, as a browser would, so nothing backs up
        try:
            while True:
                ws.recv()
        except (ConnectionClosed, OSError):
            pass

    # viser counts a client as connected once it has sent its camera, as a browser does at once.
    camera = _messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -1.0), fov=1.0,
                                           near=0.01, far=100.0, image_height=600, image_width=800,
                                           look_at=(0.0, 0.0, 0.0), up_direction=(0.0, -1.0, 0.0))
    ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
    reader = threading.Thread(target=drain, name="headless-tab-reader", daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not (set(app.sessions) - before):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no client session appeared for port {port} within {timeout_s} s")
            time.sleep(0.02)
        def send(message) -> None:  # a viser Message, or the raw dict a hostile client may put on the wire
            ws.send(msgspec.msgpack.encode(message if isinstance(message, dict) else message.as_serializable_dict()))

        yield app.sessions[(set(app.sessions) - before).pop()], send
    finally:
        ws.close()
        reader.join(timeout=10)
