"""Robust weights of residuals for iteratively reweighted least squares."""

from __future__ import annotations

import numpy as np

__all__ = ["tukey_weights"]


def tukey_weights(r: np.ndarray, width: float) -> np.ndarray:
    """Tukey's biweight ``(1 - (r / width)^2)^2`` of residuals ``r`` (any shape, metres), 0 where
    ``|r| >= width``; same shape, float64 for float64 input."""
    return np.where(np.abs(r) < width, (1.0 - (r / width) ** 2) ** 2, 0.0)
