"""The auto-labeller's configuration: one frozen record per step, and named presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ..preprocess.pipeline import PREPROCESS_PRESETS, PreprocessConfig
from .anchors import AnchorConfig
from .ego import EgoInitConfig
from .flow import KeepConfig
from .optimize import OptimizeConfig


@dataclass(frozen=True)
class PolishConfig:
    """Final ego refinement on the rows the fit calls static (point-to-plane ICP, Tukey kernel)."""

    enabled: bool = True
    """Refine the ego transform after the boxes are decided."""
    with_ground: bool = True
    """Use ground rows too: they pin down height, roll and pitch (measured: KITTI static EPE
    0.0088 -> 0.0052 m on 94-95, 0.021 -> 0.015 m on 198-199; neutral on the AV2 pairs)."""
    voxel: float = 0.15
    """Voxel size (m) both clouds are thinned to before the ICP."""
    distances: tuple[float, ...] = (0.3, 0.15, 0.08)
    """Correspondence distances (m) of the ICP stages."""
    iterations: int = 30
    """Iterations per stage."""
    tolerance: float = 1e-4
    """A stage stops once fitness and inlier RMSE change by less than this (relative). Measured:
    1e-4 takes 0.1-0.2 s off the polish against Open3D's 1e-6 at the same accuracy (the initial
    ego ICP keeps 1e-6: 1e-4 there lost the ego motion of one synthetic scene)."""
    crop_limit: float = 40.0
    """Only rows with max(|x|, |y|) below this (m) take part."""


@dataclass(frozen=True)
class LabellerConfig:
    """Everything ``estimate`` needs, step by step."""

    preprocess: PreprocessConfig = field(default_factory=lambda: PREPROCESS_PRESETS["argoverse2"])
    """Crop, ground removal, sampling and normals of both scans."""
    ego: EgoInitConfig = field(default_factory=EgoInitConfig)
    """Robust initial ego motion."""
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    """Anchor grid and residual seeds."""
    seeds: bool = True
    """Add residual-seeded boxes (with an initial motion) to the anchor grid."""
    optimize: OptimizeConfig = field(default_factory=OptimizeConfig)
    """The joint optimisation and its loss weights."""
    keep: KeepConfig = field(default_factory=KeepConfig)
    """Which boxes move their points in the final flow."""
    polish: PolishConfig = field(default_factory=PolishConfig)
    """Final ego refinement on static rows."""

    def to_dict(self) -> dict:
        """Plain nested dict (JSON-ready)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "LabellerConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        from ..preprocess.ground import GroundParams

        def build(cls, sub):
            try:
                return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in sub.items()})
            except TypeError as exc:
                raise ValueError(f"bad {cls.__name__} settings: {exc}") from None

        d = dict(d)
        pre = dict(d.pop("preprocess", {}))
        if "ground_params" in pre:
            pre["ground_params"] = build(GroundParams, pre["ground_params"])
        parts = {
            "preprocess": build(PreprocessConfig, pre),
            "ego": build(EgoInitConfig, d.pop("ego", {})),
            "anchors": build(AnchorConfig, d.pop("anchors", {})),
            "optimize": build(OptimizeConfig, d.pop("optimize", {})),
            "keep": build(KeepConfig, d.pop("keep", {})),
            "polish": build(PolishConfig, d.pop("polish", {})),
        }
        seeds = d.pop("seeds", True)
        if d:
            raise ValueError(f"unknown labeller settings: {', '.join(sorted(d))}")
        return LabellerConfig(seeds=seeds, **parts)


LABELLER_PRESETS: dict[str, LabellerConfig] = {
    "argoverse2": LabellerConfig(),
    "kitti": LabellerConfig(preprocess=PREPROCESS_PRESETS["kitti"]),
    "nuscenes": LabellerConfig(
        preprocess=PREPROCESS_PRESETS["nuscenes"],
        optimize=OptimizeConfig(eps_motion=0.04, w_yaw=0.25, w_mass=0.01),
        keep=KeepConfig(min_points=20),
    ),
    "fast": LabellerConfig(
        preprocess=replace(PREPROCESS_PRESETS["argoverse2"], n_points=2048),
        optimize=OptimizeConfig(iterations=60, nn_every=3, candidates_every=20),
        keep=KeepConfig(min_points=20),
    ),
}
"""Named presets: per dataset (``kitti``, ``argoverse2``, ``nuscenes``) and ``fast`` for tests."""


def resolve_labeller_config(config: "LabellerConfig | str") -> LabellerConfig:
    """A config, or the preset of that name (``ValueError`` listing the presets otherwise)."""
    if isinstance(config, LabellerConfig):
        return config
    if config not in LABELLER_PRESETS:
        raise ValueError(f"unknown labeller preset {config!r}; choose one of {', '.join(LABELLER_PRESETS)}")
    return LABELLER_PRESETS[config]
