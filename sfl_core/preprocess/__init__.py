"""Preprocessing of scan pairs: crop, ground removal, sampling, normals, and the stage that chains them."""

from .crop import crop_mask as crop_mask
from .ground import GroundParams as GroundParams
from .ground import ground_mask as ground_mask
from .normals import estimate_normals as estimate_normals
from .pipeline import PREPROCESS_PRESETS as PREPROCESS_PRESETS
from .pipeline import PreparedPair as PreparedPair
from .pipeline import PreprocessConfig as PreprocessConfig
from .pipeline import preprocess as preprocess
from .pipeline import resolve_config as resolve_config
from .sampling import sample_indices as sample_indices

__all__ = [
    "PREPROCESS_PRESETS",
    "GroundParams",
    "PreparedPair",
    "PreprocessConfig",
    "crop_mask",
    "estimate_normals",
    "ground_mask",
    "preprocess",
    "resolve_config",
    "sample_indices",
]
