"""Issue 27.2 at the protocol: a client on loopback sends out-of-range, wrong-type and unknown-option
values (and props other than ``value``) for every input of every view; the server keeps every
element as it was, tells the tab, stays within its memory, and every tab still answers."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import viser

from pvra_viz.kits.catalog import load_kit
from pvra_viz.viewer.app import ViewerApp
from pvra_viz.viewer.gui_checks import MAX_TEXT_CHARS, value_refusal
from tests.viewer.headless_tab import headless_socket_tab, headless_tab

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 120


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "demo_tiny"
    subprocess.run([sys.executable, "-m", "pvra_viz.cli", "synth", "--kit", "demo", "--out", str(out),
                    "--views-per-step", "2", "--width", "96", "--height", "72", "--seed", "3", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    return out


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def hostile_values(handle) -> list:
    """Values the element must refuse: past its bounds, of the wrong type, not among its options."""
    wrong_types = ["abc", None, [1, 2], {"a": 1}]
    if isinstance(handle, (viser.GuiNumberHandle, viser.GuiSliderHandle)):
        hi = handle.max if handle.max is not None else 1e9
        lo = handle.min if handle.min is not None else -1e9
        return [hi + 30_000_000, lo - 30_000_000, float("nan"), float("inf"), True, *wrong_types]
    if isinstance(handle, (viser.GuiVector2Handle, viser.GuiVector3Handle)):
        return [[1.0], [1.0, 2.0, 3.0, 4.0], ["a", "b", "c"], *wrong_types]
    if isinstance(handle, (viser.GuiDropdownHandle, viser.GuiButtonGroupHandle)):
        return ["no such option <img src=x onerror=alert(1)>", 5, *wrong_types]
    if isinstance(handle, (viser.GuiCheckboxHandle, viser.GuiButtonHandle)):
        return ["yes", 1, *wrong_types]
    if isinstance(handle, viser.GuiTextHandle):
        return ["x" * (MAX_TEXT_CHARS + 1), "/tmp/a\x00b", 5, *wrong_types[1:]]
    return []


def snapshot(handle) -> tuple:
    return (handle.value, getattr(handle, "min", None), getattr(handle, "max", None),
            tuple(getattr(handle, "options", ()) or ()), getattr(handle, "disabled", False))


def test_every_input_of_every_view_refuses_what_it_was_not_made_for(tiny_dataset, tmp_path):
    # Its own annotations folder: a click that got through would write keypoints there, never in the repo's.
    app = ViewerApp(load_kit("demo"), port=0, data=str(tiny_dataset), annotations_root=tmp_path / "annotations",
                    evaluations_root=tmp_path / "evaluations")
    try:
        with headless_socket_tab(app) as (session, send):
            told: list[str] = []
            real_notify = session.notify
            session.notify = lambda title, body, error=False: (told.append(body), real_notify(title, body, error))
            gui = session.client.gui
            time.sleep(1.0)  # the views build their elements at once; the dataset opens in the background
            handles = {uuid: h for uuid, h in gui._gui_input_handle_from_uuid.items()
                       if not isinstance(h, viser.GuiUploadButtonHandle)}
            kinds = {type(h).__name__ for h in handles.values()}
            assert {"GuiNumberHandle", "GuiSliderHandle", "GuiDropdownHandle", "GuiTextHandle",
                    "GuiCheckboxHandle", "GuiButtonHandle", "GuiVector3Handle"} <= kinds
            unbounded = [h.label for h in handles.values() if isinstance(h, (viser.GuiNumberHandle, viser.GuiSliderHandle))
                         and (h.min is None or h.max is None)]
            assert not unbounded, f"numbers the server cannot bound: {unbounded}"
            before_state = {uuid: snapshot(h) for uuid, h in handles.items()}
            before_mb = rss_mb()
            sent = 0
            for uuid, handle in handles.items():
                for value in hostile_values(handle):
                    send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})
                    sent += 1
                # A browser may set only the value: never the bounds or options themselves.
                send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"max": 1e12, "options": ["x"], "disabled": False}})
                sent += 1
            # The repro of the issue: Surface samples far past its max, then a click on FPS.
            samples = session.panels["Keypoints"].n_samples
            fps = next(h for h in handles.values() if isinstance(h, viser.GuiButtonHandle) and h.label == "FPS: all keypoints")
            send({"type": "GuiUpdateMessage", "uuid": samples._impl.uuid, "updates": {"value": 30_000_000}})
            # A legitimate value still goes through, after everything above (messages of one tab
            # are handled in order): the sign that the flood was handled.
            opacity = session.panels["Keypoints"].opacity
            send({"type": "GuiUpdateMessage", "uuid": opacity._impl.uuid, "updates": {"value": 0.5}})
            deadline = time.monotonic() + WAIT_S
            while opacity.value != 0.5:
                assert time.monotonic() < deadline, "the tab stopped answering after the flood"
                time.sleep(0.05)
            send({"type": "GuiUpdateMessage", "uuid": fps._impl.uuid, "updates": {"value": True}})
            time.sleep(1.0)

            changed = [(h.label, before_state[u], snapshot(h)) for u, h in handles.items()
                       if snapshot(h) != before_state[u] and h is not opacity and h is not fps]
            # The app itself may move a slider's range once the dataset is open (not a browser's doing):
            changed = [c for c in changed if c[0] not in ("Assembly step", "Sample", "Recent", "Steps")]
            assert not changed, changed
            assert samples.value == 30000  # as the panel made it
            assert rss_mb() - before_mb < 300, f"{sent} refused messages grew the server by {rss_mb() - before_mb:.0f} MB"
            assert any("Surface samples: 30000000 is outside 100 .. 1e+06" in t for t in told), told[:5]
            assert any("is not one of its options" in t for t in told)
            assert any("is not a number" in t or "is not a whole number" in t for t in told)
            assert any("may set only its value" in t for t in told)
            # Another tab opens and gets its whole GUI.
            with headless_tab(app) as other:
                assert len(other.client.gui._gui_input_handle_from_uuid) == len(gui._gui_input_handle_from_uuid)
    finally:
        app.stop()



def test_the_rules_name_the_control_and_the_bound():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        n = server.gui.add_number("Seed", initial_value=0, min=0, max=10, step=1)
        f = server.gui.add_slider("Opacity", min=0.1, max=1.0, step=0.05, initial_value=1.0)
        d = server.gui.add_dropdown("Colour", ["role", "rgb"], initial_value="role")
        t = server.gui.add_text("Folder", "")
        assert value_refusal(n, 11) == "Seed: 11 is outside 0 .. 10"
        assert value_refusal(n, 2.5) == "Seed: 2.5 is not a whole number"
        assert value_refusal(n, 3) is None and value_refusal(n, 3.0) is None
        assert value_refusal(f, "abc") == "Opacity: 'abc' is not a number"
        assert value_refusal(f, 0.5) is None and value_refusal(f, 1) is None
        assert value_refusal(d, "depth") == "Colour: 'depth' is not one of its options"
        assert value_refusal(t, "a\x00b") == "Folder: the text holds a NUL character"
        assert value_refusal(t, "/tmp/ok") is None
    finally:
        server.stop()
