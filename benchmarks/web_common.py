"""Shared pieces of the web benchmarks: a viser websocket client that decodes every message and
renders nothing, and a synthetic pair with an oracle fit (the scene's own boxes and motions)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import numpy as np


class ViserProbe:
    """A websocket client of a viser server: reads and decodes every message in a thread, records
    ``(time, type, name)`` for each, and can send GUI updates as the browser does. ``path``: a
    view's websocket path (``/view/PROJECT/PAIR/TOKEN``), as a review page's frame connects."""

    def __init__(self, port: int, host: str = "127.0.0.1", path: str = "") -> None:
        import viser
        import zstandard
        from websockets.sync.client import connect

        self._zstd = zstandard.ZstdDecompressor()
        self.ws = connect(f"ws://{host}:{port}{path}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          compression=None, open_timeout=10)
        self.log: list[tuple[float, str, str]] = []
        self.gui: dict[str, str] = {}
        self.bytes = 0
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self._send_camera()

    def _send_camera(self) -> None:
        # viser counts a client as connected (and runs GUI callbacks for it) after its first
        # camera message, which a browser sends once its canvas exists.
        import msgspec

        self.ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (-18.0, -18.0, 22.0),
            "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 720, "image_width": 1280,
            "look_at": (8.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0),
        }))

    def _read(self) -> None:
        import msgspec

        while not self._closed:
            try:
                raw = self.ws.recv()
            except Exception:
                return
            t = time.perf_counter()
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            payload = msgspec.msgpack.decode(self._zstd.decompress(raw[16:16 + n_comp], max_output_size=n_inner))
            with self._cond:
                self.bytes += len(raw)
                for m in payload["messages"]:
                    kind = m.get("type", "")
                    props = m.get("props") if isinstance(m.get("props"), dict) else {}
                    if kind.startswith("Gui") and "label" in props and m.get("uuid"):
                        self.gui[props["label"]] = m["uuid"]
                    self.log.append((t, kind, str(m.get("name") or m.get("uuid") or "")))
                self._cond.notify_all()

    def send_value(self, label: str, value) -> float:
        """Set the GUI input labelled ``label`` to ``value`` as a browser would; returns the send time."""
        import msgspec

        uuid = self.wait_gui(label)
        t = time.perf_counter()
        self.ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}))
        return t

    def wait_gui(self, label: str, timeout: float = 10.0) -> str:
        """The uuid of the GUI input labelled ``label`` (waits for the initial replay)."""
        with self._cond:
            if not self._cond.wait_for(lambda: label in self.gui, timeout):
                raise TimeoutError(f"no GUI input labelled {label!r}")
            return self.gui[label]

    def wait_node(self, name: str, after: float, timeout: float = 10.0) -> float:
        """Time of the first message about scene node ``name`` received after ``after``."""
        def hit():
            return next((t for t, _, n in reversed(self.log) if n == name and t > after), None)

        with self._cond:
            if not self._cond.wait_for(lambda: hit() is not None, timeout):
                raise TimeoutError(f"no message for {name} within {timeout} s")
            return min(t for t, _, n in self.log if n == name and t > after)

    def count(self, name: str, start: float, end: float) -> int:
        """Messages about node ``name`` received between ``start`` and ``end``."""
        with self._cond:
            return sum(1 for t, _, n in self.log if n == name and start <= t <= end)

    def close(self) -> None:
        self._closed = True
        self.ws.close()
        self._thread.join(timeout=2)


def oracle_scene(preset: str = "default", seed: int = 1):
    """``(sim, PairScene)`` of a synthetic pair with an oracle fit (true boxes and motions, P_M
    0.95 for moving objects and 0.1 for static ones, the true flow)."""
    from app.web.viewer import PairScene
    from sfl_core.labeller.fit import MotionFit
    from sfl_core.synthetic import simulate_pair

    sim = simulate_pair(preset, seed=seed)
    p = sim.pair
    K = len(sim.boxes1)
    moving = sim.moving.astype(bool)
    inst = p.instances
    point_box = np.where((inst >= 0) & moving[np.clip(inst, 0, K - 1)], inst, -1).astype(np.int64)
    fit = MotionFit(ego_T=p.ego_T.copy(), boxes=sim.boxes1.astype(np.float64), box_T=sim.box_T.astype(np.float64),
                    motion_prob=np.where(moving, 0.95, 0.1), kept=moving.copy(),
                    box_points=np.bincount(point_box[point_box >= 0], minlength=K)[:K].astype(np.int64),
                    point_box=point_box, flow=p.flow.astype(np.float32))
    scene = PairScene(project="bench", pair_id=1, name=p.name or "bench", pc1=p.pc1, pc2=p.pc2, fit=fit, fit_id=1,
                      ground1=p.ground1, gt_flow=p.flow)
    return sim, scene


@contextlib.contextmanager
def served(app):
    """Run the FastAPI ``app`` under uvicorn in a thread on a free loopback port; yields its base URL."""
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


TOKEN = "benchmark-access-token-0123"
"""The access token of the web tools the benchmarks start (pages: ``?token=``; API: Bearer)."""

LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]
"""Chromium flags of the browser benchmarks (headless, software WebGL)."""


def playwright_or_none():
    """Playwright's ``sync_playwright``, or None (saying why) without Debian's chromium or Playwright."""
    from pathlib import Path

    if not Path("/usr/bin/chromium").exists():
        print("browser: /usr/bin/chromium not installed, skipped")
        return None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("browser: playwright not installed, skipped")
        return None
    return sync_playwright
