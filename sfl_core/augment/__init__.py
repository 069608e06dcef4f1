"""Global-local motion augmentation and exact pseudo-labels (paper sections 3.3-3.4).

    fit (MotionFit) --augment(config, seed, variant)--> AugmentedMotion --generate_labels--> Label

:func:`augment` draws noisy ego and box motions, :func:`generate_labels` warps the real source with
them (``flow = pc2 - pc1`` exactly). The torch training dataset lives in
:mod:`sfl_core.augment.dataset`; importing this package does not import torch.
"""

from .config import AUGMENT_PRESETS as AUGMENT_PRESETS
from .config import AugmentConfig as AugmentConfig
from .config import resolve_augment_config as resolve_augment_config
from .config import with_overrides as with_overrides
from .labels import AugmentedMotion as AugmentedMotion
from .labels import Label as Label
from .labels import augment as augment
from .labels import generate_labels as generate_labels
from .labels import label_variants as label_variants
from .labels import make_label as make_label
from .labels import warp_rows as warp_rows
from .noise import NoiseDraw as NoiseDraw
from .noise import variant_rng as variant_rng

__all__ = [
    "AUGMENT_PRESETS", "AugmentConfig", "AugmentedMotion", "Label", "NoiseDraw", "augment",
    "generate_labels", "label_variants", "make_label", "resolve_augment_config", "variant_rng",
    "warp_rows", "with_overrides",
]
