"""Random draws of the augmentation noise (eqs. 5-6 of the paper), all from one ``numpy`` Generator.

Every draw is a standardised value ``s`` in ``[-1, 1]`` times its configured range, so for a given
seed changing one range (one slider of the review tool) rescales that term and leaves the others
unchanged. ``s`` is uniform, or a standard normal truncated at +-3 and divided by 3 (so
``sigma = range / 3``), as the config says. The draws are made in a fixed order (ego, threshold,
boxes, probabilities, jitter seed), so the ego noise does not depend on the number of boxes.

:func:`variant_rng` gives the Generator of variant ``v`` of seed ``s`` directly from
``SeedSequence(s, spawn_key=(v,))`` (numpy's ``SeedSequence(s).spawn(...)[v]``), so any variant
is reproducible on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ops.so3 import so3_exp
from .config import AugmentConfig

_TRUNCATION = 3.0


def _check_seed(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def variant_rng(seed: int, variant: int = 0) -> np.random.Generator:
    """The Generator of variant ``variant`` of ``seed`` (both non-negative integers)."""
    seed, variant = _check_seed("seed", seed), _check_seed("variant", variant)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(variant,)))


def standard_draws(rng: np.random.Generator, shape, distribution: str) -> np.ndarray:
    """Standardised noise ``s`` in ``[-1, 1]`` of the given shape (float64).

    ``"uniform"``: uniform in [-1, 1]. ``"gaussian"``: ``N(0, 1)`` truncated at +-3, divided by 3
    (exact truncated normal by the inverse CDF, so one draw per value).
    """
    if distribution == "uniform":
        return rng.uniform(-1.0, 1.0, size=shape)
    if distribution == "gaussian":
        from scipy.special import ndtr, ndtri

        lo = ndtr(-_TRUNCATION)
        u = rng.uniform(lo, 1.0 - lo, size=shape)
        return np.clip(ndtri(u) / _TRUNCATION, -1.0, 1.0)
    raise ValueError(f"unknown noise distribution {distribution!r}; expected uniform or gaussian")


@dataclass(frozen=True, eq=False)
class NoiseDraw:
    """One draw of every noise term for a fit with K boxes (all float64).

    ego_rotvec: (3,) rotation vector xi = a u of the ego noise M = exp(xi^), radians, source frame.
    ego_trans: (3,) delta_t added to the ego translation, metres, target frame.
    box_yaw: (K,) box rotation noise about the vertical axis through each box centre, radians.
    box_trans: (K,3) translation noise added to each box's own motion, metres, target frame.
    prob_noise: (K,) noise added to each motion probability (before clipping).
    threshold: the motion threshold J.
    jitter_seed: seed of the per-point jitter (used only when the config has jitter).
    """

    ego_rotvec: np.ndarray
    ego_trans: np.ndarray
    box_yaw: np.ndarray
    box_trans: np.ndarray
    prob_noise: np.ndarray
    threshold: float
    jitter_seed: int

    @property
    def ego_rotation(self) -> np.ndarray:
        """(3,3) float64 M = exp(xi^), by Rodrigues' formula."""
        return so3_exp(self.ego_rotvec)


def draw_ego_rotvec(rng: np.random.Generator, config: AugmentConfig) -> np.ndarray:
    """Rotation vector xi = a u (3,) float64 of the ego noise, radians (source frame, z up).

    ``vertical-dominant``: u is x, y or z with probability 1/3 each, a within +-ego_rot_tilt_deg
    about x or y and +-ego_rot_deg about z. ``sphere``: u uniform on the unit sphere, a within
    +-ego_rot_deg. Always consumes the same number of draws.
    """
    axis_index = int(rng.integers(3))
    v = rng.standard_normal(3)
    s = float(standard_draws(rng, (), config.distribution))
    if config.ego_axis == "sphere":
        norm = float(np.linalg.norm(v))
        u = v / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
        return u * np.deg2rad(s * config.ego_rot_deg)
    limits = (config.ego_rot_tilt_deg, config.ego_rot_tilt_deg, config.ego_rot_deg)
    xi = np.zeros(3)
    xi[axis_index] = np.deg2rad(s * limits[axis_index])
    return xi


def draw_noise(rng: np.random.Generator, config: AugmentConfig, n_boxes: int) -> NoiseDraw:
    """Draw every noise term for ``n_boxes`` boxes from ``rng`` (see :class:`NoiseDraw`)."""
    if n_boxes < 0:
        raise ValueError(f"n_boxes must be >= 0, got {n_boxes}")
    dist = config.distribution
    ego_rotvec = draw_ego_rotvec(rng, config)
    ego_scale = np.array([config.ego_trans_xy_m, config.ego_trans_xy_m, config.ego_trans_z_m])
    ego_trans = standard_draws(rng, 3, dist) * ego_scale
    threshold = float(rng.uniform(config.threshold_min, config.threshold_max))
    box_yaw = standard_draws(rng, n_boxes, dist) * np.deg2rad(config.box_rot_deg)
    box_scale = np.array([config.box_trans_xy_m, config.box_trans_xy_m, config.box_trans_z_m])
    box_trans = standard_draws(rng, (n_boxes, 3), dist) * box_scale
    prob_noise = standard_draws(rng, n_boxes, dist) * config.prob_noise
    jitter_seed = int(rng.integers(2**63 - 1))
    return NoiseDraw(ego_rotvec=ego_rotvec, ego_trans=ego_trans, box_yaw=box_yaw, box_trans=box_trans,
                     prob_noise=prob_noise, threshold=threshold, jitter_seed=jitter_seed)


def draw_jitter(jitter_seed: int, n_rows: int, config: AugmentConfig) -> np.ndarray:
    """Per-point jitter (n_rows, 3) float64 within +-config.jitter_m, from its own seed.

    Drawn for every row of the source file, so row r gets the same jitter whichever rows are
    labelled.
    """
    rng = np.random.default_rng(_check_seed("jitter_seed", jitter_seed))
    return standard_draws(rng, (n_rows, 3), config.distribution) * config.jitter_m
