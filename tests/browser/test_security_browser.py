"""Issue 15.1 in a real browser: a page of another origin (served on another local port) cannot
connect to the app, the app's own page works; with a token (--host beyond loopback) the page
without it gets 403 and the URL with it shows the GUI; what a page types can neither import code
nor write outside the app's folders."""

from __future__ import annotations

import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

import pytest
import viser

from tests.browser.helpers import input_for, wait_until

T_MS = 60_000

# What the attacker's page runs: open viser's websocket, report what happened in the page.
ATTACK_PAGE = """<!doctype html><html><body><p id="state">connecting</p><script>
const ws = new WebSocket("ws://127.0.0.1:{port}", ["viser-v{version}"]);
let got = 0;
ws.binaryType = "arraybuffer";
ws.onopen = () => {{ document.getElementById("state").textContent = "open"; }};
ws.onmessage = () => {{ got += 1; document.getElementById("state").textContent = "open, messages " + got; }};
ws.onclose = (e) => {{ if (!got) document.getElementById("state").textContent = "closed " + e.code; }};
</script></body></html>"""


@pytest.fixture
def foreign_site(tmp_path):
    """An HTTP server on another local port: another origin, as any web page is."""
    servers = []

    def serve(html: str) -> str:
        (tmp_path / "site").mkdir(exist_ok=True)
        (tmp_path / "site" / "index.html").write_text(html)
        server = ThreadingHTTPServer(("127.0.0.1", 0), partial(SimpleHTTPRequestHandler, directory=str(tmp_path / "site")))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}/index.html"

    yield serve
    for server in servers:
        server.shutdown()
        server.server_close()


def _pick(page, label: str, option: str) -> None:
    page.get_by_label(label).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_a_page_of_another_origin_cannot_connect_and_the_apps_own_page_works(app_factory, open_page, browser,
                                                                               foreign_site):
    app = app_factory()
    context = browser.new_context()
    try:
        page = context.new_page()
        page.goto(foreign_site(ATTACK_PAGE.format(port=app.port, version=viser.__version__)))
        page.locator("#state").filter(has_text="closed").wait_for(timeout=T_MS)
        assert "open" not in page.locator("#state").inner_text()
        assert app.sessions == {}
    finally:
        context.close()
    # The app's own page: a session and its GUI.
    own, session = open_page(app)
    own.get_by_text("View", exact=True).first.wait_for(timeout=T_MS)
    assert session.client.client_id in app.sessions


def test_beyond_loopback_the_page_needs_the_token_and_then_shows_the_gui(app_factory, browser):
    app = app_factory(host="0.0.0.0")
    assert app.token
    context = browser.new_context()
    try:
        page = context.new_page()
        response = page.goto(f"http://127.0.0.1:{app.port}/")
        assert response.status == 403
        assert "token" in page.content()
        response = page.goto(f"http://127.0.0.1:{app.port}/?token={app.token}&fixedDpr=1")
        assert response.status == 200
        page.get_by_text("View", exact=True).first.wait_for(timeout=T_MS)
        wait_until(lambda: len(app.sessions) == 1, timeout_s=60, what="the tab's session")
        # A reload without the query string keeps working (the token went into a cookie).
        page.goto(f"http://127.0.0.1:{app.port}/")
        page.get_by_text("View", exact=True).first.wait_for(timeout=T_MS)
    finally:
        context.close()
    # Another browser profile without the token gets nothing (its websocket too).
    context = browser.new_context()
    try:
        page = context.new_page()
        assert page.goto(f"http://127.0.0.1:{app.port}/?token=not-the-token").status == 403
    finally:
        context.close()


def test_a_plugin_typed_in_the_page_is_refused_and_names_the_command_line_option(app_factory, open_page, small_dataset,
                                                                                 tmp_path, monkeypatch):
    mark = tmp_path / "imported.txt"
    (tmp_path / "evil_page_plugin.py").write_text(f"from pathlib import Path\nPath({str(mark)!r}).write_text('x')\n"
                                                  "def factory():\n    raise SystemExit('never')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    app = app_factory(data=small_dataset)
    page, session = open_page(app)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Dataset")
    wait_until(lambda: session.panels["Dataset"].dataset is not None, timeout_s=60, what="the dataset")
    input_for(page, "Method").fill("evil_page_plugin:factory")
    page.get_by_role("button", name="Load method").click()
    page.get_by_text("--model package.module:factory", exact=False).first.wait_for(timeout=T_MS)
    assert not mark.exists() and app.methods.methods() == []


def test_an_output_folder_outside_the_evaluations_folder_is_refused(app_factory, open_page, small_dataset, tmp_path):
    app = app_factory(data=small_dataset, evaluations_root=tmp_path / "evaluations")
    page, session = open_page(app)
    page.set_default_timeout(T_MS)
    _pick(page, "View", "Evaluation")
    panel = session.panels["Evaluation"]
    target = tmp_path / "elsewhere" / "made" / "by" / "a" / "page"
    input_for(page, "Output folder").fill(str(target))
    wait_until(lambda: panel.out_text.value == str(target), what="the typed folder")
    page.get_by_role("button", name="Run evaluation").click()
    page.get_by_text("outside the folders this app writes into", exact=False).first.wait_for(timeout=T_MS)
    page.get_by_text(str((tmp_path / "evaluations").resolve()), exact=False).first.wait_for(timeout=T_MS)
    assert not (tmp_path / "elsewhere").exists() and not panel.running
