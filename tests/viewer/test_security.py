"""Issue 15.1: another site's page cannot drive the app, nothing a browser sends imports code,
beyond loopback every request needs the token, and a browser writes only inside the app's folders.

Handshakes are real: the ``websockets`` client with the Origin header a browser would send, and
plain HTTP requests with the headers a rebinding or foreign page would send.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import msgspec
import pytest
import viser
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from pvra_viz.kits.demo import demo_kit
from pvra_viz.viewer.app import ViewerApp
from pvra_viz.viewer.security import SeamChangedError, WriteRefused, WriteRoots

SUBPROTOCOL = f"viser-v{viser.__version__}"

# A plugin whose import leaves a mark: if the mark appears, the server ran code a browser named.
EVIL_PLUGIN = """
from pathlib import Path
Path({mark!r}).write_text("imported")
def factory():
    raise SystemExit("must never be called")
"""


@pytest.fixture
def make_app(tmp_path):
    apps = []

    def make(**options):
        options.setdefault("annotations_root", tmp_path / "annotations")
        options.setdefault("evaluations_root", tmp_path / "evaluations")
        app = ViewerApp(demo_kit(), port=0, **{"host": "127.0.0.1", **options})
        apps.append(app)
        return app

    yield make
    for app in apps:
        app.stop()


def _handshake(url: str, origin: str | None, **kw) -> str:
    """'accepted (first message N bytes)' or 'refused HTTP <status>'."""
    try:
        with connect(url, origin=origin, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=20, **kw) as ws:
            message = ws.recv(timeout=20)
            return f"accepted ({len(message)} bytes)"
    except InvalidStatus as e:
        return f"refused HTTP {e.response.status_code}"


def _get(port: int, path: str = "/", headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


@contextlib.contextmanager
def _tab(app):
    """A real ClientSession: a same-origin websocket that reads what the server sends."""
    before = set(app.sessions)
    ws = connect(f"ws://127.0.0.1:{app.port}", origin=f"http://127.0.0.1:{app.port}", subprotocols=[SUBPROTOCOL],
                 max_size=None, open_timeout=30)

    def drain():
        with contextlib.suppress(ConnectionClosed, OSError):
            while True:
                ws.recv()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    # viser counts a client as connected at its first camera message (a browser sends one at once).
    ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 1.0), "fov": 0.8,
        "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
        "up_direction": (0.0, 0.0, 1.0)}))
    try:
        deadline = time.monotonic() + 60
        while not set(app.sessions) - before:
            assert time.monotonic() < deadline, "no session for the websocket"
            time.sleep(0.02)
        yield app.sessions[(set(app.sessions) - before).pop()]
    finally:
        ws.close()
        reader.join(timeout=10)


def _notifications(session, monkeypatch) -> list[tuple[str, str, bool]]:
    seen: list[tuple[str, str, bool]] = []
    original = session.notify
    monkeypatch.setattr(session, "notify", lambda t, b, error=False: (seen.append((t, b, error)), original(t, b, error)))
    return seen


# -- Origin ------------------------------------------------------------------------------------


def test_a_foreign_origin_is_refused_before_any_message_and_the_apps_own_is_served(make_app):
    app = make_app()
    url = f"ws://127.0.0.1:{app.port}"
    assert _handshake(url, "http://evil.example") == "refused HTTP 403"
    assert _handshake(url, f"http://evil.example:{app.port}") == "refused HTTP 403"
    assert _handshake(url, "null") == "refused HTTP 403"  # a sandboxed iframe or a file:// page
    assert app.sessions == {}  # no session was ever built for them: nothing was sent
    for own in (f"http://127.0.0.1:{app.port}", f"http://localhost:{app.port}"):
        assert _handshake(url, own).startswith("accepted")
    # A program (no Origin header: not a browser page) on loopback is let in, as before.
    assert _handshake(url, None).startswith("accepted")


def test_a_dns_rebinding_page_and_a_foreign_fetch_get_no_page(make_app):
    app = make_app()
    status, _, body = _get(app.port, "/", {"Host": f"evil.example:{app.port}"})
    assert status == 403 and b"Host" in body
    status, _, _ = _get(app.port, "/", {"Origin": "http://evil.example"})
    assert status == 403
    status, _, body = _get(app.port, "/")  # the app's own page, as a browser loads it
    assert status == 200 and b"<html" in body.lower()


def test_the_guard_sits_in_viser_and_a_changed_viser_refuses_to_start(make_app, monkeypatch):
    """The seam: viser starts its websockets server through websockets.asyncio.server.serve. If a
    viser version stops doing so, the app must not start unguarded."""
    app = make_app()
    assert app.guard.hooked and app.guard.port == app.port

    import websockets
    import viser.infra._infra as infra

    class Unhookable:  # viser reaching serve by another path than the module attribute we wrap
        def __init__(self):
            self.asyncio = SimpleNamespace(server=SimpleNamespace(serve=websockets.asyncio.server.serve))

        def __getattr__(self, name):
            return getattr(websockets, name)

    monkeypatch.setattr(infra, "websockets", Unhookable())
    with pytest.raises(SeamChangedError, match="cannot check the Origin"):
        make_app()


# -- token -------------------------------------------------------------------------------------


def test_beyond_loopback_a_token_is_made_and_printed_in_the_url(make_app):
    app = make_app(host="0.0.0.0")
    assert app.token and len(app.token) >= 32
    assert app.open_url == f"http://localhost:{app.port}/?token={app.token}"
    status, _, body = _get(app.port, "/", {"Host": f"192.0.2.7:{app.port}"})
    assert status == 403 and b"token" in body


def test_with_a_token_every_request_and_websocket_needs_it(make_app):
    app = make_app(token="s3cret-token-for-tests")
    port, url = app.port, f"ws://127.0.0.1:{app.port}"
    own = f"http://127.0.0.1:{port}"
    assert _get(port, "/")[0] == 403
    assert _get(port, "/?token=wrong-token-123")[0] == 403
    assert _handshake(url, own) == "refused HTTP 403"
    assert _handshake(url, None) == "refused HTTP 403"  # a program needs it too
    status, headers, body = _get(port, "/?token=s3cret-token-for-tests")
    assert status == 200 and b"<html" in body.lower()
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"pvra_viz_token_{port}=s3cret-token-for-tests;") and "HttpOnly" in cookie
    assert "SameSite=Strict" in cookie
    # viser's client opens its websocket without the query string: the cookie carries the token.
    cookie_header = cookie.split(";")[0]
    assert _handshake(url, own, additional_headers={"Cookie": cookie_header}).startswith("accepted")
    assert _handshake(f"{url}/?token=s3cret-token-for-tests", None).startswith("accepted")
    # With the token, a foreign page is still refused (a page that learned the token by other means).
    assert _handshake(url, "http://evil.example", additional_headers={"Cookie": cookie_header}) == "refused HTTP 403"


def test_a_token_that_cannot_travel_in_a_url_is_refused(make_app):
    with pytest.raises(ValueError, match="--token"):
        make_app(token="a b;c")


# -- code --------------------------------------------------------------------------------------


@pytest.fixture
def evil_plugin(tmp_path, monkeypatch):
    mark = tmp_path / "imported.txt"
    (tmp_path / "evil_plugin_15.py").write_text(EVIL_PLUGIN.format(mark=str(mark)))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield SimpleNamespace(spec="evil_plugin_15:factory", mark=mark)
    sys.modules.pop("evil_plugin_15", None)


def test_nothing_typed_in_the_method_field_imports_code(make_app, evil_plugin, monkeypatch):
    """The Dataset view's Method field with a module:factory (the issue typed os:getpid; os:abort killed the
    server): refused with a message naming --model, nothing imported."""
    app = make_app()
    with _tab(app) as session:
        seen = _notifications(session, monkeypatch)
        panel = session.panels["Dataset"].predictions
        for text in (evil_plugin.spec, f"x={evil_plugin.spec}", "os:getpid"):
            panel.method_path.value = text
            panel.load_button.value = True  # the Load method button's click
        assert not evil_plugin.mark.exists()
        assert app.methods.methods() == []
        errors = [b for t, b, e in seen if e and t == "Cannot load method"]
        assert len(errors) == 3 and all("--model package.module:factory" in b for b in errors), seen


def test_a_report_json_never_names_code_that_a_click_imports(make_app, evil_plugin):
    """The Failures view loads a row's method from report.json's spec: a plugin spec there is
    refused; so is one typed in the Evaluation view's More methods."""
    from pvra_viz.metrics.evaluate import evaluate
    from pvra_viz.predictors.method_types import MethodError
    from pvra_viz.viewer.prediction_methods import MethodLoadError

    app = make_app()
    with pytest.raises(MethodLoadError, match="--model"):
        app.methods.load("predictions", f"mine={evil_plugin.spec}")  # what failures_panel._show_method does
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.datasets import open_dataset

    with pytest.raises(MethodError, match="only from the command line"):
        evaluate(open_dataset(demo_dataset_path(), kit=demo_kit()), [f"mine={evil_plugin.spec}"], limit=1)
    assert not evil_plugin.mark.exists()


def test_the_command_line_still_loads_a_plugin(make_app):
    from pvra_viz.commands.app import load_methods

    app = make_app()
    load_methods(app, [("model", "tests.viewer.perturbed_predictor:make")], None, default_demo=False)
    assert [m.name for m in app.methods.methods()] == ["make"]


# -- where a browser can write -------------------------------------------------------------------


def test_write_roots_follow_dotdot_and_symlinks(tmp_path):
    root = tmp_path / "evaluations"
    (root / "ok").mkdir(parents=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    os.symlink(outside, root / "link")
    roots = WriteRoots([root, tmp_path / "annotations"])
    assert roots.check(root / "ok" / "new", "Output folder") == (root / "ok" / "new").resolve()
    for bad in (outside / "x", root / ".." / "elsewhere", root / "link" / "x", Path("/etc/pvra")):
        with pytest.raises(WriteRefused) as e:
            roots.check(bad, "Output folder")
        assert str(root.resolve()) in str(e.value) and str((tmp_path / "annotations").resolve()) in str(e.value)


def test_the_evaluation_view_writes_only_inside_the_evaluations_folder(make_app, tmp_path, monkeypatch):
    app = make_app(data="demo")
    target = tmp_path / "not_allowed" / "deep" / "out"
    with _tab(app) as session:
        seen = _notifications(session, monkeypatch)
        panel = session.panels["Evaluation"]
        for typed in (str(target), "../escape", str(tmp_path / "evaluations" / "link" / "x")):
            if typed.endswith("link/x"):  # a symlink inside the folder that leads out of it
                (tmp_path / "evaluations").mkdir(exist_ok=True)
                os.symlink(tmp_path, tmp_path / "evaluations" / "link")
            panel.out_text.value = typed
            assert panel.start() is False
        refusals = [b for t, b, e in seen if e and t == "Cannot evaluate"]
        assert len(refusals) == 3 and all(str((tmp_path / "evaluations").resolve()) in b for b in refusals), seen
        assert not (tmp_path / "not_allowed").exists() and not (tmp_path / "escape").exists()
        # Inside the folder it runs (relative paths are inside it).
        panel.out_text.value = "mine"
        panel.limit.value = 1
        assert panel.start() is True
        panel._thread.join(timeout=300)
        assert (tmp_path / "evaluations" / "mine" / "report.json").is_file()


def test_tags_are_not_written_into_an_evaluation_folder_typed_in_a_browser(make_app, tmp_path, monkeypatch):
    """The Failures view opens (reads) any evaluation folder, but writes triage.json only in the
    app's folders (the evaluations folder, or the --evaluation DIR it was started with)."""
    from pvra_viz.metrics.evaluate import evaluate
    from pvra_viz.metrics.report import write_report
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.datasets import open_dataset

    dataset = open_dataset(demo_dataset_path(), kit=demo_kit())
    foreign = tmp_path / "someone_elses_eval"
    write_report(evaluate(dataset, ["gt"], limit=2), foreign)
    app = make_app()
    with _tab(app) as session:
        seen = _notifications(session, monkeypatch)
        panel = session.panels["Failures"]
        assert panel.open_folder(str(foreign))
        panel.click_row(0)
        panel.toggle_tag("occluded")
        assert panel.save_notes("occluded", "a note") is False
        assert not (foreign / "triage.json").exists()
        assert [t for t, b, e in seen if e and str((tmp_path / "evaluations").resolve()) in b] == ["Cannot save"] * 2
    given = make_app(evaluation_dir=foreign)  # from the command line: the user chose that folder
    with _tab(given) as session:
        panel = session.panels["Failures"]
        assert panel.open_folder(str(foreign))
        panel.click_row(0)
        assert panel.save_notes("occluded", "a note") is True
        assert (foreign / "triage.json").is_file()


def test_a_hand_edit_that_broke_triage_json_leaves_the_failures_view_working(make_app, tmp_path, monkeypatch):
    """triage.json is meant for hand edits; a stray comma made every row click, filter and re-open
    raise. The view now opens and walks the rows, says the file was not read, and refuses to save
    over it."""
    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.metrics.evaluate import evaluate
    from pvra_viz.metrics.report import write_report

    folder = tmp_path / "evaluations" / "mine"
    write_report(evaluate(open_dataset(demo_dataset_path(), kit=demo_kit()), ["gt"], limit=2), folder)
    (folder / "triage.json").write_text('{"version": 1, "samples": {"stage_1/0": {"tags": ["x"],}}}')
    app = make_app()
    with _tab(app) as session:
        seen = _notifications(session, monkeypatch)
        panel = session.panels["Failures"]
        assert panel.open_folder(str(folder))
        assert "Tags and notes not read" in panel.eval_info.content and "triage.json" in panel.eval_info.content
        panel.click_row(0)
        panel.click_row(1)
        assert panel.selected is not None
        assert panel.save_notes("occluded", "a note") is False
        assert any(t == "Cannot save" and "mend the file" in b for t, b, e in seen), seen
        assert (folder / "triage.json").read_text().endswith('["x"],}}}')


def test_the_command_line_prints_the_url_with_its_token_beyond_loopback(tmp_path):
    """``python app.py --host 0.0.0.0``: the printed URL carries a token; without it, 403."""
    import re
    import subprocess

    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "app.py", "--host", "0.0.0.0", "--port", "0", "--data", str(tmp_path / "none"),
                             "--annotations", str(tmp_path / "annotations")], cwd=repo, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"open (http://localhost:(\d+)/\?token=([\w-]+)) in a browser", line)
            if m:
                break
        assert m, "".join(lines)
        port, token = int(m.group(2)), m.group(3)
        assert len(token) >= 32
        assert _get(port, "/")[0] == 403
        assert _get(port, f"/?token={token}")[0] == 200
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        assert "anyone who can reach this machine and has the URL" in proc.stderr.read()
