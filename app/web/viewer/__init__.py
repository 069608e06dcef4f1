"""The 3D view of the web tool (viser): :class:`Viewer` (the server and its open views),
:class:`View` (one review page's view of one pair), :class:`Tab` (one browser tab's GUI and
scene nodes), the controls (:mod:`.controls`), the arrays drawn (:mod:`.scene`) and the threads
(:mod:`.live`)."""

from .controls import COLOUR_MODES as COLOUR_MODES
from .controls import LAYERS as LAYERS
from .controls import PREVIEW_DEBOUNCE_S as PREVIEW_DEBOUNCE_S
from .controls import SLIDERS as SLIDERS
from .controls import slider_config as slider_config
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
from .server import Viewer as Viewer
from .server import parse_view_path as parse_view_path
from .tab import Tab as Tab
from .view import View as View

__all__ = [
    "COLOUR_MODES", "EPE_STOPS", "LAYERS", "LAYER_COLOURS", "LiveSession", "MOTION_STOPS", "PM_STOPS", "PREVIEW_DEBOUNCE_S",
    "PairScene", "SLIDERS", "Tab", "View", "Viewer", "box_segments", "colour_scale", "flow_segments", "legend_html",
    "load_pair_scene", "parse_view_path", "slider_config",
]
