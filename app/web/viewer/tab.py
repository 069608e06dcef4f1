"""One browser tab of a 3D view: :class:`Tab`, the viser client's own GUI and scene nodes.

Scene nodes, one per layer, named as paths (all under ``/pair``), in the client's own scene:

``/pair/source``   source scan, sensor frame 1 (layer colour, per-point EPE, the fit's moving rows,
                   motion or residual)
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
``/pair/network``  source moved by a trained network's flow (an evaluation shown beside the labels)

Clouds are sent in float32 (float16 would quantise by 3-6 cm at 32-128 m, the size of the 5 cm
accuracy threshold) with flat shading, so what is drawn is the layer's colour.

The GUI (folders Layers, Augmentation preview, Optimisation) is the client's own: its callbacks
tell the :class:`~app.web.viewer.view.View`, which keeps the values and makes every tab of the view
follow. Every method here runs under the view's lock.
"""

from __future__ import annotations

import html
from typing import TYPE_CHECKING, Any

import numpy as np

from .controls import COLOUR_MODES, LAYERS, SLIDERS
from .scene import LAYER_COLOURS, PM_STOPS, box_segments, colour_scale, even_subsample, flow_segments

if TYPE_CHECKING:
    from .view import View


class Tab:
    """The GUI and scene nodes of one viser client (browser tab) showing ``view``.

    client: a :class:`viser.ClientHandle` (its ``scene``, ``gui``, ``camera``, ``atomic()``).
    """

    def __init__(self, view: "View", client: Any) -> None:
        self.view, self.client = view, client
        self.client_id = int(client.client_id)
        self.handles: dict[str, Any] = {}
        self._rows1 = np.zeros(0, np.int64)
        self._quiet = False
        self._click_callback = None
        self.camera_target: dict | None = None
        """The last camera pose this tab was sent (``look_at``, ``position``), or None."""

    # GUI.

    def build(self) -> None:
        """Build the GUI from the view's values and draw the pair."""
        v, gui = self.view, self.client.gui
        d, sl = v.display, v.sliders
        gui.configure_theme(control_width="medium", show_share_button=False, brand_color=(31, 119, 180))
        gui.main_panel.dock_right()
        self.client.scene.set_up_direction("+z")
        self.pair_md = gui.add_markdown(v.pair_text())
        with gui.add_folder("Layers"):
            self.layer_boxes = {name: gui.add_checkbox(name.capitalize(), initial_value=d["layers"][name])
                                for name in LAYERS}
            self.static_boxes = gui.add_checkbox("Static boxes", initial_value=d["static_boxes"],
                                                 hint="Also draw the boxes below the threshold J (corner brackets).")
            self.point_size = gui.add_slider("Point size (m)", min=0.01, max=0.5, step=0.01,
                                             initial_value=d["point_size"])
            self.colour_mode = gui.add_dropdown("Source colours", COLOUR_MODES, initial_value=d["colour_mode"])
            self.legend = gui.add_html(v.legend())
        with gui.add_folder("Augmentation preview"):
            self.sliders = {key: gui.add_slider(spec["label"], min=spec["min"], max=spec["max"], step=spec["step"],
                                                initial_value=sl[key]) for key, spec in SLIDERS.items()}
            self.seed = gui.add_number("Seed", initial_value=int(sl["seed"]), min=0, max=2**32 - 1, step=1)
            self.preview_md = gui.add_markdown(v.preview_text)
        with gui.add_folder("Optimisation"):
            self.reoptimise_button = gui.add_button("Re-optimise")
            self.progress = gui.add_progress_bar(0.0)
            self.loss_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                ({"label": "iteration"}, {"label": "loss", "stroke": "#d62728", "width": 2}),
                title="loss", aspect=2.0,
            )
            self.opt_md = gui.add_markdown(v.opt_text)
        self._build_edit_folder()

        for name, box in self.layer_boxes.items():
            box.on_update(lambda e, name=name: self._from_gui(
                lambda: v.set_display(layers={name: bool(e.target.value)}, strict=False)))
        self.point_size.on_update(lambda e: self._from_gui(lambda: v.set_display(point_size=float(e.target.value))))
        self.static_boxes.on_update(lambda e: self._from_gui(
            lambda: v.set_display(static_boxes=bool(e.target.value))))
        self.colour_mode.on_update(lambda e: self._from_gui(
            lambda: v.set_display(colour_mode=str(e.target.value), strict=False)))
        for key, slider in self.sliders.items():
            slider.on_update(lambda e, key=key: self._from_gui(lambda: v.slider_moved(key, e.target.value)))
        self.seed.on_update(lambda e: self._from_gui(lambda: v.slider_moved("seed", e.target.value)))
        self.reoptimise_button.on_click(lambda e: self._reoptimise())
        self.draw_all()
        self.draw_selection()
        if v.focus is not None:
            self.look(v.focus)

    def _from_gui(self, fn) -> None:
        if not self._quiet:
            fn()

    def _reoptimise(self) -> None:
        self.opt_md.content = self.view.reoptimise()

    def _set_quietly(self, handle: Any, value: Any) -> None:
        self._quiet = True
        try:
            handle.value = value
        finally:
            self._quiet = False

    def apply_display(self, changed: set[str]) -> None:
        """Follow the view's display after a change (``changed``: ``point_size``, ``colour_mode``,
        ``static_boxes``, ``layer:NAME``)."""
        d = self.view.display
        for key in changed:
            if key.startswith("layer:"):
                name = key.split(":", 1)[1]
                self._set_quietly(self.layer_boxes[name], d["layers"][name])
                handle = self.handles.get(f"/pair/{name}")
                if handle is not None:
                    handle.visible = d["layers"][name]
        if "point_size" in changed:
            self._set_quietly(self.point_size, d["point_size"])
            for layer in ("source", "target", "warped", "preview", "network"):
                handle = self.handles.get(f"/pair/{layer}")
                if handle is not None:
                    handle.point_size = d["point_size"]
        if "static_boxes" in changed:
            self._set_quietly(self.static_boxes, d["static_boxes"])
            self.draw_boxes()
        if "colour_mode" in changed:
            self._set_quietly(self.colour_mode, d["colour_mode"])
            handle = self.handles.get("/pair/source")
            if handle is not None and self.view.scene is not None:
                handle.colors = self.view.source_colours(self._rows1)
        self.legend.content = self.view.legend()

    def apply_sliders(self, changed: set[str]) -> None:
        """Follow the view's preview controls after a change; the boxes follow the threshold."""
        sl = self.view.sliders
        for key in sorted(changed, key=lambda k: k != "variants"):  # the count before the shown variant
            self._set_quietly(self.seed if key == "seed" else self.sliders[key], sl[key])
        if "threshold" in changed:
            self.draw_boxes()
            self.legend.content = self.view.legend()


    # Editing GUI.

    def _build_edit_folder(self) -> None:
        from sfl_core.labeller.edit import BOX_TEMPLATES

        gui = self.client.gui
        with gui.add_folder("Edit boxes"):
            self.edit_md = gui.add_markdown("")
            self.pick_button = gui.add_button("Select a box in 3D", hint="Then click on a box in the view.")
            self.box_number = gui.add_number("Selected box", initial_value=-1, min=-1, max=100_000, step=1,
                                             hint="-1: none. The box list on the page selects too.")
            self.centre = gui.add_vector3("Centre x/y/z (m)", initial_value=(0.0, 0.0, 0.0), step=0.05)
            self.size = gui.add_vector3("Size l/w/h (m)", initial_value=(1.0, 1.0, 1.0), min=(0.05, 0.05, 0.05),
                                        max=(30.0, 30.0, 30.0), step=0.05)
            self.yaw = gui.add_number("Heading (deg)", initial_value=0.0, step=0.1)
            self.motion = gui.add_vector2("Motion dx/dy (m/frame)", initial_value=(0.0, 0.0), step=0.01,
                                          hint="Relative to the ego motion; or drag the box's ghost in the target.")
            self.turn = gui.add_number("Turn (deg/frame)", initial_value=0.0, step=0.1)
            self.fit_button = gui.add_button("Fit motion", hint="Re-fit the box's motion to the target, the box held.")
            self.refit_radius = gui.add_number("Re-fit radius (m)", initial_value=8.0, min=1.0, max=30.0, step=0.5)
            self.refit_button = gui.add_button("Re-fit around", hint="Search the region around the box for movers "
                                               "again, the boxes you edited held.")
            self.dynamic_button = gui.add_button("Dynamic")
            self.static_button = gui.add_button("Static")
            self.delete_button = gui.add_button("Delete", color="red")
            self.template = gui.add_dropdown("New box", tuple(BOX_TEMPLATES), initial_value="pedestrian")
            self.add_centre_button = gui.add_button("Add at the view centre")
            self.add_click_button = gui.add_button("Add at a clicked point")
            self.undo_button = gui.add_button("Undo")
            self.redo_button = gui.add_button("Redo")
            self.discard_button = gui.add_button("Discard edits")
        v = self.view
        self.box_number.on_update(lambda e: self._from_gui(
            lambda: self._act(lambda: v.select(None if int(e.target.value) < 0 else int(e.target.value)))))
        self.centre.on_update(lambda e: self._from_gui(lambda: self._edit_selected(
            lambda k: {"op": "set_box", "box": k, "x": e.target.value[0], "y": e.target.value[1],
                       "z": e.target.value[2]})))
        self.size.on_update(lambda e: self._from_gui(lambda: self._edit_selected(
            lambda k: {"op": "set_box", "box": k, "length": e.target.value[0], "width": e.target.value[1],
                       "height": e.target.value[2]})))
        self.yaw.on_update(lambda e: self._from_gui(lambda: self._edit_selected(
            lambda k: {"op": "set_box", "box": k, "yaw": float(np.radians(e.target.value))})))
        self.motion.on_update(lambda e: self._from_gui(lambda: self._edit_selected(self._motion_op)))
        self.turn.on_update(lambda e: self._from_gui(lambda: self._edit_selected(self._motion_op)))
        self.fit_button.on_click(lambda e: self._edit_selected(lambda k: {"op": "fit_motion", "box": k}))
        self.refit_button.on_click(lambda e: self._edit_selected(
            lambda k: {"op": "refit_around", "box": k, "radius": float(self.refit_radius.value)}))
        self.dynamic_button.on_click(lambda e: self._edit_selected(lambda k: {"op": "set_dynamic", "box": k}))
        self.static_button.on_click(lambda e: self._edit_selected(lambda k: {"op": "set_static", "box": k}))
        self.delete_button.on_click(lambda e: self._edit_selected(lambda k: {"op": "delete", "box": k}))
        self.add_centre_button.on_click(lambda e: self._add_box(tuple(self.client.camera.look_at)))
        self.add_click_button.on_click(lambda e: self._await_click("add"))
        self.pick_button.on_click(lambda e: self._await_click("pick"))
        self.undo_button.on_click(lambda e: self._act(v.undo))
        self.redo_button.on_click(lambda e: self._act(v.redo))
        self.discard_button.on_click(lambda e: self._act(v.discard))

    def _act(self, fn) -> None:
        """Run a view action from a GUI control; a refused one is shown, the server goes on."""
        try:
            fn()
        except ValueError as exc:
            self.edit_md.content = f"**Not done:** {html.escape(str(exc))}"

    def _edit_selected(self, make_op) -> None:
        k = self.view.selected
        if k is None:
            self.edit_md.content = "Select a box first (in 3D, by its number, or in the page's box list)."
            return
        self._act(lambda: self.view.edit([make_op(k)]))

    def _motion_op(self, k: int) -> dict:
        dx, dy = self.motion.value
        return {"op": "set_motion", "box": k, "dx": float(dx), "dy": float(dy), "dyaw": float(np.radians(self.turn.value))}

    def _add_box(self, at) -> None:
        self._act(lambda: self.view.edit([{"op": "add_box", "template": self.template.value,
                                           "x": float(at[0]), "y": float(at[1])}]))

    def _await_click(self, purpose: str) -> None:
        """The next click in the 3D view selects the box under it (``pick``) or places a new box
        there (``add``, on the ground under the clicked ray)."""
        scene = self.client.scene
        self.edit_md.content = "Click in the 3D view." if purpose == "add" else "Click on a box in the 3D view."

        if self._click_callback is not None:  # a second press replaces the waiting one
            scene.remove_click_callback(self._click_callback)

        @scene.on_click()
        def _clicked(event) -> None:
            scene.remove_click_callback(_clicked)
            self._click_callback = None
            origin, direction = event.ray_origin, event.ray_direction
            if origin is None or direction is None:
                return
            with self.view.lock:
                if purpose == "pick":
                    box = self.view.pick(origin, direction)
                    if box is None:
                        self.edit_md.content = "No box there."
                    else:
                        self._act(lambda: self.view.select(box))
                    return
                at = _ray_to_ground(np.asarray(origin, float), np.asarray(direction, float), self.view.scene)
                if at is None:
                    self.edit_md.content = "That click does not reach the ground."
                else:
                    self._add_box(at)

        self._click_callback = _clicked

    def draw_fit(self) -> None:
        """Redraw what depends on the fit (warped cloud, boxes, flow, source colours, the selected
        box) after an edit."""
        v = self.view
        s = v.scene
        self.pair_md.content = v.pair_text()
        if s is None or s.fit is None:
            return
        with self.client.atomic():
            handle = self.handles.get("/pair/source")
            if handle is not None and v.display["colour_mode"] != "layer":
                handle.colors = v.source_colours(self._rows1)
            self._draw_fit_layers()
            self.draw_selection()

    def draw_selection(self) -> None:
        """The selected box's handles (a gizmo at its place in the source, and its ghost at its
        place in the target), its fields, and the draft's line."""
        from sfl_core.labeller.flow import box_motion

        v = self.view
        s = v.scene
        k = v.selected
        d = v.draft.summary() if v.draft is not None else None
        state = (f"{d['n_ops']} unsaved edits of fit {d['base_fit_id']} (save them on the page)" if d and d["n_ops"]
                 else "No unsaved edits.")
        if d and d["stale"]:
            state += f" **{html.escape(d['stale'])}**"
        self.edit_md.content = state
        scene = self.client.scene
        for name in ("/edit/box", "/edit/ghost"):
            if k is None or s is None or s.fit is None:
                handle = self.handles.pop(name, None)
                if handle is not None and scene.get_handle_by_name(name) is handle:
                    handle.remove()
        self._set_quietly(self.box_number, -1 if k is None else k)
        if k is None or s is None or s.fit is None:
            return
        fit = s.fit
        b = fit.boxes[k].astype(np.float64)
        turn, dx, dy = box_motion(fit.ego_T, b, fit.box_T[k])
        self._set_quietly(self.centre, tuple(float(x) for x in b[:3]))
        self._set_quietly(self.size, tuple(float(x) for x in b[3:6]))
        self._set_quietly(self.yaw, float(np.degrees(b[6])))
        self._set_quietly(self.motion, (float(dx), float(dy)))
        self._set_quietly(self.turn, float(np.degrees(turn)))
        T = fit.box_T[k] if fit.kept[k] else fit.ego_T
        c2 = (T @ np.append(b[:3], 1.0))[:3]
        yaw2 = b[6] + float(np.arctan2(T[1, 0], T[0, 0]))
        reach = float(max(1.0, 0.6 * max(b[3], b[4])))
        for name, centre, yaw, colour in (("/edit/box", b[:3], b[6], (255, 200, 0)), ("/edit/ghost", c2, yaw2, (0, 200, 255))):
            handle = scene.add_transform_controls(name, scale=reach, position=tuple(centre), wxyz=_yaw_quat(yaw),
                                                  disable_sliders=True, depth_test=False)
            scene.add_box(f"{name}/outline", color=colour, dimensions=tuple(b[3:6]), wireframe=True)
            self.handles[name] = handle
            handle.on_update(lambda e, name=name: self._dragged(name) if getattr(e, "phase", "end") == "end" else None)
        n_rows = int((fit.point_box == k).sum())
        self.edit_md.content = (f"Box {k}: {'moving' if fit.kept[k] else 'static'}, P_M {fit.motion_prob[k]:.2f}, "
                                f"{n_rows} rows. Drag the yellow handle to move or turn it, the blue ghost (its "
                                f"place in the target) to set its motion.  \n{state}")

    def _dragged(self, name: str) -> None:
        v = self.view
        handle = self.handles.get(name)
        k = v.selected
        if handle is None or k is None or v.scene is None or v.scene.fit is None:
            return
        fit = v.scene.fit
        pos = np.asarray(handle.position, dtype=np.float64)
        yaw = _quat_yaw(np.asarray(handle.wxyz, dtype=np.float64))
        if name == "/edit/box":
            op = {"op": "set_box", "box": k, "x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2]), "yaw": yaw}
        else:  # the ghost: where the box is in the target is its motion relative to the ego motion
            b = fit.boxes[k].astype(np.float64)
            c_e = (fit.ego_T @ np.append(b[:3], 1.0))[:3]
            ego_yaw = float(np.arctan2(fit.ego_T[1, 0], fit.ego_T[0, 0]))
            turn = float(np.angle(np.exp(1j * (yaw - b[6] - ego_yaw))))
            op = {"op": "set_motion", "box": k, "dx": float(pos[0] - c_e[0]), "dy": float(pos[1] - c_e[1]),
                  "dyaw": turn}
        self._act(lambda: v.edit([op]))

    # Scene.

    def node_names(self) -> list[str]:
        """Names of this tab's scene nodes that are still in its scene."""
        scene = self.client.scene
        return [n for n, h in self.handles.items() if scene.get_handle_by_name(n) is h]

    def _visible(self, layer: str) -> bool:
        return bool(self.view.display["layers"][layer])

    def _cloud(self, layer: str, points: np.ndarray, colours) -> None:
        """Draw cloud ``/pair/LAYER``: update the node in place when it has as many points (one
        message per changed array), else replace it."""
        name = f"/pair/{layer}"
        points = np.ascontiguousarray(points, dtype=np.float32)
        colours = np.asarray(colours, dtype=np.uint8)
        if colours.ndim == 1:
            colours = np.broadcast_to(colours, points.shape)
        scene = self.client.scene
        handle = self.handles.get(name)
        if handle is not None and scene.get_handle_by_name(name) is handle and handle.points.shape == points.shape:
            handle.points = points
            handle.colors = colours
            return
        self.handles[name] = scene.add_point_cloud(
            name, points, np.ascontiguousarray(colours), point_size=float(self.view.display["point_size"]),
            precision="float32", point_shading="flat", visible=self._visible(layer),
        )

    def _remove(self, layer: str) -> None:
        name = f"/pair/{layer}"
        handle = self.handles.pop(name, None)
        if handle is not None and self.client.scene.get_handle_by_name(name) is handle:
            handle.remove()

    def draw_boxes(self, boxes: np.ndarray | None = None, prob: np.ndarray | None = None) -> None:
        """Draw ``/pair/boxes``: the fit's boxes, or ``boxes`` / ``prob`` of a streamed step."""
        s = self.view.scene
        if boxes is None:
            if s is None or s.fit is None:
                self._remove("boxes")
                return
            boxes, prob = s.fit.boxes, s.fit.motion_prob
        prob = np.asarray(prob, dtype=np.float64)
        dynamic = self.view.dynamic_of(prob)
        if not self.view.display["static_boxes"]:
            boxes, prob, dynamic = boxes[dynamic], prob[dynamic], dynamic[dynamic]
        if len(boxes) == 0:
            self._remove("boxes")
            return
        points, colours = box_segments(boxes, dynamic, colour_scale(prob, PM_STOPS))
        self.handles["/pair/boxes"] = self.client.scene.add_line_segments(
            "/pair/boxes", points, colours, thickness=2.0, thickness_units="screen", visible=self._visible("boxes"))

    def draw_preview(self) -> None:
        """Draw the view's preview cloud (or remove it when the view has none)."""
        cloud = self.view.preview_cloud
        if cloud is None:
            self._remove("preview")
        else:
            self._cloud("preview", *cloud)
        self.preview_md.content = self.view.preview_text

    def draw_all(self) -> None:
        """Draw the view's pair (replacing whatever this tab showed) and its texts."""
        v = self.view
        s = v.scene
        self.pair_md.content = v.pair_text()
        self.legend.content = v.legend()
        self._set_quietly(self.colour_mode, v.display["colour_mode"])
        self.opt_md.content = v.opt_text
        self.progress.value = 0.0
        with self.client.atomic():
            if s is None:
                for name in list(self.handles):
                    self._remove(name.rsplit("/", 1)[1])
                self.preview_md.content = ""
                return
            limit = v.viewer.max_points
            self._rows1 = even_subsample(np.isfinite(s.pc1).all(axis=1), limit)
            rows2 = even_subsample(np.isfinite(s.pc2).all(axis=1), limit)
            self._cloud("source", s.pc1[self._rows1], v.source_colours(self._rows1))
            self._cloud("target", s.pc2[rows2], LAYER_COLOURS["target"])
            if s.fit is None:
                for layer in ("warped", "boxes", "flow", "preview"):
                    self._remove(layer)
                self.preview_md.content = v.preview_text
                self._draw_network_layer()
                return
            self._draw_fit_layers()
            self.draw_preview()
            self._draw_network_layer()

    def _draw_network_layer(self) -> None:
        v = self.view
        s, n = v.scene, v.network
        if s is None or n is None:
            self._remove("network")
        else:
            rows = self._rows1[np.isfinite(n["flow"][self._rows1]).all(axis=1)]
            self._cloud("network", s.pc1[rows] + n["flow"][rows], LAYER_COLOURS["network"])

    def draw_network(self, *, colours: bool = False) -> None:
        """Draw ``/pair/network``: the source warped by the shown evaluation's network flow (or
        remove it); ``colours``: also refresh the source colours and the legend (a new evaluation)."""
        v = self.view
        s = v.scene
        with self.client.atomic():
            self._draw_network_layer()
            if colours:
                self._set_quietly(self.colour_mode, v.display["colour_mode"])
                handle = self.handles.get("/pair/source")
                if handle is not None and s is not None:
                    handle.colors = v.source_colours(self._rows1)
                self.legend.content = v.legend()

    def _draw_fit_layers(self) -> None:
        """The layers the fit makes: the warped source, the boxes and the flow vectors."""
        s = self.view.scene
        flow = s.fit.flow
        warped_rows = self._rows1[np.isfinite(flow[self._rows1]).all(axis=1)]
        self._cloud("warped", s.pc1[warped_rows] + flow[warped_rows], LAYER_COLOURS["warped"])
        self.draw_boxes()
        seg, cols = flow_segments(s.pc1, flow, s.fit.dynamic, self.view.viewer.flow_vectors)
        if len(seg):
            self.handles["/pair/flow"] = self.client.scene.add_line_segments(
                "/pair/flow", seg, cols, thickness=1.5, thickness_units="screen", visible=self._visible("flow"))
        else:
            self._remove("flow")

    def camera(self) -> dict | None:
        """Where this tab's browser says its camera is (``look_at``, ``position``), or None before
        it has said."""
        try:
            cam = self.client.camera
            return {"look_at": [float(x) for x in cam.look_at], "position": [float(x) for x in cam.position]}
        except (AssertionError, AttributeError):
            return None

    def look(self, focus: dict) -> None:
        """Point this tab's camera as ``focus`` says (``look_at``, ``position``)."""
        with self.client.atomic():
            # Position first: viser's position setter shifts the look-at point with the camera.
            self.client.camera.position = tuple(focus["position"])
            self.client.camera.look_at = tuple(focus["look_at"])
        self.camera_target = {"look_at": list(focus["look_at"]), "position": list(focus["position"])}

    # Live optimisation.

    def live_started(self) -> None:
        self.opt_md.content = self.view.opt_text
        self.progress.value = 0.0
        self.progress.animated = True

    def draw_live(self, step: dict, iterations: np.ndarray, losses: np.ndarray, total: int | None) -> None:
        with self.client.atomic():
            self._cloud("warped", np.asarray(step["warped"], dtype=np.float32), LAYER_COLOURS["warped"])
            self.draw_boxes(np.asarray(step["boxes"]), np.asarray(step["motion_prob"]))
        if len(iterations) >= 2:
            self.loss_plot.data = (iterations, losses)
        if total:
            self.progress.value = float(min(100.0, 100.0 * (int(step["iteration"]) + 1) / total))
        self.opt_md.content = self.view.opt_text

    def end_live(self) -> None:
        self.progress.animated = False
        self.progress.value = 100.0
        self.opt_md.content = self.view.opt_text


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """The wxyz quaternion of a turn by ``yaw`` (rad) about +z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def _quat_yaw(wxyz: np.ndarray) -> float:
    """The heading (rad, about +z) of a wxyz quaternion (its tilt dropped)."""
    w, x, y, z = wxyz
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _ray_to_ground(origin: np.ndarray, direction: np.ndarray, scene) -> tuple[float, float] | None:
    """Where a click ray meets the ground (the median height of the source's ground rows, else
    z = -1.7 m below the sensor): ``(x, y)``, or None for a ray that does not go down."""
    z = -1.7
    if scene is not None and scene.ground1 is not None and scene.ground1.any():
        z = float(np.nanmedian(scene.pc1[scene.ground1, 2]))
    if direction[2] >= -1e-6:
        return None
    t = (z - origin[2]) / direction[2]
    if t <= 0:
        return None
    p = origin + t * direction
    return float(p[0]), float(p[1])
