"""The labeller's distance from a moved source point to the target scan (numpy side).

The optimiser's torch data term (``optimize._pair_sq``) and this function measure the same thing,
so that the ego initialisation, the residual seeds and the optimisation agree on what "explained"
means: point-to-plane along the target normal near a surface, point-to-point away from it.
"""

from __future__ import annotations

import numpy as np

from ..ops.knn import NNIndex


def plane_residual(
    pts: np.ndarray, index: NNIndex, tgt_normals: np.ndarray, *, mix: float, tau: float, slack: float = 0.2
) -> np.ndarray:
    """Truncated NN distance of ``pts (P,3)`` to the target, ``(P,)``, as in the optimiser.

    The neighbour in xyz, then ``sqrt(along^2 + max(0, tangential - slack)^2 + mix |d|^2)``
    capped at ``tau``: point-to-plane near a surface, point-to-point away from it.
    """
    _, idx = index.query(pts.astype(np.float64))
    d = pts - index.target[idx, :3]
    along = (d * tgt_normals[idx]).sum(1)
    full = (d * d).sum(1)
    beyond = np.maximum(np.sqrt(np.maximum(full - along * along, 0.0)) - slack, 0.0)
    return np.minimum(np.sqrt(along * along + beyond * beyond + mix * full), tau)
