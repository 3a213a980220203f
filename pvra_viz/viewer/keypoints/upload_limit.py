"""Refuse an upload that is too large while it arrives, before viser buffers it in memory.

viser 1.1 assembles an upload in memory (the browser sends 512 KiB parts after a
``FileTransferStartUpload`` message that declares the size) and only then calls ``on_upload``:
a size check there comes after the whole file was held (a 256 MiB upload grew the server by
519 MB). viser has no option for a limit, so this registers two more message handlers on the
client's connection, run after viser's own (handlers run in registration order, on the event
loop): one drops the transfer as soon as its start declares more than the limit, the other as
soon as the parts received pass it (a client that declared less than it sends). A dropped
transfer's later parts find no state and are discarded by viser as they arrive, so at most one
part beyond the limit is ever held. The browser's progress toast is closed with a final ack and
the refusal is reported through ``on_refused`` (on a worker thread: it may notify the tab).

These are viser internals (``_websock_interface``, ``_current_file_upload_states``, the message
classes); :func:`limit_upload_size` returns False where they are missing (another viser), and
the caller's own size check after the upload is then the only one.
"""

from __future__ import annotations

import sys
import threading
from typing import Callable


def limit_upload_size(client, button, max_bytes: int, on_refused: Callable[[str, int], None]) -> bool:
    """Refuse uploads to ``button`` (a viser upload button of ``client``) larger than ``max_bytes``
    while they arrive; ``on_refused(file_name, size_bytes)`` is called once per refused upload.
    Returns False (nothing installed) if this viser does not expose what it needs."""
    try:
        from viser import _messages as messages

        gui = client.gui
        interface = gui._websock_interface
        states = gui._current_file_upload_states
        button_uuid = button._impl.uuid
        start_cls, part_cls, ack_cls = (messages.FileTransferStartUpload, messages.FileTransferPart,
                                        messages.FileTransferPartAck)
        register = interface.register_handler
    except (AttributeError, ImportError) as e:
        print(f"[pvra-viz] uploads are checked for size only once received (this viser has no {e})",
              file=sys.stderr, flush=True)
        return False

    def refuse(transfer_uuid: str, size: int) -> None:
        state = states.pop(transfer_uuid, None)
        if state is None:
            return
        try:  # the browser's progress toast waits for an ack that says everything arrived
            interface.queue_message(ack_cls(source_component_uuid=button_uuid, transfer_uuid=transfer_uuid,
                                            transferred_bytes=int(state.get("total_bytes", size)),
                                            total_bytes=int(state.get("total_bytes", size))))
        except Exception as e:  # the tab closed: nothing to tell it
            print(f"[pvra-viz] upload refusal not acknowledged: {e}", file=sys.stderr, flush=True)
        name = str(state.get("filename", "upload"))
        threading.Thread(target=on_refused, args=(name, int(size)), name="upload-refused", daemon=True).start()

    def on_start(_client_id, message) -> None:
        if message.source_component_uuid == button_uuid and int(message.size_bytes) > max_bytes:
            refuse(message.transfer_uuid, int(message.size_bytes))

    def on_part(_client_id, message) -> None:
        if message.source_component_uuid != button_uuid:
            return
        state = states.get(message.transfer_uuid)
        if state is not None and int(state.get("transferred_bytes", 0)) > max_bytes:
            refuse(message.transfer_uuid, int(state["transferred_bytes"]))

    register(start_cls, on_start)
    register(part_cls, on_part)
    return True
