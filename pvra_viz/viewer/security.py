"""Who may talk to the app, and where a browser may make it write.

Browsers apply no same-origin rule to websockets: any page open in the user's browser can
connect to ``ws://127.0.0.1:PORT`` and drive the GUI. So every HTTP request and websocket
handshake passes :class:`RequestGuard` first:

- an ``Origin`` header that is not the app's own (``http://127.0.0.1:PORT``,
  ``http://localhost:PORT``, ``http://[::1]:PORT``, the ``--host`` name) is refused with 403
  before the handshake completes, so no message is ever sent to that page;
- on loopback the ``Host`` header must name loopback or ``--host`` too (a DNS-rebinding page
  has its own name there);
- with a token (always when the app listens beyond loopback; ``--token`` anywhere), a request
  must carry it: ``?token=...`` in the URL (the page load then sets an HttpOnly SameSite cookie,
  which the browser sends with the websocket handshake that viser's client opens without the
  query string) or that cookie. A request without ``Origin`` (a program, not a browser page) is
  judged by the token alone.

viser 1.1 has no option for any of this. The hook is the ``process_request`` argument of
``websockets.asyncio.server.serve``, which viser calls (with its own ``process_request``, the
HTTP file server of its client) from its server thread while ``ViserServer()`` is constructed.
:func:`start_guarded_server` wraps that one call and refuses to start if viser no longer goes
through it (:class:`SeamChangedError`), so a viser upgrade can never silently drop the guard.

:class:`WriteRoots` is the other half: the folders a browser may make the app write into.
"""

from __future__ import annotations

import http
import inspect
import ipaddress
import re
import secrets
import threading
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Iterable
from urllib.parse import parse_qs, urlsplit

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
TOKEN_PARAM = "token"
_TOKEN_RE = re.compile(r"[A-Za-z0-9._~-]{8,128}")


class SeamChangedError(RuntimeError):
    """viser no longer starts its server through the call the guard hooks."""


class WriteRefused(ValueError):
    """A path typed in a browser that is outside the folders the app may write."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost': only this machine can connect."""
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_token(token: str) -> str:
    """``token`` if it can travel in a URL and a cookie unchanged, else ValueError."""
    if not _TOKEN_RE.fullmatch(token):
        raise ValueError("--token: use 8 to 128 letters, digits, '.', '_', '~' or '-'")
    return token


def new_token() -> str:
    return secrets.token_urlsafe(32)


def _host_name(host: str) -> str:
    """A host as it appears in a URL (IPv6 in brackets), lower case."""
    host = host.lower()
    return f"[{host.strip('[]')}]" if ":" in host.strip("[]") else host


class RequestGuard:
    """Decides, for each HTTP request and websocket handshake, whether it may go on.

    ``port`` is set once the server is bound (until then everything is refused)."""

    def __init__(self, host: str, token: str | None = None) -> None:
        self.host = host
        self.token = token
        self.port: int | None = None
        self.hooked = False  # set when the guard sits in front of viser's server

    @property
    def cookie_name(self) -> str:
        # Cookies are per host, not per port: two apps on one machine must not share one.
        return f"pvra_viz_token_{self.port}"

    def own_hosts(self) -> list[str]:
        """host:port forms under which a browser reaches this app."""
        names = list(LOOPBACK_NAMES)
        if self.host not in WILDCARD_HOSTS:
            name = _host_name(self.host)
            if name not in names:
                names.append(name)
        return [f"{n}:{self.port}" for n in names]

    def allowed_origins(self, request_host: str | None = None) -> list[str]:
        hosts = self.own_hosts()
        # Beyond loopback the app is reached by names it cannot know (the machine's address,
        # a DNS name): a page served by this very host:port is same-origin. The token, which
        # a rebinding page cannot know, is what protects this case.
        if self.token and request_host and request_host.lower() not in hosts:
            hosts = hosts + [request_host.lower()]
        return [f"{scheme}://{h}" for h in hosts for scheme in ("http", "https")]

    def refusal(self, path: str, headers) -> str | None:
        """Why this request is refused, or None when it may go on."""
        if self.port is None:
            return "the app is starting"
        host = headers.get("Host")
        origin = headers.get("Origin")
        if origin is not None:
            allowed = self.allowed_origins(host)
            if origin.rstrip("/").lower() not in allowed:
                return (f"Origin {origin!r} is not this app's ({', '.join(a for a in allowed if a.startswith('http:'))}): "
                        "a page of another site cannot connect to pvra-viz")
        if not self.token:
            if host is None or host.lower() not in self.own_hosts():
                return f"Host {host!r} is not this app's ({', '.join(self.own_hosts())})"
            return None
        if not self._has_token(path, headers):
            return ("this pvra-viz needs its token: open the URL it printed at start "
                    f"(http://HOST:{self.port}/?{TOKEN_PARAM}=...)")
        return None

    def _has_token(self, path: str, headers) -> bool:
        assert self.token is not None
        return any(secrets.compare_digest(candidate.encode(), self.token.encode())
                   for candidate in self._offered_tokens(path, headers))

    def _offered_tokens(self, path: str, headers) -> list[str]:
        offered = parse_qs(urlsplit(path).query).get(TOKEN_PARAM, [])
        for header in headers.get_all("Cookie") if hasattr(headers, "get_all") else [headers.get("Cookie") or ""]:
            cookie = SimpleCookie()
            try:
                cookie.load(header)
            except Exception:  # a malformed cookie header carries no token
                continue
            if self.cookie_name in cookie:
                offered.append(cookie[self.cookie_name].value)
        return offered

    def _token_in_query(self, path: str) -> bool:
        return self.token is not None and any(
            secrets.compare_digest(t.encode(), self.token.encode())
            for t in parse_qs(urlsplit(path).query).get(TOKEN_PARAM, []))

    def wrap(self, process_request):
        """A websockets ``process_request`` that checks first, then hands over to viser's own."""

        async def guarded(connection, request):
            reason = self.refusal(request.path, request.headers)
            if reason is not None:
                print(f"pvra-viz: refused {request.path.partition('?')[0]!r}: {reason}", flush=True)
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"pvra-viz: {reason}\n")
            response = None
            if process_request is not None:
                response = process_request(connection, request)
                if inspect.isawaitable(response):
                    response = await response
            if response is not None and self._token_in_query(request.path):
                # The page load with ?token=: viser's client opens its websocket without the
                # query string, so the browser must carry the token in a cookie.
                response.headers["Set-Cookie"] = (f"{self.cookie_name}={self.token}; Path=/; HttpOnly; "
                                                  "SameSite=Strict")
            return response

        return guarded


_SEAM_LOCK = threading.Lock()


def start_guarded_server(guard: RequestGuard, **viser_kwargs):
    """``viser.ViserServer(**viser_kwargs)`` with ``guard`` in front of every request.

    Wraps ``websockets.asyncio.server.serve`` for the duration of the constructor (viser calls
    it from its server thread while the constructor waits); raises SeamChangedError (the server
    stopped) when viser did not call it."""
    import viser
    import websockets.asyncio.server as ws_server

    host = viser_kwargs.get("host")
    with _SEAM_LOCK:
        original = ws_server.serve

        def serve(handler, *args, **kwargs):
            bound_host = kwargs.get("host", args[0] if args else None)
            if bound_host == host:  # viser's call, not another server starting meanwhile
                kwargs["process_request"] = guard.wrap(kwargs.get("process_request"))
                guard.hooked = True
            return original(handler, *args, **kwargs)

        ws_server.serve = serve
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            ws_server.serve = original
    if not guard.hooked:
        server.stop()
        raise SeamChangedError(
            f"viser {viser.__version__} did not start its server through websockets.asyncio.server.serve: "
            "pvra-viz cannot check the Origin and token of requests, so it does not start "
            "(pvra_viz/viewer/security.py needs updating for this viser)")
    guard.port = server.get_port()
    return server


class WriteRoots:
    """The folders a browser may make the app write into; anything else is refused."""

    def __init__(self, roots: Iterable[str | Path]) -> None:
        self.roots: list[Path] = []
        for root in roots:
            resolved = Path(root).expanduser().resolve()
            if resolved not in self.roots:
                self.roots.append(resolved)

    def describe(self) -> str:
        return ", ".join(str(r) for r in self.roots)

    def check(self, path: str | Path, what: str) -> Path:
        """The resolved ``path`` (symlinks and '..' followed) if it lies inside a root, else
        WriteRefused naming the allowed roots."""
        resolved = Path(path).expanduser().resolve()
        for root in self.roots:
            if resolved == root or root in resolved.parents:
                return resolved
        raise WriteRefused(f"{what} {str(path)!r} is outside the folders this app writes into ({self.describe()}); "
                           "choose a folder inside them, or start the app with --evaluations DIR")

    def refusal(self, path: str | Path | None, what: str) -> str | None:
        """check() as a message (None: allowed)."""
        if path is None:
            return f"{what}: no folder"
        try:
            self.check(path, what)
        except WriteRefused as e:
            return str(e)
        return None
