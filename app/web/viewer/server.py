"""The 3D viewer of the web tool: :class:`Viewer` owns the viser server and the open views.

Every review page opens its own :class:`~app.web.viewer.view.View` of its pair
(:meth:`Viewer.open_view`) and points its frame at viser with the websocket path of that view,
``/view/PROJECT/PAIR/TOKEN``. When a browser tab connects, the viewer reads that path, finds the
view (or, after a server restart, opens it again from the path) and gives the tab its own GUI and
scene nodes (:class:`~app.web.viewer.tab.Tab`): two reviewers on two pairs each see their own.
View tokens are signed with the web tool's access token: only an authorised request gets one, and
a path with a token this server did not make (for that pair) shows nothing.
Nothing is drawn in viser's shared scene; a tab that connects without a view path is told to open
a pair from the project page.

Views live in memory, the most recently used :attr:`Viewer.max_views` of them (a view with a tab
connected is never dropped); a page whose view was dropped opens it again on reconnect.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import re
import secrets
import threading
from collections import OrderedDict
from typing import Any, Callable
from urllib.parse import unquote

from app.errors import ViewNotFound

from .controls import PREVIEW_DEBOUNCE_S
from .live import Debouncer, LiveSession
from .scene import PairScene
from .tab import Tab
from .view import View

log = logging.getLogger("sfl.web")

TOKEN_PATTERN = re.compile(r"[A-Za-z0-9_-]{8,64}")
"""What a view token looks like (the review page keeps its view's token for a reload)."""
_VIEW_PATH = re.compile(r"^/view/([^/?#]+)/([0-9]{1,18})/([A-Za-z0-9_-]{8,64})/?(?:[?#].*)?$")


def parse_view_path(path: str) -> tuple[str, int, str] | None:
    """``/view/PROJECT/PAIR/TOKEN`` -> ``(project, pair_id, token)``; None for any other path."""
    m = _VIEW_PATH.match(path or "")
    if m is None:
        return None
    return unquote(m.group(1)), int(m.group(2)), m.group(3)


class Viewer:
    """The viser server of the web tool and its open views (module docstring).

    host / port: where viser listens (port 0 = any free port; a busy port moves to the next free
    one, so read :attr:`port`). max_points: most points per cloud layer drawn; flow_vectors: most
    flow vectors; preview_points: source rows of the augmentation preview; live_rate_hz: most
    scene updates per second while an optimisation streams; max_views: views kept in memory;
    secret: what view tokens are signed with (the web tool's access token; random when None), so
    a websocket path opens a view only with a token this server handed out.

    :attr:`loader` (``(project, pair_id) -> PairScene``) reads a pair from its project; the web
    state sets it, and :attr:`on_reoptimise` (``(project, pair_id) -> job row``).
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8080, max_points: int = 150_000,
                 flow_vectors: int = 1500, preview_points: int = 8192, live_rate_hz: float = 10.0,
                 max_views: int = 48, secret: str | None = None) -> None:
        self.host, self.requested_port = host, port
        self.max_points, self.flow_vectors, self.preview_points = max_points, flow_vectors, preview_points
        self.live_rate_hz, self.max_views = live_rate_hz, max_views
        self._secret = (secret or secrets.token_urlsafe(24)).encode()
        self.server = None
        self.loader: Callable[[str, int], PairScene] | None = None
        self.on_reoptimise: Callable[[str, int], dict] | None = None
        self._lock = threading.RLock()
        self._views: OrderedDict[str, View] = OrderedDict()
        self._tab_view: dict[int, View] = {}
        self._lobby: set[int] = set()
        self._live: dict[tuple[str, int], LiveSession] = {}
        self._debouncer: Debouncer | None = None

    # Lifecycle.

    def start(self) -> None:
        """Start the viser server; tabs get their views as they connect."""
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.requested_port, label="sfl review", verbose=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (-18.0, -18.0, 22.0), (8.0, 0.0, 0.0), (0.0, 0.0, 1.0)
        self._debouncer = Debouncer(PREVIEW_DEBOUNCE_S)
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)

    def stop(self) -> None:
        """Stop the live streams, the debouncer and the server."""
        for session in list(self._live.values()):
            session.close()
        if self._debouncer is not None:
            self._debouncer.stop()
        if self.server is not None:
            self.server.stop()
            self.server = None

    @property
    def port(self) -> int:
        """The port viser actually listens on."""
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """``http://HOST:PORT/`` of the viewer (127.0.0.1 when bound to every interface)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}/"

    def debounce(self, key: str, fn: Callable[[], None]) -> None:
        """Run ``fn`` once ``key`` has been quiet for :data:`PREVIEW_DEBOUNCE_S`."""
        self._debouncer.trigger(key, fn)

    # Views.

    def new_token(self, project: str, pair_id: int) -> str:
        """A fresh view token for pair ``pair_id`` of ``project``: 12 random characters and 16 of
        their signature (HMAC-SHA256 with :attr:`_secret` over project, pair and nonce)."""
        nonce = secrets.token_urlsafe(9)
        return nonce + self._signature(project, pair_id, nonce)

    def _signature(self, project: str, pair_id: int, nonce: str) -> str:
        mac = hmac.new(self._secret, f"{project}/{int(pair_id)}/{nonce}".encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(mac).decode()[:16]

    def token_valid(self, token: str, project: str, pair_id: int) -> bool:
        """Whether ``token`` is one this server (with this secret) made for that pair."""
        if not isinstance(token, str) or len(token) != 28 or not TOKEN_PATTERN.fullmatch(token):
            return False
        return hmac.compare_digest(token[12:], self._signature(project, pair_id, token[:12]))

    def open_view(self, project: str, pair_id: int, *, scene: PairScene | None = None,
                  token: str | None = None) -> View:
        """The view of pair ``pair_id`` for a review page, drawn with ``scene`` (read through
        :attr:`loader` when None). A ``token`` of an open view of the same pair reuses that view
        (a reload keeps its display); any other token, or none, opens a new view."""
        view = None
        with self._lock:
            if token is not None and self.token_valid(token, project, pair_id):
                found = self._views.get(token)
                view = found if found is not None else self._add_view(token, project, pair_id)
            if view is None:
                view = self._add_view(self.new_token(project, pair_id), project, pair_id)
            self._views.move_to_end(view.token)
        view.show(scene if scene is not None else self.load(project, pair_id))
        return view

    def _add_view(self, token: str, project: str, pair_id: int) -> View:
        view = View(self, token, project, pair_id)
        self._views[token] = view
        idle = [t for t, v in self._views.items() if not v.tabs and t != token]
        for t in idle[:max(0, len(self._views) - self.max_views)]:
            del self._views[t]
        return view

    def load(self, project: str, pair_id: int) -> PairScene:
        """Pair ``pair_id`` of ``project`` as :attr:`loader` reads it."""
        if self.loader is None:
            raise ValueError("this viewer cannot read pairs (no loader)")
        return self.loader(project, pair_id)

    def view(self, token: str) -> View:
        """The open view ``token``, or :class:`~app.errors.ViewNotFound`."""
        with self._lock:
            found = self._views.get(token)
            if found is None:
                raise ViewNotFound(token)
            self._views.move_to_end(token)
            return found

    def views_of(self, project: str, pair_id: int) -> list[View]:
        """The open views of pair ``pair_id`` of ``project``."""
        with self._lock:
            return [v for v in self._views.values() if v.shows(project, pair_id)]

    def refresh_pair(self, project: str, pair_id: int, *, message: str | None = None) -> int:
        """Redraw every view of the pair from the project (after a new or edited fit); with
        ``message``, show it as how the optimisation ended. Returns the number of views redrawn."""
        views = self.views_of(project, pair_id)
        if not views:
            return 0
        scene = self.load(project, pair_id)
        for view in views:
            view.show(scene)
            if message is not None:
                view.end_live(message)
        return len(views)

    def info(self) -> dict:
        """What ``GET /api/viewer`` returns: where it listens, the open views, connected tabs."""
        with self._lock:
            views = [v.summary() for v in self._views.values()]
        return {"port": self.port, "url": self.url, "host": self.host, "views": views,
                "tabs": sum(v["tabs"] for v in views), "lobby_tabs": len(self._lobby)}

    # Tabs.

    def connected_clients(self) -> set[int]:
        """Ids of the viser clients connected now."""
        return set() if self.server is None else set(self.server.get_clients())

    def _request_path(self, client: Any) -> str:
        # viser keeps each client's websocket connection (with its handshake request) but has no
        # public accessor for the path; tests pin this in test_viewer.py.
        conn = self.server._websock_server._live_connections.get(client.client_id)
        request = getattr(conn, "request", None)
        return getattr(request, "path", "") or ""

    def _connected(self, client: Any) -> None:
        parsed = parse_view_path(self._request_path(client))
        if parsed is None:
            with self._lock:
                self._lobby.add(client.client_id)
            client.gui.add_markdown("**No pair here.** Open a pair from the project page: each review page "
                                    "shows its own pair in its own 3D view.")
            return
        project, pair_id, token = parsed
        if not self.token_valid(token, project, pair_id):  # a path this server never handed out
            with self._lock:
                self._lobby.add(client.client_id)
            client.gui.add_markdown("**This 3D view's address is not valid here** (the server may have been "
                                    "restarted with another access token): reload the review page.")
            return
        with self._lock:
            view = self._views.get(token)
            fresh = view is None
            if fresh:
                view = self._add_view(token, project, pair_id)
            self._tab_view[client.client_id] = view
        if fresh:  # a reconnect after a restart, or a view dropped from memory: open it again
            try:
                view.show(self.load(project, pair_id))
            except Exception as exc:
                view.fail(str(exc))
        view.attach(Tab(view, client))

    def _disconnected(self, client: Any) -> None:
        with self._lock:
            self._lobby.discard(client.client_id)
            view = self._tab_view.pop(client.client_id, None)
        if view is not None:
            view.detach(client.client_id)

    # Live optimisation.

    def live_session(self, project: str, pair_id: int, total_iterations: int | None = None) -> LiveSession:
        """Start streaming an optimisation of the pair to its views (closes an earlier stream of it)."""
        key = (project, int(pair_id))
        earlier = self._live.pop(key, None)
        if earlier is not None:
            earlier.close()
        session = LiveSession(self, self.live_rate_hz, total_iterations, pair=key)
        self._live[key] = session
        for view in self.views_of(*key):
            view.live_started()
        return session

    def live_of(self, project: str, pair_id: int) -> LiveSession | None:
        """The latest live stream of the pair (running or finished), or None."""
        return self._live.get((project, int(pair_id)))
