"""sfl_core: the scene flow auto-labelling library (numpy at its edges, torch inside).

The public surface is re-exported here. ``estimate`` needs torch and is imported on first use,
so ``import sfl_core`` stays light (the labeller's configs and presets import neither torch nor
open3d).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .augment import AUGMENT_PRESETS as AUGMENT_PRESETS
from .augment import AugmentConfig as AugmentConfig
from .augment import augment as augment
from .augment import generate_labels as generate_labels
from .errors import ScanFormatError as ScanFormatError
from .errors import SequenceError as SequenceError
from .frames import camera_to_lidar as camera_to_lidar
from .frames import lidar_to_camera as lidar_to_camera
from .io import consecutive_pairs as consecutive_pairs
from .io import load_pair as load_pair
from .io import load_scan as load_scan
from .io import load_sequence as load_sequence
from .io import save_pair as save_pair
from .labeller.config import LABELLER_PRESETS as LABELLER_PRESETS
from .labeller.config import LabellerConfig as LabellerConfig
from .labeller.fit import MotionFit as MotionFit
from .labeller.fit import load_fit as load_fit
from .labeller.fit import save_fit as save_fit
from .metrics import evaluation_mask as evaluation_mask
from .metrics import scene_flow_metrics as scene_flow_metrics
from .preprocess import PREPROCESS_PRESETS as PREPROCESS_PRESETS
from .preprocess import PreparedPair as PreparedPair
from .preprocess import PreprocessConfig as PreprocessConfig
from .preprocess import preprocess as preprocess
from .quality import box_table as box_table
from .quality import label_quality as label_quality
from .synthetic import SCENE_PRESETS as SCENE_PRESETS
from .synthetic import simulate_pair as simulate_pair
from .types import Scan as Scan
from .types import ScanPair as ScanPair

if TYPE_CHECKING:
    from .pipeline import estimate

_LAZY = {"estimate": ("sfl_core.pipeline", "estimate")}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'sfl_core' has no attribute {name!r}")


__all__ = [
    "AUGMENT_PRESETS", "AugmentConfig", "augment", "box_table", "generate_labels", "label_quality",
    "LABELLER_PRESETS", "LabellerConfig", "MotionFit", "PREPROCESS_PRESETS", "PreparedPair",
    "PreprocessConfig", "SCENE_PRESETS", "Scan", "ScanFormatError", "ScanPair", "SequenceError",
    "camera_to_lidar", "consecutive_pairs", "estimate", "evaluation_mask", "lidar_to_camera",
    "load_fit", "load_pair", "load_scan", "load_sequence", "preprocess", "save_fit", "save_pair",
    "scene_flow_metrics", "simulate_pair",
]
