"""One review page's 3D view: :class:`View`.

A view is bound to one pair for its whole life and addressed by a token; the review page opens it
(``POST .../pairs/{id}/view``) and its frame connects viser's websocket to the view's
:attr:`View.path`, so each browser tab draws its own pair whatever other reviewers open. The view
keeps its display settings, slider values, camera focus and preview on the server: a page reload
(the same token) or a reconnect finds them again. Every tab connected to the view (normally one;
a duplicated tab shares its token) is a :class:`~app.web.viewer.tab.Tab` and draws what the view
holds; a change made in one tab or through the API reaches all of them.

The view computes (colours, the augmented preview, the camera pose of a focused box); the tabs
draw. One lock guards the view's state and its tabs' drawing.
"""

from __future__ import annotations

import dataclasses
import html
import threading
import time
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import numpy as np

from .controls import COLOUR_MODES, LAYERS, SLIDERS, default_display, default_sliders, slider_config
from .draft import Draft
from .scene import EPE_STOPS, LAYER_COLOURS, MOTION_STOPS, STATIC_SPEED, PairScene, colour_scale, legend_html

if TYPE_CHECKING:
    from .server import Viewer
    from .tab import Tab


class View:
    """One review page's 3D view of pair ``pair_id`` of ``project`` (module docstring).

    viewer: the :class:`~app.web.viewer.server.Viewer` it belongs to (drawing limits, the
    debouncer, the re-optimise hook). token: the view's address, ``[A-Za-z0-9_-]{8,64}``.
    """

    def __init__(self, viewer: "Viewer", token: str, project: str, pair_id: int) -> None:
        self.viewer, self.token, self.project, self.pair_id = viewer, token, project, int(pair_id)
        self.lock = threading.RLock()
        self.scene: PairScene | None = None
        self.error: str | None = None
        self.display: dict = default_display()
        self.sliders: dict = default_sliders()
        self.focus: dict | None = None
        self.preview_rows: np.ndarray | None = None
        self.preview_cloud: tuple[np.ndarray, np.ndarray] | None = None
        self.last_preview: dict | None = None
        self.preview_text = ""
        self.opt_text = ""
        self.tabs: dict[int, "Tab"] = {}
        self.draft: Draft | None = None
        self.selected: int | None = None
        self.version = 0
        """Counts changes of the fit on screen (edits, undo, a new fit): pages poll it."""
        self._tracker = None
        self._state_cache: tuple | None = None
        self.network: dict | None = None
        """The evaluation shown beside the labels: ``{"evaluation", "flow" (N,3) float32, "row"}``
        (its report row for this pair), or None."""

    # Identity.

    @property
    def path(self) -> str:
        """The websocket path a tab of this view connects to: ``/view/PROJECT/PAIR/TOKEN``."""
        return f"/view/{quote(self.project, safe='')}/{self.pair_id}/{self.token}"

    def shows(self, project: str, pair_id: int) -> bool:
        """Whether this view is bound to pair ``pair_id`` of ``project``."""
        return self.project == project and self.pair_id == int(pair_id)

    def summary(self) -> dict:
        """``{"view", "project", "pair_id", "fit_id", "tabs"}``."""
        s = self.scene
        return {"view": self.token, "project": self.project, "pair_id": self.pair_id,
                "fit_id": None if s is None else s.fit_id, "tabs": len(self.tabs)}

    def info(self) -> dict:
        """What ``GET /api/viewer/views/{view}`` returns: the pair, the nodes its tabs show, display,
        sliders, focus, the last preview, the live stream and the number of connected tabs."""
        s = self.scene
        live = self.viewer.live_of(self.project, self.pair_id)
        return {
            **self.summary(), "path": self.path, "error": self.error, "focus": self.focus,
            "pair": None if s is None else {"project": s.project, "pair_id": s.pair_id, "name": s.name,
                                            "fit_id": s.fit_id, "has_gt": s.gt_flow is not None,
                                            "n_source": int(len(s.pc1)), "n_target": int(len(s.pc2))},
            "nodes": self.node_names(), "display": self.display_state(), "sliders": dict(self.sliders),
            "preview": self.last_preview,
            "live": None if live is None else {"updates": len(live.draws), "updates_per_s": live.rate()},
            "cameras": [tab.camera() for tab in list(self.tabs.values())],
        }

    def node_names(self) -> list[str]:
        """The scene nodes the view's tabs show (the union), sorted; [] while no tab is connected."""
        with self.lock:
            names: set[str] = set()
            for tab in self.tabs.values():
                names.update(tab.node_names())
            return sorted(names)

    def display_state(self) -> dict:
        """``{"point_size", "colour_mode", "static_boxes", "layers": {name: visible}, "network"}``
        (a copy; network: ``{"evaluation", "metrics", "labels"}`` of the evaluation shown, or None)."""
        d = self.display
        n = self.network
        network = None if n is None else {"evaluation": n["evaluation"], "metrics": n["row"].get("metrics"),
                                          "labels": n["row"].get("labels")}
        return {**d, "layers": dict(d["layers"]), "network": network}

    # Tabs.

    def attach(self, tab: "Tab") -> None:
        """Add a connected tab (it draws the view at once)."""
        with self.lock:
            tab.build()
            self.tabs[tab.client_id] = tab

    def detach(self, client_id: int) -> None:
        """Forget a tab whose browser left."""
        with self.lock:
            self.tabs.pop(client_id, None)

    def _each_tab(self, fn) -> None:
        live = self.viewer.connected_clients()
        for client_id, tab in list(self.tabs.items()):
            if client_id in live:
                fn(tab)
            else:  # the browser left; its disconnect callback has not run yet
                self.tabs.pop(client_id, None)

    # What is shown.

    def has_epe(self) -> bool:
        s = self.scene
        return s is not None and s.fit is not None and s.gt_flow is not None

    def can_colour(self, mode: str) -> bool:
        """Whether the pair on screen supports source colouring ``mode``."""
        if mode == "EPE":
            return self.has_epe()
        if mode in ("motion", "residual", "dynamic"):
            return self.scene is not None and self.scene.fit is not None
        if mode == "disagreement":
            return self.scene is not None and self.scene.fit is not None and self.network is not None
        return True

    def legend(self) -> str:
        return legend_html(float(self.sliders["threshold"]), self.has_epe(), self.display["colour_mode"],
                           network=None if self.network is None else self.network["evaluation"])

    def set_network(self, evaluation: str | None, flow: np.ndarray | None = None, row: dict | None = None) -> dict:
        """Show evaluation ``evaluation``'s network flow ``flow (N,3)`` (N = the source's rows) beside
        the labels, with its report ``row`` for this pair; None hides it. Returns :meth:`display_state`.
        ``ValueError`` when the pair is not on screen or the flow does not fit its source."""
        with self.lock:
            if evaluation is None:
                self.network = None
                if self.display["colour_mode"] == "disagreement":
                    self.display["colour_mode"] = "layer"
            else:
                s = self.scene
                if s is None:
                    raise ValueError(f"view {self.token} shows no pair yet ({self.error or 'not loaded'})")
                flow = np.asarray(flow, dtype=np.float32)
                if flow.shape != s.pc1.shape:
                    raise ValueError(f"the network flow has shape {flow.shape}; the source has {len(s.pc1)} rows")
                self.network = {"evaluation": evaluation, "flow": flow, "row": dict(row or {})}
            self._each_tab(lambda tab: tab.draw_network(colours=True))
            return self.display_state()

    @property
    def disagreement(self) -> np.ndarray | None:
        """(N,) float32 distance between the network's flow and the fit's per source row (NaN
        where either is not finite), or None without both."""
        s, n = self.scene, self.network
        if s is None or s.fit is None or n is None:
            return None
        return np.linalg.norm(n["flow"] - s.fit.flow, axis=1).astype(np.float32)

    def pair_text(self) -> str:
        """The markdown line naming the pair and its fit."""
        s = self.scene
        if s is None:
            return f"**Cannot show pair {self.pair_id} of {html.escape(self.project)}:** {html.escape(self.error or 'not loaded')}"
        fit_text = "no fit yet" if s.fit is None else (
            f"fit {s.fit_id}: {len(s.fit.boxes)} boxes, {s.fit.n_kept} kept, {int(s.fit.dynamic.sum())} moving rows")
        d = self.draft
        if d is not None and d.summary()["n_ops"]:
            fit_text += f"; **{d.summary()['n_ops']} unsaved edits** of fit {d.base_fit_id}"
            if d.stale:
                fit_text += f" ({html.escape(d.stale)})"
        return (f"**{html.escape(s.project)} / pair {s.pair_id}** {html.escape(s.name)}  \n"
                f"{len(s.pc1)} + {len(s.pc2)} points; {fit_text}")

    def source_colours(self, rows: np.ndarray) -> np.ndarray:
        """``(len(rows),3) uint8`` colours of source rows ``rows`` in the current colour mode (the
        layer colour where the pair cannot support the mode)."""
        s = self.scene
        mode = self.display["colour_mode"]
        if mode == "EPE" and self.has_epe():
            return colour_scale(s.epe[rows], EPE_STOPS)
        if mode == "motion" and s.fit is not None:
            speed = s.motion_speed[rows]
            colours = colour_scale(speed, MOTION_STOPS)
            colours[~(speed >= STATIC_SPEED)] = LAYER_COLOURS["unscored"]
            return colours
        if mode == "residual" and s.fit is not None:
            return colour_scale(s.residual[rows], EPE_STOPS)
        if mode == "disagreement":
            distance = self.disagreement
            if distance is not None:
                return colour_scale(distance[rows], EPE_STOPS)
        colours = np.tile(np.array(LAYER_COLOURS["source"], np.uint8), (len(rows), 1))
        if mode == "dynamic" and s.fit is not None:
            colours[s.fit.dynamic[rows]] = LAYER_COLOURS["moving"]
        return colours

    def dynamic_of(self, prob: np.ndarray) -> np.ndarray:
        """Which boxes of motion probabilities ``prob`` are dynamic at the threshold on screen."""
        return np.asarray(prob, dtype=np.float64) >= float(self.sliders["threshold"])

    def show(self, scene: PairScene) -> dict:
        """Show ``scene`` (this view's pair, perhaps with a newer fit) in every tab, with its
        augmentation preview: ``{"nodes", "seconds", "preview"}``."""
        from sfl_core.metrics import evaluation_mask
        from sfl_core.preprocess import sample_indices

        if not self.shows(scene.project, scene.pair_id):
            raise ValueError(f"view {self.token} shows pair {self.pair_id} of {self.project}, "
                             f"not pair {scene.pair_id} of {scene.project}")
        t0 = time.perf_counter()
        with self.lock:
            self.version += 1
            if self.draft is not None:
                if scene.fit_id == self.draft.base_fit_id:
                    self.draft.stale = None
                else:  # the pair got a new fit under the reviewer's edits: they stay on screen, unsaved
                    self.draft.stale = (f"the pair now has fit {scene.fit_id}; saving these edits will be refused, "
                                        "discard them to see it")
                scene = dataclasses.replace(scene, fit=self.draft.fit, fit_id=self.draft.base_fit_id,
                                            tracker=self.draft.tracker)
            elif self._tracker is not None and self.scene is not None and self.scene.pc1 is not scene.pc1:
                self._tracker = None
            if self.network is not None and self.network["flow"].shape != scene.pc1.shape:
                self.network = None  # the scan changed under the evaluation
            self.scene, self.error = scene, None
            if self.selected is not None and (scene.fit is None or self.selected >= len(scene.fit.boxes)):
                self.selected = None
            self.focus = None
            self.preview_rows = self.preview_cloud = self.last_preview = None
            if scene.fit is not None:
                region = evaluation_mask(scene.pc1, ground=scene.ground1)
                if region.any():
                    self.preview_rows = sample_indices(region, self.viewer.preview_points, seed=0)
            if not self.can_colour(self.display["colour_mode"]):
                self.display["colour_mode"] = "layer"
            self.opt_text = ""
            preview = self._render_preview(draw=False) if self.preview_rows is not None else None
            if preview is None:
                self.preview_text = ("No preview: the pair has no fit yet." if scene.fit is None
                                     else "No preview: no scored row in the source.")
            self._each_tab(lambda tab: tab.draw_all())
            return {"nodes": self.node_names(), "seconds": time.perf_counter() - t0, "preview": preview}

    def fail(self, message: str) -> None:
        """The pair cannot be shown (``message`` says why): the tabs say so and draw nothing."""
        with self.lock:
            self.scene, self.error = None, message
            self.preview_rows = self.preview_cloud = self.last_preview = None
            self._each_tab(lambda tab: tab.draw_all())

    # Display.

    def set_display(self, *, point_size: float | None = None, colour_mode: str | None = None,
                    layers: dict[str, bool] | None = None, static_boxes: bool | None = None,
                    strict: bool = True) -> dict:
        """Change the display of every tab of this view; returns :meth:`display_state`.
        ``strict`` (the API): ``ValueError`` for a colour mode the pair cannot show; from a tab's
        GUI such a mode is kept and the source falls back to its layer colour."""
        if colour_mode is not None and colour_mode not in COLOUR_MODES:
            raise ValueError(f"colour_mode must be one of {', '.join(COLOUR_MODES)}, got {colour_mode!r}")
        unknown = sorted(set(layers or {}) - set(LAYERS))
        if unknown:
            raise ValueError(f"unknown layer {unknown[0]!r}; layers are {', '.join(LAYERS)}")
        with self.lock:
            if strict and colour_mode == "EPE" and not self.has_epe():
                raise ValueError("EPE colours need a pair with ground truth and a fit on screen")
            if strict and colour_mode in ("motion", "residual") and (self.scene is None or self.scene.fit is None):
                raise ValueError(f"{colour_mode} colours need a labelled pair on screen")
            if strict and colour_mode == "disagreement" and not self.can_colour("disagreement"):
                raise ValueError("disagreement colours need a labelled pair on screen and an evaluation shown "
                                 "(PUT .../network)")
            changed: set[str] = set()
            d = self.display
            if point_size is not None and float(point_size) != d["point_size"]:
                d["point_size"] = float(point_size)
                changed.add("point_size")
            if colour_mode is not None and colour_mode != d["colour_mode"]:
                d["colour_mode"] = colour_mode
                changed.add("colour_mode")
            if static_boxes is not None and bool(static_boxes) != d["static_boxes"]:
                d["static_boxes"] = bool(static_boxes)
                changed.add("static_boxes")
            for name, visible in (layers or {}).items():
                if bool(visible) != d["layers"][name]:
                    d["layers"][name] = bool(visible)
                    changed.add(f"layer:{name}")
            if changed:
                self._each_tab(lambda tab: tab.apply_display(changed))
            return self.display_state()

    # Augmentation preview.

    def _store_sliders(self, values: dict) -> set[str]:
        changed = set()
        for key, v in values.items():
            if key not in SLIDERS and key != "seed":
                continue
            v = int(v) if key in ("seed", "variants", "variant") else float(v)
            if self.sliders[key] != v:
                self.sliders[key] = v
                changed.add(key)
        if self.sliders["variant"] > self.sliders["variants"] - 1:  # the shown variant stays below the count
            self.sliders["variant"] = int(self.sliders["variants"]) - 1
            changed.add("variant")
        if changed:
            self._each_tab(lambda tab: tab.apply_sliders(changed))
        return changed

    def slider_moved(self, key: str, value: Any) -> None:
        """A tab's GUI moved slider ``key`` (or the seed): every tab follows, the boxes follow the
        threshold at once, and the preview is recomputed once the sliders rest."""
        with self.lock:
            changed = self._store_sliders({key: value})
        if changed:
            self.viewer.debounce(self.token, self._preview_from_gui)

    def preview(self, values: dict | None = None) -> dict:
        """Set the controls to ``values`` (optional, any subset) and redraw the preview now; returns
        its stats (see :meth:`_render_preview`). ``ValueError`` when the pair has no fit or a value is
        out of range (the controls are then left alone)."""
        config = slider_config({**self.sliders, **(values or {})})  # validates first
        with self.lock:
            if self.scene is None or self.scene.fit is None:
                raise ValueError("the preview needs a labelled pair in the view")
            if values:
                self._store_sliders(values)
            if self.preview_rows is None:
                raise ValueError("the pair has no scored source row to preview")
            return self._render_preview(config)

    def _preview_from_gui(self) -> None:
        with self.lock:
            if self.scene is not None and self.scene.fit is not None and self.preview_rows is not None:
                self._render_preview()

    def _render_preview(self, config=None, *, draw: bool = True) -> dict:
        """Compute the augmented label for the current controls (and draw ``/pair/preview`` in
        every tab): ``{"n_points", "n_dynamic_rows", "n_dynamic_boxes", "threshold",
        "mean_flow_m", "seconds", "values", "drawn_at"}``."""
        from sfl_core.augment import make_label

        t0 = time.perf_counter()
        values = dict(self.sliders)
        config = config or slider_config(values)
        s = self.scene
        variant = min(int(values["variant"]), int(values["variants"]) - 1)
        label = make_label(s.pc1, s.fit, config, seed=int(values["seed"]), variant=variant, rows=self.preview_rows)
        ok = label.valid
        colours = np.tile(np.array(LAYER_COLOURS["preview"], np.uint8), (int(ok.sum()), 1))
        colours[label.dynamic[ok]] = LAYER_COLOURS["preview_dynamic"]
        self.preview_cloud = (np.ascontiguousarray(label.pc2[ok], dtype=np.float32), colours)
        speed = np.linalg.norm(label.flow[ok].astype(np.float64), axis=1)
        stats = {
            "n_points": int(ok.sum()), "n_dynamic_rows": int(label.dynamic.sum()),
            "n_dynamic_boxes": int(label.dynamic_boxes.sum()), "threshold": float(label.threshold),
            "mean_flow_m": float(speed.mean()) if len(speed) else 0.0,
            "seconds": time.perf_counter() - t0, "values": values, "drawn_at": time.time(),
        }
        self.preview_text = (f"Preview (variant {variant} of seed {values['seed']}): {stats['n_points']} rows, "
                             f"{stats['n_dynamic_rows']} moving in {stats['n_dynamic_boxes']} dynamic boxes, "
                             f"{1000 * stats['seconds']:.0f} ms")
        if draw:
            self._each_tab(lambda tab: tab.draw_preview())
        self.last_preview = stats  # once drawn: a reader of drawn_at finds the nodes updated
        return stats

    # Camera.

    def focus_box(self, box: int) -> dict:
        """Point the cameras of this view's tabs at box ``box`` of the fit on screen, from above and
        behind it as the sensor sees it: ``{"box", "look_at", "position", "tabs"}``. ``ValueError``
        without a fit on screen or for a box the fit does not have."""
        with self.lock:
            s = self.scene
            if s is None or s.fit is None:
                raise ValueError("focusing a box needs a labelled pair on screen")
            if not 0 <= int(box) < len(s.fit.boxes):
                raise ValueError(f"box {box} is not a box of fit {s.fit_id} (it has {len(s.fit.boxes)})")
            centre = np.asarray(s.fit.boxes[int(box), :3], dtype=np.float64)
            away = centre[:2] / max(float(np.hypot(*centre[:2])), 1e-6)  # from the sensor towards the box
            reach = 4.0 + float(np.max(s.fit.boxes[int(box), 3:5]))
            position = centre + np.array([-away[0] * reach, -away[1] * reach, 0.6 * reach])
            self.focus = {"box": int(box), "look_at": centre.tolist(), "position": position.tolist(),
                          "tabs": len(self.tabs)}
            self._each_tab(lambda tab: tab.look(self.focus))
            return dict(self.focus)

    # Editing.

    def _tracker_of(self):
        from sfl_core.quality import QualityTracker

        if self._tracker is None:
            s = self.scene
            self._tracker = QualityTracker(s.pc1, s.pc2, ground=s.ground1)
        return self._tracker

    def _show_fit(self, fit) -> None:
        """Put ``fit`` (the draft's) on screen: the fit layers of every tab, the preview soon after."""
        self.version += 1
        self.scene = dataclasses.replace(self.scene, fit=fit, tracker=self._tracker_of())
        if self.selected is not None and self.selected >= len(fit.boxes):
            self.selected = None
        self._each_tab(lambda tab: tab.draw_fit())
        self.viewer.debounce(self.token, self._preview_from_gui)

    def edit(self, ops: list[dict]) -> dict:
        """Apply edit operations (:mod:`sfl_core.labeller.edit`) to the fit on screen, one undo
        step each; every tab redraws. Returns :meth:`draft_state` plus ``seconds``. ``ValueError``
        for a bad operation (the ones before it stay applied) or without a fit on screen."""
        t0 = time.perf_counter()
        with self.lock:
            s = self.scene
            if s is None or s.fit is None or s.fit_id is None:
                raise ValueError("editing needs a labelled pair in the view")
            if self.draft is None:
                self.draft = Draft(s.fit, s.fit_id, s.pc1, s.pc2, self._tracker_of(), capture=s.capture)
            try:
                for op in ops:
                    fit = self.draft.apply(op)
                    if isinstance(op, dict) and op.get("op") == "add_box":
                        self.selected = len(fit.boxes) - 1
            finally:
                self._show_fit(self.draft.fit)
            return {**self.draft_state(), "seconds": time.perf_counter() - t0}

    def undo(self) -> dict:
        """Step the draft back one operation (422 when there is none)."""
        return self._step(lambda d: d.undo(), "nothing to undo")

    def redo(self) -> dict:
        """Re-apply the last undone operation (422 when there is none)."""
        return self._step(lambda d: d.redo(), "nothing to redo")

    def _step(self, fn, empty: str) -> dict:
        t0 = time.perf_counter()
        with self.lock:
            if self.draft is None or not fn(self.draft):
                raise ValueError(empty)
            self._show_fit(self.draft.fit)
            return {**self.draft_state(), "seconds": time.perf_counter() - t0}

    def discard(self) -> dict:
        """Drop the draft: the view shows the pair's stored fit again (re-read from the project)."""
        with self.lock:
            self.draft = None
        try:
            self.show(self.viewer.load(self.project, self.pair_id))
        except Exception:  # the project cannot be read now: go back to the draft's base fit
            with self.lock:
                if self.scene is not None:
                    self.version += 1
                    self._each_tab(lambda tab: tab.draw_fit())
        return self.draft_state()

    def select(self, box: int | None) -> dict:
        """Select box ``box`` of the fit on screen for editing (None: no box); every tab shows its
        handles and fields. ``ValueError`` for a box the fit does not have."""
        with self.lock:
            s = self.scene
            if box is not None:
                if s is None or s.fit is None:
                    raise ValueError("selecting a box needs a labelled pair on screen")
                if not 0 <= int(box) < len(s.fit.boxes):
                    raise ValueError(f"box {box} is not a box of the fit on screen (it has {len(s.fit.boxes)})")
            self.selected = None if box is None else int(box)
            self._each_tab(lambda tab: tab.draw_selection())
            return self.draft_state()

    def pick(self, origin, direction) -> int | None:
        """The box a click ray (``origin``, ``direction``, world frame) hits first, by its outline
        in the source frame; None when it hits none."""
        from sfl_core.ops.boxes import points_in_boxes

        s = self.scene
        if s is None or s.fit is None or len(s.fit.boxes) == 0:
            return None
        o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        steps = o[None] + np.arange(0.0, 150.0, 0.05)[:, None] * d[None]  # along the ray, 5 cm apart
        inside = points_in_boxes(steps, s.fit.boxes)
        hit = inside[inside >= 0]
        return int(hit[0]) if len(hit) else None

    def draft_state(self) -> dict:
        """The fit on screen while it is edited: ``{"version", "fit_id", "selected", "draft"
        (None, or the operations so far with undo / redo), "quality", "outlier_share", "epe",
        "boxes" (the box list, :func:`sfl_core.quality.box_table`), "box" (the selected box's
        place, size, heading and motion)}``."""
        from sfl_core.labeller.flow import box_motion
        from sfl_core.quality import box_table

        with self.lock:
            s = self.scene
            # The review page polls this every second: score the fit once per change of what is on
            # screen, not once per poll (the box list scans every row of the pair).
            key = (self.version, self.selected, id(s), id(self.draft))
            if self._state_cache is not None and self._state_cache[0] == key:
                return dict(self._state_cache[1])
            out = {"version": self.version, "fit_id": None if s is None else s.fit_id, "selected": self.selected,
                   "draft": None if self.draft is None else self.draft.summary(),
                   "quality": None, "outlier_share": None, "epe": None, "boxes": [], "box": None}
            if s is None or s.fit is None:
                self._state_cache = (key, out)
                return dict(out)
            fit = s.fit
            report = self._tracker_of().report(fit)
            out["quality"] = _finite_or_none(report.quality)
            out["outlier_share"] = _finite_or_none(report.outlier_share)
            if s.gt_flow is not None:
                e = s.epe
                ok = np.isfinite(e) & (~s.ground1 if s.ground1 is not None else True)
                out["epe"] = float(e[ok].mean()) if ok.any() else None
            out["boxes"] = box_table(s.pc1, fit, s.pc2, ground=s.ground1, gt_flow=s.gt_flow, dt=s.dt, report=report)
            if self.selected is not None:
                k = self.selected
                b = fit.boxes[k]
                yaw, dx, dy = box_motion(fit.ego_T, b, fit.box_T[k])
                out["box"] = {"box": k, "centre": b[:3].tolist(), "size": b[3:6].tolist(), "yaw": float(b[6]),
                              "kept": bool(fit.kept[k]), "p_m": float(fit.motion_prob[k]),
                              "motion": {"dx": float(dx), "dy": float(dy), "dyaw": float(yaw)},
                              "n_points": int((fit.point_box == k).sum())}
            self._state_cache = (key, out)
            return dict(out)

    # Re-optimising.

    def reoptimise(self) -> str:
        """The "Re-optimise" button: start a job for this view's pair; the line the tab shows."""
        hook = self.viewer.on_reoptimise
        if hook is None:
            return "Re-optimising is not available here."
        try:
            job = hook(self.project, self.pair_id)
        except Exception as exc:  # shown to the reviewer; the server goes on
            return f"**Cannot re-optimise:** {html.escape(str(exc))}"
        return f"Re-optimising pair {self.pair_id} (job {job['id']})."

    def live_started(self) -> None:
        """An optimisation of this view's pair starts streaming: every tab says so."""
        with self.lock:
            self.opt_text = "Optimising..."
            self._each_tab(lambda tab: tab.live_started())

    def draw_live(self, step: dict, iterations: np.ndarray, losses: np.ndarray, total: int | None) -> None:
        """Draw one streamed optimiser step in every tab (boxes, warped sample, loss, progress)."""
        with self.lock:
            if self.scene is None:
                return
            it = int(step["iteration"])
            self.opt_text = (f"iteration {it + 1}" + (f" / {total}" if total else "")
                             + f", loss {float(step['loss']):.4g}, {len(step['boxes'])} boxes")
            self._each_tab(lambda tab: tab.draw_live(step, iterations, losses, total))

    def end_live(self, message: str) -> None:
        """Show how the optimisation ended (progress bar full, animation off)."""
        with self.lock:
            self.opt_text = html.escape(message)
            self._each_tab(lambda tab: tab.end_live())


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
