"""Tiny web-tool projects built in code, shared by the API, viewer and browser tests.

Pairs come from the synthetic LiDAR generator (``tiny`` scenes, exact ground truth); a "labelled"
pair gets an oracle fit made from the scene's own boxes and motions (plus optional flow noise, so
quality and EPE differ between pairs) instead of running the optimiser, so building a project
takes a fraction of a second per pair.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.importer import import_source
from app.store import Store


TEST_TOKEN = "test-access-token-0123456789"
"""The access token of the web tools the tests start."""


def api_client(app):
    """A TestClient of ``app`` that presents :data:`TEST_TOKEN` and a loopback Host (use it as a
    context manager: the lifespan starts the viewer and the jobs)."""
    from fastapi.testclient import TestClient

    return TestClient(app, base_url="http://127.0.0.1", headers={"Authorization": f"Bearer {TEST_TOKEN}"})


def oracle_fit(sim, noise_m: float = 0.0, seed: int = 0):
    """A :class:`~sfl_core.labeller.fit.MotionFit` of a synthetic pair from its true boxes and
    motions: moving objects kept (P_M 0.95), static ones not (P_M 0.1); ``flow`` = the true flow
    plus Gaussian noise of ``noise_m`` metres per axis."""
    from sfl_core.labeller.fit import MotionFit

    pair = sim.pair
    K = len(sim.boxes1)
    inst = pair.instances
    moving = sim.moving.astype(bool)
    point_box = np.where((inst >= 0) & moving[np.clip(inst, 0, K - 1)], inst, -1).astype(np.int64)
    flow = pair.flow.astype(np.float32).copy()
    if noise_m:
        flow += np.random.default_rng(seed).normal(0.0, noise_m, flow.shape).astype(np.float32)
    return MotionFit(
        ego_T=pair.ego_T.copy(), boxes=sim.boxes1.astype(np.float64), box_T=sim.box_T.astype(np.float64),
        motion_prob=np.where(moving, 0.95, 0.1), kept=moving.copy(),
        box_points=np.bincount(point_box[point_box >= 0], minlength=K)[:K].astype(np.int64),
        point_box=point_box, flow=flow, loss_history=np.linspace(1.0, 0.2, 20).astype(np.float32),
        config={"preset": "oracle"}, info={"pair": pair.name}, ground1=pair.ground1.copy(),
    )


def record_fit(store: Store, pair_id: int, sim, noise_m: float = 0.0) -> dict:
    """Record an oracle fit of pair ``pair_id`` as its current fit (files, quality, EPE); the fit row."""
    from app.labelling import PairResult, fit_metrics, next_scan_words
    from app.pair_io import write_fit_files
    from sfl_core.quality import label_quality

    pair = sim.pair
    fit = oracle_fit(sim, noise_m, seed=pair_id)
    row = store.fits.begin(pair_id, job_id=None, preset="fast")
    digest = write_fit_files(fit, store.project_file(row["path"]), store.project_file(row["ground_path"]))
    q = label_quality(pair.pc1, fit, pair.pc2, ground=pair.ground1)
    m = fit_metrics(pair, fit)  # as a labelling job records it, the challenge metric included
    store.fits.finish(row["id"], PairResult(
        pair_id=pair_id, fit_id=row["id"], ok=True, config=fit.config, checksum=digest, final_loss=0.2,
        quality=q.quality, outlier_share=q.outlier_share, n_boxes=len(fit.boxes), n_kept=fit.n_kept,
        n_dynamic=int(fit.dynamic.sum()), epe3d=m["epe3d"], mdyn=m.get("mdyn"), metrics=m, seconds=0.0, worker="test",
        # As if the scan after the pair had confirmed one slow mover.
        next_scan=next_scan_words({"ego": "icp", "found": 2, "kept": 1, "contradicted": 1, "too_long": 0}),
    ).to_dict())
    return store.fits.get(row["id"])


def make_project(projects_dir: Path, name: str = "demo", *, n_pairs: int = 3, labelled: int = 2,
                 noise: tuple[float, ...] = (0.02, 0.08, 0.0, 0.0)) -> Path:
    """A project ``projects_dir/name`` of ``n_pairs`` tiny synthetic pairs (seeds 1, 2, ...), the
    first ``labelled`` with oracle fits (pair k with flow noise ``noise[k]``); its folder."""
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    data = Path(projects_dir).parent / f"{name}-data"
    data.mkdir(parents=True, exist_ok=True)
    sims = []
    for k in range(n_pairs):
        sim = simulate_pair("tiny", seed=k + 1)
        save_pair(data / f"pair_{k:03d}.npz", sim.pair)
        sims.append(sim)
    root = Path(projects_dir) / name
    with Store.create(root) as store:
        report = import_source(store, data, "pairs", preset="fast")
        for k, pid in enumerate(report.pair_ids[:labelled]):
            record_fit(store, pid, sims[k], noise[k % len(noise)])
    return root


class ViewerTab:
    """A browser tab of the 3D viewer without a browser: a real websocket client of the viser
    server at ``path`` (a view's ``/view/PROJECT/PAIR/TOKEN``, or ``/``), which says it is ready
    as the viser page does (its first camera message) and reads whatever the server sends.

    Use as a context manager; :attr:`tab` is the server's :class:`~app.web.viewer.Tab` of this
    client once it has connected (None for a tab without a view). ``lobby``: the server is expected
    to give this tab no view (default: for the path ``/``)."""

    def __init__(self, viewer, path: str = "/", timeout: float = 10.0, *, lobby: bool | None = None) -> None:
        self.viewer, self.path, self.timeout = viewer, path, timeout
        self.lobby = path == "/" if lobby is None else lobby
        self.ws = None
        self.client_id = None

    def __enter__(self) -> "ViewerTab":
        import threading
        import time

        import msgspec
        import viser
        from websockets.sync.client import connect

        before = set(self.viewer.server.get_clients())
        self.ws = connect(f"ws://127.0.0.1:{self.viewer.port}{self.path}", subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=None)
        self.ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [-18.0, -18.0, 22.0], "fov": 1.0,
            "near": 0.01, "far": 1000.0, "image_height": 480, "image_width": 640, "look_at": [8.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0]}))
        threading.Thread(target=self._read, daemon=True).start()
        t0 = time.monotonic()
        while True:
            new = set(self.viewer.server.get_clients()) - before
            if new and self.client_id is None:
                self.client_id = new.pop()
            if self.client_id is not None and (self.client_id in self.viewer._lobby if self.lobby
                                               else self.tab is not None):
                break
            if time.monotonic() - t0 > self.timeout:
                raise AssertionError(f"the viewer did not take the tab at {self.path} in time")
            time.sleep(0.01)
        return self

    def _read(self) -> None:
        try:
            while True:  # drain what the server sends, as a browser would read it
                self.ws.recv()
        except Exception:
            return

    @property
    def tab(self):
        view = self.viewer._tab_view.get(self.client_id)
        return None if view is None else view.tabs.get(self.client_id)

    @property
    def client(self):
        return self.viewer.server.get_clients().get(self.client_id)

    def __exit__(self, *exc) -> None:
        import time

        self.ws.close()
        t0 = time.monotonic()
        while self.client_id in self.viewer.server.get_clients() and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
