"""The controls of a 3D view, as data: the augmentation sliders, the layers and their defaults,
the source colourings, and the slider values' :class:`~sfl_core.augment.AugmentConfig`.

Shared by :class:`~app.web.viewer.view.View` (which keeps their values per review page) and
:class:`~app.web.viewer.tab.Tab` (which shows them in one browser tab's GUI).
"""

from __future__ import annotations

from typing import Any

from sfl_core.augment.config import SLIDER_LIMITS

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

LAYERS: tuple[str, ...] = ("source", "target", "warped", "boxes", "flow", "preview", "network")
DEFAULT_LAYERS: dict[str, bool] = {"source": False, "target": True, "warped": True, "boxes": True, "flow": True,
                                   "preview": False, "network": True}
"""What a reviewer sees first: the target, the source as the fit warps it, the moving boxes and
their rows' flow; the source and the augmentation preview are a tick away. ``network`` (the
source warped by a trained network's flow) is drawn only while an evaluation is shown."""
COLOUR_MODES: tuple[str, ...] = ("layer", "EPE", "dynamic", "motion", "residual", "disagreement")
"""Source colourings: the layer colour, per-point EPE (ground truth), the fit's moving rows, each
row's motion beyond the ego motion (static grey), each warped row's distance to the target, and
(with an evaluation shown) the distance between the network's flow and the fit's."""
DEFAULT_POINT_SIZE = 0.08
"""Point size (m) a new view starts with."""
PREVIEW_DEBOUNCE_S = 0.03
"""Quiet time after the last slider message before the preview is recomputed."""


def default_display() -> dict:
    """A new view's display: ``{"point_size", "colour_mode", "static_boxes", "layers"}``."""
    return {"point_size": DEFAULT_POINT_SIZE, "colour_mode": "layer", "static_boxes": False,
            "layers": dict(DEFAULT_LAYERS)}


def default_sliders() -> dict:
    """A new view's preview controls: every key of :data:`SLIDERS` plus ``seed``."""
    return {**{k: spec["initial"] for k, spec in SLIDERS.items()}, "seed": 0}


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
