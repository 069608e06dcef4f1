"""Who may use the web tool: one secret token, checked on every request.

- The token comes from ``--token`` / ``SFL_TOKEN``, or is made at start when the tool listens on
  loopback only; binding any other address without one is refused (:func:`check_exposure`).
- A request carries it as ``Authorization: Bearer TOKEN`` (API clients), as the ``sfl_token``
  cookie (HttpOnly, SameSite=Strict) that the first visit of ``...?token=TOKEN`` sets (browsers:
  the URL ``sfl serve`` prints), or as that query parameter. Without it: 401 in the one error
  shape (API) or a short page saying where the link is (pages).
- ``Host`` must name this machine's loopback or the address bound (DNS rebinding): 400 otherwise.
  A server bound to every interface accepts any name and relies on the token.
- A state-changing request (POST, PUT, PATCH, DELETE) whose ``Origin`` is another site is refused
  (403) even with the cookie: a cross-site form post or fetch cannot act for the reviewer.
- The 3D view's websocket (viser, its own port) is gated by the views' own tokens, which only an
  authorised request gets and which are signed with this token (:mod:`app.web.viewer.server`).
- Reviewer accounts (``--users FILE``, :func:`load_users`): each reviewer has a token of their own;
  a request with one is that reviewer's (``request.state.sfl_user``), and their decisions and edits
  are recorded under that name whatever the page's name field says.
"""

from __future__ import annotations

import hmac
import secrets
from urllib.parse import parse_qsl, urlencode, urlsplit

COOKIE = "sfl_token"
"""Name of the cookie holding the token."""
LOOPBACK = ("127.0.0.1", "localhost", "::1")
"""Host names that are always this machine."""
UNSAFE_METHODS = ("POST", "PUT", "PATCH", "DELETE")


def load_users(path) -> dict[str, str]:
    """``{token: reviewer name}`` from a users file: one ``TOKEN NAME`` per line (the name may
    have spaces; blank lines and ``#`` comments are skipped). ``ValueError`` naming the file and
    line for a short or repeated token or a missing name."""
    from pathlib import Path

    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"cannot read the users file {path}: {exc.strerror or exc}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        token, _, name = line.partition(" ")
        name = name.strip()
        if len(token) < 16 or not all(c.isalnum() or c in "._~-" for c in token):
            raise ValueError(f"{path} line {n}: a token is 16 or more letters, digits, '.', '_', '~' or '-'")
        if not name or len(name) > 100:
            raise ValueError(f"{path} line {n}: give the reviewer's name (1-100 characters) after the token")
        if token in users:
            raise ValueError(f"{path} line {n}: this token is already {users[token]!r}'s")
        users[token] = name
    if not users:
        raise ValueError(f"{path} names no reviewer (one 'TOKEN NAME' per line)")
    return users


def make_token() -> str:
    """A fresh random token (32 URL-safe characters)."""
    return secrets.token_urlsafe(24)


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the tool on this machine."""
    return host in LOOPBACK or host.startswith("127.")


def check_exposure(host: str, token: str | None, users: dict | None = None) -> None:
    """``ValueError`` with a sentence when ``host`` is not loopback and no token (nor reviewer
    accounts) was given."""
    if not is_loopback(host) and not token and not users:
        raise ValueError(
            f"--host {host} exposes the web tool and the 3D view to the network; give a secret with --token TOKEN "
            "(or SFL_TOKEN) that every visitor must present, or keep the default --host 127.0.0.1")


def allowed_hosts(host: str) -> set[str] | None:
    """The ``Host`` names accepted for a server bound to ``host`` (None: any, for 0.0.0.0 / ::)."""
    if host in ("0.0.0.0", "::", ""):
        return None
    return {*LOOPBACK, host}


def _host_name(value: str) -> str:
    value = value.strip().lower()
    if value.startswith("["):  # [::1]:8000
        return value[1:].split("]", 1)[0]
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class AccessGuard:
    """ASGI middleware applying the checks of the module docstring to every HTTP request."""

    def __init__(self, app, *, token: str | None, hosts: set[str] | None, users: dict[str, str] | None = None) -> None:
        self.app, self.hosts = app, hosts
        self.tokens: dict[str, str | None] = dict(users or {})
        if token:
            self.tokens[token] = None  # the tool's own token: no reviewer name attached

    def _match(self, candidate: str | None) -> tuple[bool, str | None]:
        """Whether ``candidate`` is a known token, and whose (None: the tool's own)."""
        found, user = False, None
        if candidate:
            for token, name in self.tokens.items():  # every one compared, in constant time each
                if hmac.compare_digest(candidate.encode(), token.encode()):
                    found, user = True, name
        return found, user

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        host = headers.get("host", "")
        if self.hosts is not None and _host_name(host) not in self.hosts:
            await _refuse(scope, receive, send, 400, f"unknown Host {host[:100]!r}: this server answers to "
                                           f"{', '.join(sorted(self.hosts))}")
            return
        origin = headers.get("origin")
        if scope["method"] in UNSAFE_METHODS and origin and urlsplit(origin).netloc.lower() != host.lower():
            await _refuse(scope, receive, send, 403,
                          f"a {scope['method']} from another site ({origin[:100]}) is refused")
            return
        query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1")))
        bearer = headers.get("authorization", "")
        bearer = bearer[7:].strip() if bearer.lower().startswith("bearer ") else None
        cookie = _cookie(headers.get("cookie", ""), COOKIE)
        for candidate in (bearer, cookie):
            ok, user = self._match(candidate)
            if ok:
                await self.app(_as_user(scope, user), receive, send)
                return
        ok, user = self._match(query.get("token"))
        if ok:
            scope = _as_user(scope, user)
            set_cookie = (f"{COOKIE}={query['token']}; HttpOnly; SameSite=Strict; Path=/").encode()
            if scope["method"] == "GET" and not path.startswith("/api"):
                # A page visited with the token: keep it in the cookie and drop it from the address bar.
                rest = urlencode([(k, v) for k, v in parse_qsl(scope.get("query_string", b"").decode("latin-1"))
                                  if k != "token"])
                await send({"type": "http.response.start", "status": 303, "headers": [
                    (b"location", (path + ("?" + rest if rest else "")).encode()), (b"set-cookie", set_cookie),
                    (b"content-length", b"0")]})
                await send({"type": "http.response.body", "body": b""})
                return

            async def with_cookie(message) -> None:
                if message["type"] == "http.response.start":
                    message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", set_cookie)]}
                await send(message)

            await self.app(scope, receive, with_cookie)
            return
        await _refuse(scope, receive, send, 401, "this sfl web tool needs its access token: open the link "
                                                 "`sfl serve` printed (…?token=…), or send Authorization: Bearer TOKEN")


def _as_user(scope, user: str | None):
    """The request scope with the reviewer it comes from (``request.state.sfl_user``)."""
    return {**scope, "state": {**scope.get("state", {}), "sfl_user": user}}


def _cookie(header: str, name: str) -> str | None:
    for part in header.split(";"):
        key, _, value = part.strip().partition("=")
        if key == name:
            return value
    return None


async def _refuse(scope, receive, send, status: int, message: str) -> None:
    """Answer with the one error shape (API, schema, static files) or a short page."""
    import html

    from starlette.responses import HTMLResponse

    from .routes.errors import error_response

    path = scope.get("path", "")
    if path.startswith(("/api", "/openapi", "/static")):
        response = error_response(status, message)
    else:
        response = HTMLResponse(f"<!doctype html><meta charset='utf-8'><title>sfl</title>"
                                f"<p style='font:15px sans-serif;padding:24px'>{html.escape(message)}</p>", status)
    await response(scope, receive, send)
