"""Synthetic LiDAR scan pairs with exact ground truth: a spinning multi-beam LiDAR ray-cast against
a drawn street scene (ground, buildings, poles, parked and moving vehicles, pedestrians).

``simulate_pair("benchmark", seed=3)`` returns a :class:`SyntheticPair` whose ``pair`` is a
canonical :class:`~sfl_core.types.ScanPair` with exact flow (ego motion included), masks and
classes, plus the objects' boxes and transforms.
"""

from .lidar import LidarModel as LidarModel
from .scene import SCENE_PRESETS as SCENE_PRESETS
from .scene import SceneConfig as SceneConfig
from .scene import SyntheticPair as SyntheticPair
from .scene import simulate_pair as simulate_pair

__all__ = ["LidarModel", "SCENE_PRESETS", "SceneConfig", "SyntheticPair", "simulate_pair"]
