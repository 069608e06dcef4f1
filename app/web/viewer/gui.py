"""The 3D view of the web tool: :class:`Viewer` owns the viser server, its scene and its GUI.

Scene nodes, one per layer, named as paths (all under ``/pair``, removed together):

``/pair/source``   source scan, sensor frame 1 (layer colour, per-point EPE or the fit's moving rows)
``/pair/target``   target scan, sensor frame 2
``/pair/warped``   source moved by the fit's flow, frame 2 (while an optimisation streams: its
                   sample moved by the current ego motion)
``/pair/boxes``    the boxes in ONE line-segment node, frame 1, coloured by motion probability P_M;
                   dynamic boxes (P_M >= J) as full wireframes with a heading tick, static ones as
                   corner brackets when "Static boxes" is ticked
``/pair/flow``     flow vectors of the moving rows (subsampled), from frame-1 points to their
                   frame-2 positions
``/pair/preview``  the augmented label's synthetic target PC*_T (frame 2) for the slider values;
                   rows of dynamic boxes in red, the rest in purple

Clouds are sent in float32 (float16 would quantise by 3-6 cm at 32-128 m, the size of the 5 cm
accuracy threshold) with flat shading, so what is drawn is the layer's colour.

The GUI (folders Layers, Augmentation preview, Optimisation) is shared by every browser tab: the
view shows the pair last opened. GUI callbacks run in viser's thread pool; the scene state is
guarded by one lock. The slider preview is debounced and recomputed on :attr:`preview_points`
rows sampled from the scoring region, as exports sample them.

The arrays drawn come from :mod:`app.web.viewer.scene`; the threads (debounce, live stream) from
:mod:`app.web.viewer.live`.
"""

from __future__ import annotations

import html
import logging
import threading
import time
from typing import Any, Callable

import numpy as np

from sfl_core.augment.config import SLIDER_LIMITS

from .live import Debouncer, LiveSession
from .scene import (
    EPE_STOPS,
    LAYER_COLOURS,
    MOTION_STOPS,
    PM_STOPS,
    STATIC_SPEED,
    PairScene,
    box_segments,
    colour_scale,
    even_subsample,
    flow_segments,
    legend_html,
)

log = logging.getLogger("sfl.web")

SLIDERS: dict[str, dict[str, Any]] = {
    "threshold": {"label": "Threshold J", "min": 0.0, "max": SLIDER_LIMITS["threshold"], "step": 0.01, "initial": 0.8},
    "ego_rot_deg": {"label": "Ego rotation noise (deg)", "min": 0.0, "max": SLIDER_LIMITS["ego_rot_deg"], "step": 0.1,
                    "initial": 5.0},
    "ego_trans_m": {"label": "Ego translation noise (m)", "min": 0.0, "max": SLIDER_LIMITS["ego_trans_m"], "step": 0.01,
                    "initial": 0.2},
    "box_rot_deg": {"label": "Box rotation noise (deg)", "min": 0.0, "max": SLIDER_LIMITS["box_rot_deg"], "step": 0.1,
                    "initial": 5.0},
    "box_trans_m": {"label": "Box translation noise (m)", "min": 0.0, "max": SLIDER_LIMITS["box_trans_m"], "step": 0.01,
                    "initial": 0.5},
    "prob_noise": {"label": "P_M noise", "min": 0.0, "max": SLIDER_LIMITS["prob_noise"], "step": 0.005, "initial": 0.1},
    "variants": {"label": "Variants", "min": 1, "max": int(SLIDER_LIMITS["variants"]), "step": 1, "initial": 60},
    "variant": {"label": "Shown variant", "min": 0, "max": int(SLIDER_LIMITS["variants"]) - 1, "step": 1, "initial": 0},
}
"""The preview controls (besides the integer seed): label with unit, range, step, initial value.
The ranges are the ones :class:`sfl_core.augment.AugmentConfig` accepts."""

LAYERS: tuple[str, ...] = ("source", "target", "warped", "boxes", "flow", "preview")
DEFAULT_LAYERS: dict[str, bool] = {"source": False, "target": True, "warped": True, "boxes": True, "flow": True,
                                   "preview": False}
"""What a reviewer sees first: the target, the source as the fit warps it, the moving boxes and
their rows' flow; the source and the augmentation preview are a tick away."""
COLOUR_MODES: tuple[str, ...] = ("layer", "EPE", "dynamic", "motion", "residual")
"""Source colourings: the layer colour, per-point EPE (ground truth), the fit's moving rows, each
row's motion beyond the ego motion (static grey), and each warped row's distance to the target."""
PREVIEW_DEBOUNCE_S = 0.03
"""Quiet time after the last slider message before the preview is recomputed."""

class Viewer:
    """The viser server of the web tool, its scene and its GUI (module docstring).

    host / port: where viser listens (port 0 = any free port; a busy port moves to the next free
    one, so read :attr:`port`). max_points: most points per cloud layer drawn; flow_vectors: most
    flow vectors; preview_points: source rows of the augmentation preview; live_rate_hz: most
    scene updates per second while an optimisation streams.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 8080, max_points: int = 150_000,
                 flow_vectors: int = 1500, preview_points: int = 8192, live_rate_hz: float = 10.0) -> None:
        self.host, self.requested_port = host, port
        self.max_points, self.flow_vectors, self.preview_points = max_points, flow_vectors, preview_points
        self.live_rate_hz = live_rate_hz
        self.server = None
        self.on_reoptimise: Callable[[str, int], dict] | None = None
        self._lock = threading.RLock()
        self._scene: PairScene | None = None
        self._preview_rows: np.ndarray | None = None
        self._handles: dict[str, Any] = {}
        self._rows1 = np.zeros(0, np.int64)
        self._quiet = False
        self._debouncer: Debouncer | None = None
        self.last_preview: dict | None = None
        self.live: LiveSession | None = None
        self._focus: dict | None = None

    # Lifecycle.

    def start(self) -> None:
        """Start the viser server and build the GUI."""
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.requested_port, label="sfl review", verbose=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (-18.0, -18.0, 22.0), (8.0, 0.0, 0.0), (0.0, 0.0, 1.0)
        self._debouncer = Debouncer(PREVIEW_DEBOUNCE_S, self._preview_from_gui)
        self._build_gui()

    def stop(self) -> None:
        """Stop the live stream, the debouncer and the server."""
        if self.live is not None:
            self.live.close()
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

    # GUI.

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="medium", show_share_button=False, brand_color=(31, 119, 180))
        gui.main_panel.dock_right()
        self.pair_md = gui.add_markdown("No pair open: pick one on the project page.")
        with gui.add_folder("Layers"):
            self.layer_boxes = {name: gui.add_checkbox(name.capitalize(), initial_value=DEFAULT_LAYERS[name])
                                for name in LAYERS}
            self.static_boxes = gui.add_checkbox("Static boxes", initial_value=False,
                                                 hint="Also draw the boxes below the threshold J (corner brackets).")
            self.point_size = gui.add_slider("Point size (m)", min=0.01, max=0.5, step=0.01, initial_value=0.08)
            self.colour_mode = gui.add_dropdown("Source colours", COLOUR_MODES, initial_value="layer")
            self.legend = gui.add_html(legend_html(SLIDERS["threshold"]["initial"], False))
        with gui.add_folder("Augmentation preview"):
            self.sliders = {}
            for key, spec in SLIDERS.items():
                self.sliders[key] = gui.add_slider(spec["label"], min=spec["min"], max=spec["max"], step=spec["step"],
                                                   initial_value=spec["initial"])
            self.seed = gui.add_number("Seed", initial_value=0, min=0, max=2**32 - 1, step=1)
            self.preview_md = gui.add_markdown("")
        with gui.add_folder("Optimisation"):
            self.reoptimise_button = gui.add_button("Re-optimise")
            self.progress = gui.add_progress_bar(0.0)
            self.loss_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                ({"label": "iteration"}, {"label": "loss", "stroke": "#d62728", "width": 2}),
                title="loss", aspect=2.0,
            )
            self.opt_md = gui.add_markdown("")

        for name, box in self.layer_boxes.items():
            box.on_update(lambda event, name=name: self._set_layer_visible(name, bool(event.target.value)))
        self.point_size.on_update(lambda event: self._set_point_size(float(event.target.value)))
        self.static_boxes.on_update(lambda event: self._redraw_boxes())
        self.colour_mode.on_update(lambda event: self._recolour_source())
        for key, slider in self.sliders.items():
            slider.on_update(lambda event, key=key: self._slider_changed(key))
        self.seed.on_update(lambda event: self._slider_changed("seed"))
        self.reoptimise_button.on_click(lambda event: self._reoptimise_clicked())

    def _slider_changed(self, key: str) -> None:
        if key == "variants":
            # The shown variant stays below the variant count.
            n = int(self.sliders["variants"].value)
            if int(self.sliders["variant"].value) > n - 1:
                self.sliders["variant"].value = n - 1
        if self._quiet:
            return
        if key == "threshold":
            with self._lock:
                self._draw_boxes()
                self.legend.content = legend_html(self.sliders["threshold"].value, self._scene_has_epe(), self.colour_mode.value)
        self._debouncer.trigger()

    def _reoptimise_clicked(self) -> None:
        scene = self._scene
        if scene is None or self.on_reoptimise is None:
            self.opt_md.content = "Open a pair first."
            return
        try:
            job = self.on_reoptimise(scene.project, scene.pair_id)
            self.opt_md.content = f"Re-optimising pair {scene.pair_id} (job {job['id']})."
        except Exception as exc:  # shown to the reviewer; the server goes on
            self.opt_md.content = f"**Cannot re-optimise:** {html.escape(str(exc))}"

    # State.

    def shows(self, project: str, pair_id: int) -> bool:
        """Whether the view currently shows pair ``pair_id`` of ``project``."""
        s = self._scene
        return s is not None and s.project == project and s.pair_id == int(pair_id)

    def node_names(self) -> list[str]:
        """Names of the scene nodes this viewer drew that are still in the scene, sorted."""
        with self._lock:
            return sorted(n for n in self._handles if self.server.scene.get_handle_by_name(n) is not None)

    @property
    def preview_rows(self) -> np.ndarray | None:
        """(S,) int64 source rows the preview labels (sampled from the scoring region), or None."""
        return self._preview_rows

    def slider_values(self) -> dict:
        """The current preview controls: every key of :data:`SLIDERS` plus ``seed``."""
        out = {k: s.value for k, s in self.sliders.items()}
        out["seed"] = int(self.seed.value)
        return out

    def display(self) -> dict:
        """``{"point_size", "colour_mode", "static_boxes", "layers": {name: visible}}``."""
        return {"point_size": float(self.point_size.value), "colour_mode": self.colour_mode.value,
                "static_boxes": bool(self.static_boxes.value),
                "layers": {k: bool(b.value) for k, b in self.layer_boxes.items()}}

    def focus_box(self, box: int) -> dict:
        """Point every open view's camera at box ``box`` of the fit on screen, from above and
        behind it as the sensor sees it: ``{"box", "look_at", "position", "views"}``.
        ``ValueError`` without a fit on screen or for a box the fit does not have."""
        s = self._scene
        if s is None or s.fit is None:
            raise ValueError("focusing a box needs a labelled pair on screen")
        if not 0 <= int(box) < len(s.fit.boxes):
            raise ValueError(f"box {box} is not a box of fit {s.fit_id} (it has {len(s.fit.boxes)})")
        centre = np.asarray(s.fit.boxes[int(box), :3], dtype=np.float64)
        away = centre[:2] / max(float(np.hypot(*centre[:2])), 1e-6)  # from the sensor towards the box
        reach = 4.0 + float(np.max(s.fit.boxes[int(box), 3:5]))
        position = centre + np.array([-away[0] * reach, -away[1] * reach, 0.6 * reach])
        clients = list(self.server.get_clients().values())
        for client in clients:
            with client.atomic():
                client.camera.look_at = tuple(centre)
                client.camera.position = tuple(position)
        self._focus = {"box": int(box), "look_at": centre.tolist(), "position": position.tolist(), "views": len(clients)}
        return self._focus

    def info(self) -> dict:
        """What ``GET /api/viewer`` returns: where it listens, what it shows, display, sliders."""
        s = self._scene
        live = self.live
        return {
            "focus": self._focus,
            "port": self.port, "url": self.url, "host": self.host,
            "pair": None if s is None else {"project": s.project, "pair_id": s.pair_id, "name": s.name,
                                            "fit_id": s.fit_id, "has_gt": s.gt_flow is not None,
                                            "n_source": int(len(s.pc1)), "n_target": int(len(s.pc2))},
            "nodes": self.node_names(), "display": self.display(), "sliders": self.slider_values(),
            "preview": self.last_preview,
            "live": None if live is None else {"updates": len(live.draws), "updates_per_s": live.rate()},
        }

    # Drawing.

    def _visible(self, layer: str) -> bool:
        return bool(self.layer_boxes[layer].value)

    def _cloud(self, layer: str, points: np.ndarray, colours) -> None:
        """Draw cloud ``/pair/LAYER``: update the node in place when it has as many points (one
        message per changed array), else replace it."""
        name = f"/pair/{layer}"
        points = np.ascontiguousarray(points, dtype=np.float32)
        colours = np.asarray(colours, dtype=np.uint8)
        if colours.ndim == 1:
            colours = np.broadcast_to(colours, points.shape)
        handle = self._handles.get(name)
        if handle is not None and self.server.scene.get_handle_by_name(name) is handle \
                and handle.points.shape == points.shape:
            handle.points = points
            handle.colors = colours
            return
        self._handles[name] = self.server.scene.add_point_cloud(
            name, points, np.ascontiguousarray(colours), point_size=float(self.point_size.value), precision="float32",
            point_shading="flat", visible=self._visible(layer),
        )

    def _remove(self, layer: str) -> None:
        name = f"/pair/{layer}"
        handle = self._handles.pop(name, None)
        if handle is not None and self.server.scene.get_handle_by_name(name) is not None:
            handle.remove()

    def _scene_has_epe(self) -> bool:
        s = self._scene
        return s is not None and s.fit is not None and s.gt_flow is not None

    def _source_colours(self, rows: np.ndarray) -> np.ndarray:
        s = self._scene
        mode = self.colour_mode.value
        if mode == "EPE" and self._scene_has_epe():
            return colour_scale(s.epe[rows], EPE_STOPS)
        if mode == "motion" and s.fit is not None:
            speed = s.motion_speed[rows]
            colours = colour_scale(speed, MOTION_STOPS)
            colours[~(speed >= STATIC_SPEED)] = LAYER_COLOURS["unscored"]
            return colours
        if mode == "residual" and s.fit is not None:
            return colour_scale(s.residual[rows], EPE_STOPS)
        colours = np.tile(np.array(LAYER_COLOURS["source"], np.uint8), (len(rows), 1))
        if mode == "dynamic" and s.fit is not None:
            colours[s.fit.dynamic[rows]] = LAYER_COLOURS["moving"]
        return colours

    def _draw_boxes(self, boxes: np.ndarray | None = None, prob: np.ndarray | None = None) -> None:
        s = self._scene
        if boxes is None:
            if s is None or s.fit is None:
                self._remove("boxes")
                return
            boxes, prob = s.fit.boxes, s.fit.motion_prob
        if len(boxes) == 0:
            self._remove("boxes")
            return
        prob = np.asarray(prob, dtype=np.float64)
        dynamic = prob >= float(self.sliders["threshold"].value)
        if not self.static_boxes.value:
            boxes, prob, dynamic = boxes[dynamic], prob[dynamic], dynamic[dynamic]
            if len(boxes) == 0:
                self._remove("boxes")
                return
        points, colours = box_segments(boxes, dynamic, colour_scale(prob, PM_STOPS))
        self._handles["/pair/boxes"] = self.server.scene.add_line_segments(
            "/pair/boxes", points, colours, thickness=2.0, thickness_units="screen", visible=self._visible("boxes"))

    def _draw_all(self) -> None:
        s = self._scene
        ok1 = np.isfinite(s.pc1).all(axis=1)
        self._rows1 = even_subsample(ok1, self.max_points)
        rows2 = even_subsample(np.isfinite(s.pc2).all(axis=1), self.max_points)
        self._cloud("source", s.pc1[self._rows1], self._source_colours(self._rows1))
        self._cloud("target", s.pc2[rows2], LAYER_COLOURS["target"])
        if s.fit is None:
            for layer in ("warped", "boxes", "flow", "preview"):
                self._remove(layer)
            return
        flow = s.fit.flow
        warped_rows = self._rows1[np.isfinite(flow[self._rows1]).all(axis=1)]
        self._cloud("warped", s.pc1[warped_rows] + flow[warped_rows], LAYER_COLOURS["warped"])
        self._draw_boxes()
        seg, cols = flow_segments(s.pc1, flow, s.fit.dynamic, self.flow_vectors)
        if len(seg):
            self._handles["/pair/flow"] = self.server.scene.add_line_segments(
                "/pair/flow", seg, cols, thickness=1.5, thickness_units="screen", visible=self._visible("flow"))
        else:
            self._remove("flow")

    def show_pair(self, scene: PairScene) -> dict:
        """Draw ``scene`` (replacing whatever was shown) and its augmentation preview; returns
        ``{"nodes", "seconds", "preview"}``."""
        from sfl_core.metrics import evaluation_mask
        from sfl_core.preprocess import sample_indices

        t0 = time.perf_counter()
        with self._lock:
            self._scene = scene
            self._focus = None
            self._preview_rows = None
            if scene.fit is not None:
                region = evaluation_mask(scene.pc1, ground=scene.ground1)
                if region.any():
                    self._preview_rows = sample_indices(region, self.preview_points, seed=0)
            with self.server.atomic():
                self._draw_all()
            self.legend.content = legend_html(self.sliders["threshold"].value, self._scene_has_epe(), self.colour_mode.value)
            mode = self.colour_mode.value
            if (mode == "EPE" and not self._scene_has_epe()) or (mode in ("motion", "residual") and scene.fit is None):
                self._quiet = True
                self.colour_mode.value = "layer"
                self._quiet = False
                self.legend.content = legend_html(self.sliders["threshold"].value, self._scene_has_epe(), "layer")
            fit_text = "no fit yet" if scene.fit is None else (
                f"fit {scene.fit_id}: {len(scene.fit.boxes)} boxes, {scene.fit.n_kept} kept, "
                f"{int(scene.fit.dynamic.sum())} moving rows")
            self.pair_md.content = (f"**{html.escape(scene.project)} / pair {scene.pair_id}** "
                                    f"{html.escape(scene.name)}  \n{len(scene.pc1)} + {len(scene.pc2)} points; {fit_text}")
            self.progress.value = 0.0
            self.opt_md.content = ""
            preview = self._render_preview() if self._preview_rows is not None else None
            if preview is None:
                self._remove("preview")
                self.preview_md.content = "No preview: the pair has no fit yet." if scene.fit is None else \
                    "No preview: no scored row in the source."
                self.last_preview = None
        return {"nodes": self.node_names(), "seconds": time.perf_counter() - t0, "preview": preview}

    def clear(self) -> None:
        """Remove every ``/pair`` node; the view shows nothing."""
        with self._lock:
            self._scene = None
            self._preview_rows = None
            for name in list(self._handles):
                self._remove(name.rsplit("/", 1)[1])
            self.pair_md.content = "No pair open: pick one on the project page."
            self.last_preview = None

    def _redraw_boxes(self) -> None:
        with self._lock:
            if self._scene is not None and not self._quiet:
                self._draw_boxes()

    def _set_layer_visible(self, layer: str, visible: bool) -> None:
        with self._lock:
            handle = self._handles.get(f"/pair/{layer}")
            if handle is not None:
                handle.visible = visible

    def _set_point_size(self, size: float) -> None:
        with self._lock:
            for layer in ("source", "target", "warped", "preview"):
                handle = self._handles.get(f"/pair/{layer}")
                if handle is not None:
                    handle.point_size = size

    def _recolour_source(self) -> None:
        with self._lock:
            handle = self._handles.get("/pair/source")
            if handle is not None and self._scene is not None and not self._quiet:
                handle.colors = self._source_colours(self._rows1)
            self.legend.content = legend_html(self.sliders["threshold"].value, self._scene_has_epe(),
                                              self.colour_mode.value)

    def set_display(self, *, point_size: float | None = None, colour_mode: str | None = None,
                    layers: dict[str, bool] | None = None, static_boxes: bool | None = None) -> dict:
        """Change the display (the GUI controls follow); returns :meth:`display`."""
        if colour_mode is not None and colour_mode not in COLOUR_MODES:
            raise ValueError(f"colour_mode must be one of {', '.join(COLOUR_MODES)}, got {colour_mode!r}")
        unknown = sorted(set(layers or {}) - set(LAYERS))
        if unknown:
            raise ValueError(f"unknown layer {unknown[0]!r}; layers are {', '.join(LAYERS)}")
        if colour_mode == "EPE" and not self._scene_has_epe():
            raise ValueError("EPE colours need a pair with ground truth and a fit on screen")
        if colour_mode in ("motion", "residual") and (self._scene is None or self._scene.fit is None):
            raise ValueError(f"{colour_mode} colours need a labelled pair on screen")
        if point_size is not None:
            self.point_size.value = float(point_size)
        if colour_mode is not None:
            self.colour_mode.value = colour_mode
        for name, visible in (layers or {}).items():
            self.layer_boxes[name].value = bool(visible)
        if static_boxes is not None:
            self.static_boxes.value = bool(static_boxes)
        return self.display()

    # Augmentation preview.

    def set_sliders(self, values: dict) -> None:
        """Move the preview controls to ``values`` (keys of :data:`SLIDERS` and ``seed``, any
        subset) without triggering a GUI recomputation."""
        self._quiet = True
        try:
            if "variants" in values:
                self.sliders["variants"].value = int(values["variants"])
            for key, v in values.items():
                if key == "seed":
                    self.seed.value = int(v)
                elif key in self.sliders and key != "variants":
                    self.sliders[key].value = v
        finally:
            self._quiet = False

    def preview(self, values: dict | None = None) -> dict:
        """Set the controls to ``values`` (optional) and redraw the preview now; returns its stats
        (see :meth:`_render_preview`). ``ValueError`` when no pair with a fit is open or a value is
        out of range."""
        config = slider_config({**self.slider_values(), **(values or {})})  # validates first
        with self._lock:
            if self._scene is None or self._scene.fit is None:
                raise ValueError("the preview needs a labelled pair open in the viewer")
            if values:
                self.set_sliders(values)
                self._draw_boxes()
                self.legend.content = legend_html(self.sliders["threshold"].value, self._scene_has_epe(), self.colour_mode.value)
            if self._preview_rows is None:
                raise ValueError("the pair has no scored source row to preview")
            return self._render_preview(config)

    def _preview_from_gui(self) -> None:
        with self._lock:
            if self._scene is not None and self._preview_rows is not None:
                self._render_preview()

    def _render_preview(self, config=None) -> dict:
        """Draw ``/pair/preview`` for the current controls: ``{"n_points", "n_dynamic_rows",
        "n_dynamic_boxes", "threshold", "mean_flow_m", "seconds", "values"}``."""
        from sfl_core.augment import make_label

        t0 = time.perf_counter()
        values = self.slider_values()
        config = config or slider_config(values)
        s = self._scene
        variant = min(int(values["variant"]), int(values["variants"]) - 1)
        label = make_label(s.pc1, s.fit, config, seed=int(values["seed"]), variant=variant, rows=self._preview_rows)
        ok = label.valid
        colours = np.tile(np.array(LAYER_COLOURS["preview"], np.uint8), (int(ok.sum()), 1))
        colours[label.dynamic[ok]] = LAYER_COLOURS["preview_dynamic"]
        self._cloud("preview", label.pc2[ok], colours)
        speed = np.linalg.norm(label.flow[ok].astype(np.float64), axis=1)
        stats = {
            "n_points": int(ok.sum()), "n_dynamic_rows": int(label.dynamic.sum()),
            "n_dynamic_boxes": int(label.dynamic_boxes.sum()), "threshold": float(label.threshold),
            "mean_flow_m": float(speed.mean()) if len(speed) else 0.0,
            "seconds": time.perf_counter() - t0, "values": values, "drawn_at": time.time(),
        }
        self.last_preview = stats
        self.preview_md.content = (f"Preview (variant {variant} of seed {values['seed']}): {stats['n_points']} rows, "
                                   f"{stats['n_dynamic_rows']} moving in {stats['n_dynamic_boxes']} dynamic boxes, "
                                   f"{1000 * stats['seconds']:.0f} ms")
        return stats

    # Live optimisation.

    def live_session(self, total_iterations: int | None = None) -> LiveSession:
        """Start streaming an optimisation of the pair on screen (closes an earlier session). The
        session draws only while that pair stays on screen."""
        if self.live is not None:
            self.live.close()
        s = self._scene
        self.live = LiveSession(self, self.live_rate_hz, total_iterations,
                                pair=None if s is None else (s.project, s.pair_id))
        self.opt_md.content = "Optimising..."
        self.progress.value = 0.0
        self.progress.animated = True
        return self.live

    def _draw_live(self, step: dict, iterations: np.ndarray, losses: np.ndarray, total: int | None) -> None:
        with self._lock:
            if self._scene is None:
                return
            warped = np.asarray(step["warped"], dtype=np.float32)
            with self.server.atomic():
                self._cloud("warped", warped, LAYER_COLOURS["warped"])
                self._draw_boxes(np.asarray(step["boxes"]), np.asarray(step["motion_prob"]))
            it = int(step["iteration"])
            if len(iterations) >= 2:
                self.loss_plot.data = (iterations, losses)
            if total:
                self.progress.value = float(min(100.0, 100.0 * (it + 1) / total))
            self.opt_md.content = (f"iteration {it + 1}" + (f" / {total}" if total else "")
                                   + f", loss {float(step['loss']):.4g}, {len(step['boxes'])} boxes")

    def end_live(self, message: str) -> None:
        """Show how the optimisation ended (progress bar full, animation off)."""
        self.progress.animated = False
        self.progress.value = 100.0
        self.opt_md.content = html.escape(message)


def slider_config(values: dict):
    """The :class:`~sfl_core.augment.AugmentConfig` of the preview controls (keys of :data:`SLIDERS`) (``ValueError`` naming
    a slider out of range)."""
    from sfl_core.augment import AugmentConfig

    variants = values.get("variants", SLIDERS["variants"]["initial"])
    if isinstance(variants, bool) or int(variants) != variants:
        raise ValueError(f"slider variants must be an integer, got {variants!r}")
    return AugmentConfig.from_sliders(
        ego_rot_deg=float(values["ego_rot_deg"]), ego_trans_m=float(values["ego_trans_m"]),
        box_rot_deg=float(values["box_rot_deg"]), box_trans_m=float(values["box_trans_m"]),
        prob_noise=float(values["prob_noise"]), threshold=float(values["threshold"]), variants=int(variants),
    )
