"""Every value a browser sends for a GUI input is checked on the server before any handler sees it.

viser 1.1.1 enforces nothing a GUI element was created with: a ``GuiUpdateMessage`` may set a
number to 30,000,000 past its ``max``, pick a dropdown option that does not exist, send text into
a number (viser's cast then raises inside its event-loop task), or set a prop other than ``value``
(``max`` itself, ``options``, ``disabled``). A page's own controls never send such messages, but
any program on loopback can. So each tab's GUI goes through :func:`install`: the handler viser
registered for ``GuiUpdateMessage`` is replaced by one that first asks :func:`refusal` and, when
the update is refused, tells that tab why (the message a typed value out of range gets), puts
the value it showed back to the server's, and drops the update; the handlers run only on values
inside the bounds, options and types the element has on the server.
"""

from __future__ import annotations

import math
from typing import Callable

import viser
from viser import _messages

MAX_TEXT_CHARS = 10_000  # a path, a note: far longer than anything typed, far shorter than a flood


class SeamChangedError(RuntimeError):
    """viser no longer handles GUI updates through the method this module wraps."""


def _number(value, integer: bool) -> float | int | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    if integer and value != int(value):
        return None
    return value


def _format(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "..."


def _range_text(lo, hi) -> str:
    return f"{'-inf' if lo is None else format(lo, 'g')} .. {'inf' if hi is None else format(hi, 'g')}"


def value_refusal(handle, value) -> str | None:
    """Why ``value`` is not one ``handle`` accepts (its type, bounds and options now), or None."""
    label = getattr(handle, "label", "a control")
    if isinstance(handle, (viser.GuiNumberHandle, viser.GuiSliderHandle)):
        integer = isinstance(handle.value, int) and not isinstance(handle.value, bool)
        number = _number(value, integer)
        if number is None:
            return f"{label}: {_format(value)} is not {'a whole number' if integer else 'a number'}"
        lo, hi = handle.min, handle.max
        if (lo is not None and number < lo) or (hi is not None and number > hi):
            return f"{label}: {_format(value)} is outside {_range_text(lo, hi)}"
        return None
    if isinstance(handle, (viser.GuiVector2Handle, viser.GuiVector3Handle)):
        n = len(handle.value)
        if not isinstance(value, (list, tuple)) or len(value) != n or any(_number(v, False) is None for v in value):
            return f"{label}: {_format(value)} is not {n} numbers"
        lo, hi = handle.min, handle.max
        for i, v in enumerate(value):
            if (lo is not None and v < lo[i]) or (hi is not None and v > hi[i]):
                return f"{label}: {_format(value)} is outside its bounds"
        return None
    if isinstance(handle, (viser.GuiDropdownHandle, viser.GuiButtonGroupHandle)):
        if not isinstance(value, str) or value not in handle.options:
            return f"{label}: {_format(value)} is not one of its options"
        return None
    if isinstance(handle, (viser.GuiCheckboxHandle, viser.GuiButtonHandle)):
        if not isinstance(value, bool):
            return f"{label}: {_format(value)} is not true or false"
        return None
    if isinstance(handle, viser.GuiTextHandle):
        if not isinstance(value, str):
            return f"{label}: {_format(value)} is not text"
        if len(value) > MAX_TEXT_CHARS:
            return f"{label}: {len(value):,} characters, more than {MAX_TEXT_CHARS:,}"
        if "\x00" in value:
            return f"{label}: the text holds a NUL character"
        return None
    # Anything else the app made (upload buttons send their own messages, not this one) takes no
    # value from a browser.
    return f"{label}: takes no value from the browser"


def refusal(handle, updates: dict) -> tuple[str | None, bool]:
    """(why the update is refused or None, whether to tell the tab). Only ``value`` may be set by a
    browser; a disabled or hidden input takes nothing (a click that raced the server's disabling
    it: refused quietly)."""
    if set(updates) != {"value"}:
        return f"{getattr(handle, 'label', 'a control')}: a browser may set only its value", True
    if getattr(handle, "disabled", False) or not getattr(handle, "visible", True):
        return f"{getattr(handle, 'label', 'a control')} is disabled", False
    reason = value_refusal(handle, updates["value"])
    return reason, reason is not None


def install(gui: viser.GuiApi, tell: Callable[[str], None]) -> None:
    """Check every GUI update this GuiApi receives; ``tell(message)`` reports a refusal to its tab."""
    interface = gui._websock_interface
    original = gui._handle_gui_updates
    handlers = interface._incoming_handlers.get(_messages.GuiUpdateMessage, [])
    if original not in handlers:
        raise SeamChangedError(
            f"viser {viser.__version__} no longer handles GuiUpdateMessage with GuiApi._handle_gui_updates: "
            "pvra-viz cannot check the values a browser sends (pvra_viz/viewer/gui_checks.py needs updating)")

    async def checked(client_id, message: _messages.GuiUpdateMessage) -> None:
        handle = gui._gui_input_handle_from_uuid.get(message.uuid)
        if handle is None:
            return  # viser ignores an unknown element too
        updates = message.updates if isinstance(message.updates, dict) else {None: message.updates}
        reason, say = refusal(handle, updates)
        if reason is None:
            await original(client_id, message)
            return
        print(f"[pvra-viz] refused a GUI value: {reason}", flush=True)
        # The tab shows the value it sent: put the server's back.
        interface.queue_message(_messages.GuiUpdateMessage(message.uuid, {"value": handle._impl.value}))
        if say:
            try:
                tell(reason)
            except Exception:  # a tab that went away meanwhile
                pass

    interface.unregister_handler(_messages.GuiUpdateMessage, original)
    interface.register_handler(_messages.GuiUpdateMessage, checked)
