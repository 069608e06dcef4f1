"""The auto-labeller (paper section 3.2): initial ego motion, anchors, the joint optimisation, and
the step from optimised boxes to a rigid flow for every row.

Importing this package does not import torch; :func:`sfl_core.labeller.optimize.optimize_motion`
and :func:`sfl_core.pipeline.estimate` do when called.
"""

from .fit import FIT_FORMAT_VERSION as FIT_FORMAT_VERSION
from .fit import MotionFit as MotionFit
from .fit import load_fit as load_fit
from .fit import save_fit as save_fit

__all__ = ["FIT_FORMAT_VERSION", "MotionFit", "load_fit", "save_fit"]
