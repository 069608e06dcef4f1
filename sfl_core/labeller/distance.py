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
    # The result is at least (|d| - slack), so a neighbour farther than tau + slack can only give
    # tau: bounding the search there changes nothing and lets the tree prune.
    _, idx = index.query(pts.astype(np.float64), distance_upper_bound=tau + slack)
    found = idx < index.n
    out = np.full(len(pts), float(tau))
    i = idx[found]
    d = pts[found] - index.target[i, :3]
    along = (d * tgt_normals[i]).sum(1)
    full = (d * d).sum(1)
    beyond = np.maximum(np.sqrt(np.maximum(full - along * along, 0.0)) - slack, 0.0)
    out[found] = np.minimum(np.sqrt(along * along + beyond * beyond + mix * full), tau)
    return out
