"""The 3D view of the web tool (viser): :class:`Viewer` (the server, its GUI and drawing), the
arrays it draws (:mod:`.scene`) and its threads (:mod:`.live`)."""

from .gui import COLOUR_MODES as COLOUR_MODES
from .gui import LAYERS as LAYERS
from .gui import PREVIEW_DEBOUNCE_S as PREVIEW_DEBOUNCE_S
from .gui import SLIDERS as SLIDERS
from .gui import Viewer as Viewer
from .gui import slider_config as slider_config
from .live import LiveSession as LiveSession
from .scene import EPE_STOPS as EPE_STOPS
from .scene import LAYER_COLOURS as LAYER_COLOURS
from .scene import MOTION_STOPS as MOTION_STOPS
from .scene import PM_STOPS as PM_STOPS
from .scene import PairScene as PairScene
from .scene import box_segments as box_segments
from .scene import colour_scale as colour_scale
from .scene import flow_segments as flow_segments
from .scene import legend_html as legend_html
from .scene import load_pair_scene as load_pair_scene

__all__ = [
    "COLOUR_MODES", "EPE_STOPS", "LAYERS", "LAYER_COLOURS", "LiveSession", "MOTION_STOPS", "PM_STOPS", "PREVIEW_DEBOUNCE_S",
    "PairScene", "SLIDERS", "Viewer", "box_segments", "colour_scale", "flow_segments", "legend_html",
    "load_pair_scene", "slider_config",
]
