"""The auto-labeller (paper section 3.2), one module per step: the ego motion (``ego``: initial
estimate and final polish), ``anchors``, the joint optimisation (``optimize``), which boxes are
kept and which rows they take (``keep``), and the rigid flow for every row (``flow``); their
settings are in ``config``, the result and its file in ``fit``.

Importing this package does not import torch; :func:`sfl_core.labeller.optimize.optimize_motion`
and :func:`sfl_core.pipeline.estimate` do when called.
"""

from .fit import FIT_FORMAT_VERSION as FIT_FORMAT_VERSION
from .fit import MotionFit as MotionFit
from .fit import load_fit as load_fit
from .fit import save_fit as save_fit

__all__ = ["FIT_FORMAT_VERSION", "MotionFit", "load_fit", "save_fit"]
