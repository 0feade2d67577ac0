"""The viewer's request check: every HTTP request and websocket handshake passes
``RequestGuard`` before viser sees it — the Host (DNS-rebinding defence), the Origin
(cross-site defence) and, for a non-loopback ``--host``, the URL token (docs/viewer.md,
"Security"). ``guarded_serve`` puts the check in front of viser's websocket server.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import ipaddress
import socket
import threading
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs, urlsplit

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")  # --host values served without a token
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def _hostname(netloc: str) -> str:
    """The host part of ``host[:port]`` / ``[v6][:port]``, lower case, without a final dot."""
    netloc = netloc.strip().lower()
    if netloc.startswith("["):
        return netloc[1 : netloc.find("]")] if "]" in netloc else netloc
    if netloc.count(":") == 1:
        netloc = netloc.partition(":")[0]
    return netloc.rstrip(".")


def _is_loopback(address: str) -> bool:
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


class RequestGuard:
    """Checks every HTTP request and websocket handshake before viser handles it.

    Refused with 403: a ``Host`` whose name is not the served address (``host`` itself, the
    address the connection arrived on, ``localhost`` on a loopback address; for a wildcard
    ``host`` also this machine's names) — a DNS-rebinding defence; an ``Origin`` that is present
    but not ``http(s)://`` + that same ``Host`` — a cross-site defence (browsers always send it on
    websockets); with a ``token``, a request carrying it neither as ``?token=`` nor as the cookie
    set by a page loaded with it. ``wrap`` puts the check in front of viser's own
    ``process_request`` (its static file server)."""

    def __init__(self, host: str, token: str | None = None) -> None:
        self.host, self.token = host.lower(), token
        self.names = {_hostname(self.host)} - set(WILDCARD_HOSTS)
        if self.host in WILDCARD_HOSTS:
            self.names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        self.installed = False  # set once viser's server was built with the check in front
        self.refused = 0  # for tests

    def cookie_name(self, port: int) -> str:
        return f"wmgen-view-{port}"  # cookies are shared across ports; the name is not

    def check(self, connection, request) -> str | None:
        """Why ``request`` is refused, or None to let it through."""
        host = request.headers.get("Host")
        if not host:
            return "no Host header"
        local = str(connection.local_address[0]).lower()
        names = (
            self.names
            | {local}
            | ({"localhost", "127.0.0.1", "::1"} if _is_loopback(local) else set())
        )
        if _hostname(host) not in names:
            return f"Host {host[:80]!r} is not this viewer's address"
        origin = request.headers.get("Origin")
        if origin is not None:
            o = urlsplit(origin)
            if o.scheme not in ("http", "https") or o.netloc.lower() != host.strip().lower():
                return f"Origin {origin[:80]!r} is not this viewer's page"
        if self.token is not None and not self._has_token(connection, request):
            return (
                "this viewer needs the token printed when it started: open the URL it printed, "
                "http://HOST:PORT/?token=..."
            )
        return None

    def _query_token(self, request) -> str | None:
        values = parse_qs(urlsplit(request.path).query).get("token")
        return values[0] if values else None

    def _has_token(self, connection, request) -> bool:
        candidates = [self._query_token(request)]
        cookie = SimpleCookie()
        for header in request.headers.get_all("Cookie"):
            with contextlib.suppress(CookieError):
                cookie.load(header)
        morsel = cookie.get(self.cookie_name(connection.local_address[1]))
        candidates.append(None if morsel is None else morsel.value)
        return any(c is not None and hmac.compare_digest(c.encode(), self.token.encode())
                   for c in candidates)  # fmt: skip

    def wrap(self, inner):
        """``process_request`` for websockets: this check, then viser's ``inner``."""

        def process_request(connection, request):
            reason = self.check(connection, request)
            if reason is not None:
                self.refused += 1
                return connection.respond(
                    http.HTTPStatus.FORBIDDEN, f"wmgen view: refused: {reason}\n"
                )
            response = inner(connection, request) if inner is not None else None
            if response is not None:  # an HTTP answer (a websocket upgrade gives None)
                h = response.headers
                h["X-Frame-Options"] = "DENY"  # no framing: no clickjacking of the controls
                h["Content-Security-Policy"] = "frame-ancestors 'none'"
                h["Referrer-Policy"] = "no-referrer"  # the token stays out of Referer headers
                if self.token is not None and self._query_token(request) is not None:
                    # the page's own requests (scripts, websocket) then carry the token as a cookie
                    h["Set-Cookie"] = (
                        f"{self.cookie_name(connection.local_address[1])}={self.token}; "
                        "Path=/; HttpOnly; SameSite=Strict"
                    )
            return response

        return process_request


SERVE_LOCK = threading.Lock()


@contextlib.contextmanager
def guarded_serve(guard: RequestGuard):
    """While viser builds its server, put ``guard`` in front of the ``process_request`` it passes
    to ``websockets.asyncio.server.serve`` (viser 1.1.1 exposes no request hook of its own).
    viser calls ``serve`` on its server thread before ``ViserServer()`` returns, so the swap
    lasts only that long; the lock keeps two viewers starting at once from nesting it."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(*args, process_request=None, **kwargs):
        guard.installed = True
        return original(*args, process_request=guard.wrap(process_request), **kwargs)

    with SERVE_LOCK:
        ws_server.serve = serve
        try:
            yield
        finally:
            ws_server.serve = original
