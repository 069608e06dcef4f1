"""How labels are augmented: :class:`AugmentConfig` and the named presets in :data:`AUGMENT_PRESETS`.

Units are degrees for angles and metres for translations, as on the review tool's sliders. Every
noise term is symmetric about zero and bounded by its configured range ``r``:

- ``distribution="uniform"`` (the default, the paper's "noise within an appropriate range"): each
  term is uniform in ``[-r, r]``.
- ``distribution="gaussian"``: each term is a normal with ``sigma = r / 3``, truncated at ``+-r``
  (= 3 sigma), so the range is still a hard bound.

Translation ranges are per axis (x and y share the horizontal range, z has its own), in the
target frame (z up). The threshold ``J`` is always drawn uniformly in ``[threshold_min,
threshold_max]`` (equal bounds = a fixed J).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Literal

Distribution = Literal["uniform", "gaussian"]
AxisMode = Literal["vertical-dominant", "sphere"]
DISTRIBUTIONS: tuple[str, ...] = ("uniform", "gaussian")
AXIS_MODES: tuple[str, ...] = ("vertical-dominant", "sphere")

#: Upper bounds of the review tool's sliders; :class:`AugmentConfig` rejects values beyond them.
SLIDER_LIMITS: dict[str, float] = {
    "ego_rot_deg": 10.0,
    "ego_trans_m": 1.0,
    "box_rot_deg": 15.0,
    "box_trans_m": 2.0,
    "prob_noise": 0.3,
    "threshold": 1.0,
    "variants": 100,
}

# Ratios of the official ranges (1 / 5 deg, 0.05 / 0.2 m, 0.05 / 0.5 m) used by from_sliders.
_EGO_TILT_RATIO = 1.0 / 5.0
_EGO_VERTICAL_RATIO = 0.05 / 0.2
_BOX_VERTICAL_RATIO = 0.05 / 0.5
_JITTER_MAX_M = 0.1


def _check_range(name: str, value, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"augment config {name} must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"augment config {name} must be in [{lo:g}, {hi:g}], got {value:g}")


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the global (ego) and local (per-box) motion noise of eqs. 5-7 (see module docstring)."""

    ego_rot_deg: float = 5.0
    """Ego rotation noise about the vertical (z) axis, degrees, in [0, 10]. With
    ``ego_axis="sphere"`` it bounds the angle about any axis."""
    ego_rot_tilt_deg: float = 1.0
    """Ego rotation noise about the horizontal (x, y) axes, degrees, in [0, 10]
    (``ego_axis="vertical-dominant"`` only)."""
    ego_axis: AxisMode = "vertical-dominant"
    """Axis u of the ego rotation noise: ``"vertical-dominant"`` picks one of x, y, z with equal
    probability (the official scheme, applied about the z-up axes), ``"sphere"`` draws u uniformly
    on the unit sphere."""
    ego_trans_xy_m: float = 0.2
    """Ego translation noise on x and on y (each), metres, in [0, 1]."""
    ego_trans_z_m: float = 0.05
    """Ego translation noise on z, metres, in [0, 1]."""
    box_rot_deg: float = 5.0
    """Per-box rotation noise about the vertical axis through the box centre, degrees, in [0, 15]."""
    box_trans_xy_m: float = 0.5
    """Per-box translation noise on x and on y (each), metres, in [0, 2]."""
    box_trans_z_m: float = 0.05
    """Per-box translation noise on z, metres, in [0, 2]."""
    prob_noise: float = 0.1
    """Noise added to each motion probability before clipping to [0, 1], in [0, 0.3]."""
    threshold_min: float = 0.7
    """Lower bound of the motion threshold J, in [0, 1]; a box is dynamic when P*_M >= J."""
    threshold_max: float = 0.9
    """Upper bound of J, in [threshold_min, 1]; J is uniform between the two bounds."""
    jitter_m: float = 0.0
    """Per-coordinate noise added to every target point, metres, in [0, 0.1] (the
    ``traditional`` baseline; makes the flow non-rigid but still exactly pc2 - pc1)."""
    distribution: Distribution = "uniform"
    """Distribution of every noise term within its range: ``"uniform"`` or ``"gaussian"``."""
    variants: int = 60
    """Labels drawn per pair (per epoch in the training dataset), in [1, 100]."""
    name: str = "custom"
    """Preset name, recorded with every label."""

    def __post_init__(self) -> None:
        for f in ("ego_rot_deg", "ego_rot_tilt_deg"):
            _check_range(f, getattr(self, f), 0.0, SLIDER_LIMITS["ego_rot_deg"])
        for f in ("ego_trans_xy_m", "ego_trans_z_m"):
            _check_range(f, getattr(self, f), 0.0, SLIDER_LIMITS["ego_trans_m"])
        _check_range("box_rot_deg", self.box_rot_deg, 0.0, SLIDER_LIMITS["box_rot_deg"])
        for f in ("box_trans_xy_m", "box_trans_z_m"):
            _check_range(f, getattr(self, f), 0.0, SLIDER_LIMITS["box_trans_m"])
        _check_range("prob_noise", self.prob_noise, 0.0, SLIDER_LIMITS["prob_noise"])
        _check_range("threshold_min", self.threshold_min, 0.0, 1.0)
        _check_range("threshold_max", self.threshold_max, self.threshold_min, 1.0)
        _check_range("jitter_m", self.jitter_m, 0.0, _JITTER_MAX_M)
        if self.ego_axis not in AXIS_MODES:
            raise ValueError(f"augment config ego_axis must be one of {', '.join(AXIS_MODES)}, got {self.ego_axis!r}")
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(
                f"augment config distribution must be one of {', '.join(DISTRIBUTIONS)}, got {self.distribution!r}"
            )
        if isinstance(self.variants, bool) or not isinstance(self.variants, int) or not 1 <= self.variants <= 100:
            raise ValueError(f"augment config variants must be an integer in [1, 100], got {self.variants!r}")
        if not isinstance(self.name, str):
            raise ValueError(f"augment config name must be a string, got {self.name!r}")

    @property
    def threshold_fixed(self) -> bool:
        """True when J does not vary (``threshold_min == threshold_max``)."""
        return self.threshold_min == self.threshold_max

    @classmethod
    def from_sliders(
        cls,
        *,
        ego_rot_deg: float = 5.0,
        ego_trans_m: float = 0.2,
        box_rot_deg: float = 5.0,
        box_trans_m: float = 0.5,
        prob_noise: float = 0.1,
        threshold: float = 0.8,
        variants: int = 60,
        distribution: Distribution = "uniform",
        ego_axis: AxisMode = "vertical-dominant",
    ) -> "AugmentConfig":
        """Build a config from the review tool's seven sliders (one value each, fixed J).

        ego_rot_deg (0-10 deg) bounds the rotation about z and a fifth of it the tilt about x and y;
        ego_trans_m (0-1 m) bounds x and y and a quarter of it z; box_rot_deg (0-15 deg);
        box_trans_m (0-2 m) bounds x and y and a tenth of it z; prob_noise (0-0.3);
        threshold (0-1) is a fixed J; variants (1-100). These ratios are the official ones, so the
        defaults give the ``paper`` ranges with J fixed at 0.8. Out-of-range values raise
        ``ValueError`` naming the slider.
        """
        for name, value in (("ego_rot_deg", ego_rot_deg), ("ego_trans_m", ego_trans_m),
                            ("box_rot_deg", box_rot_deg), ("box_trans_m", box_trans_m),
                            ("prob_noise", prob_noise), ("threshold", threshold)):
            _check_range(f"slider {name}", value, 0.0, SLIDER_LIMITS[name])
        return cls(
            ego_rot_deg=float(ego_rot_deg), ego_rot_tilt_deg=float(ego_rot_deg) * _EGO_TILT_RATIO,
            ego_axis=ego_axis,
            ego_trans_xy_m=float(ego_trans_m), ego_trans_z_m=float(ego_trans_m) * _EGO_VERTICAL_RATIO,
            box_rot_deg=float(box_rot_deg),
            box_trans_xy_m=float(box_trans_m), box_trans_z_m=float(box_trans_m) * _BOX_VERTICAL_RATIO,
            prob_noise=float(prob_noise), threshold_min=float(threshold), threshold_max=float(threshold),
            distribution=distribution, variants=variants, name="sliders",
        )

    def to_dict(self) -> dict:
        """Plain dict of every field (JSON-ready)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AugmentConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown augment config keys: {', '.join(unknown)}")
        return cls(**d)


#: Named presets. ``paper``: the official ranges about the right axes, uniform draws, J uniform in
#: [0.7, 0.9] (as the official demo draws it). ``none``: no noise and J = 0, so every box the fit
#: kept moves its points and the label is exactly the fit's flow. ``traditional``: the
#: PointPWC-style baseline of the paper's table 4, one global random rotation (the ego rotation
#: noise, truncated Gaussian, 5 deg about z / 1 deg tilt as +-3 sigma) plus per-point jitter
#: (sigma 1 cm, truncated at 3 cm), no translation, box or probability noise; J fixed at 0.85,
#: the labeller's keep threshold.
AUGMENT_PRESETS: dict[str, AugmentConfig] = {
    "paper": AugmentConfig(name="paper"),
    "none": AugmentConfig(
        ego_rot_deg=0.0, ego_rot_tilt_deg=0.0, ego_trans_xy_m=0.0, ego_trans_z_m=0.0, box_rot_deg=0.0,
        box_trans_xy_m=0.0, box_trans_z_m=0.0, prob_noise=0.0, threshold_min=0.0, threshold_max=0.0,
        variants=1, name="none",
    ),
    "traditional": AugmentConfig(
        ego_rot_deg=5.0, ego_rot_tilt_deg=1.0, ego_trans_xy_m=0.0, ego_trans_z_m=0.0, box_rot_deg=0.0,
        box_trans_xy_m=0.0, box_trans_z_m=0.0, prob_noise=0.0, threshold_min=0.85, threshold_max=0.85,
        jitter_m=0.03, distribution="gaussian", name="traditional",
    ),
}


def resolve_augment_config(config: "AugmentConfig | str") -> AugmentConfig:
    """Return ``config`` itself or the preset it names; ``ValueError`` listing the presets otherwise."""
    if isinstance(config, AugmentConfig):
        return config
    if isinstance(config, str) and config in AUGMENT_PRESETS:
        return AUGMENT_PRESETS[config]
    raise ValueError(f"unknown augment config {config!r}; expected an AugmentConfig or one of "
                     f"{', '.join(AUGMENT_PRESETS)}")


def with_overrides(config: "AugmentConfig | str", **changes) -> AugmentConfig:
    """A copy of ``config`` (or a preset) with some fields changed, validated again."""
    base = resolve_augment_config(config)
    known = {f.name for f in fields(AugmentConfig)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"unknown augment config keys: {', '.join(unknown)}")
    return replace(base, **changes)
