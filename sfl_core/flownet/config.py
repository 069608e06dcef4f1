"""How a network is trained: :class:`TrainConfig` and the named presets in :data:`TRAIN_PRESETS`.

Imports neither torch nor numpy, so the command line can list and check presets cheaply.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

LOSSES: tuple[str, ...] = ("epe", "l1")
MODES: tuple[str, ...] = ("augment", "exported")


def _positive_int(name: str, value, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"train config {name} must be a positive integer, got {value!r}")


def _non_negative(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"train config {name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """One training run's settings (a run folder's ``config.json`` holds them)."""

    model: str = "default"
    """Network size: a :data:`sfl_core.flownet.model.FLOWNET_PRESETS` name (``default``, ``tiny``)."""
    points: int = 2048
    """Points per cloud in every training item and every forward pass at prediction time."""
    batch_size: int = 4
    """Items per optimiser step."""
    epochs: int = 20
    """Epochs to train (a resumed run continues up to this many)."""
    samples_per_epoch: int | None = None
    """Items per epoch (the budget); None: one pass over every training item (an export's
    samples, or pairs x variants in augment mode)."""
    lr: float = 1e-3
    """Adam learning rate at the start; it follows a cosine down to ``lr * lr_final_ratio``."""
    lr_final_ratio: float = 0.1
    """Learning rate at the last step, as a fraction of ``lr``, in [0, 1]."""
    weight_decay: float = 0.0
    """Adam's L2 weight decay."""
    grad_clip: float = 5.0
    """Clip the gradient's global norm to this (0: no clipping)."""
    loss: str = "epe"
    """Supervised loss: ``epe`` (mean end-point error) or ``l1`` (mean absolute coordinate error)."""
    self_supervised: bool = False
    """Train without labels: Chamfer of pc1 + flow to pc2 plus smoothness (needs real pairs as
    sources; an export's targets are made from its labels)."""
    rigid_weight: float = 0.5
    """Weight of the loss on the rigid stage (truncated end-point error, or a tight Chamfer)."""
    rigid_truncate_m: float = 1.0
    """Cap of each point's end-point error in the supervised rigid-stage loss, metres."""
    smooth_weight: float = 1.0
    """Weight of the smoothness term (self-supervised)."""
    smooth_k: int = 8
    """Neighbours of the smoothness term (self-supervised)."""
    chamfer_truncate_m: float = 2.0
    """Cap of each point's Chamfer distance (self-supervised), metres."""
    mode: str = "augment"
    """Export sources: ``augment`` (a fresh global-local augmentation of each pair's fit per item)
    or ``exported`` (the export's samples as written)."""
    augment: str | None = None
    """Augmentation preset in augment mode (``paper``, ``traditional``, ``none``); None: the export's own."""
    independent_pc2: bool = True
    """Draw pc2's rows independently of pc1's (see :mod:`sfl_core.flownet.data`)."""
    val_every: int = 1
    """Validate every this many epochs (and after the last)."""
    val_max_rows: int | None = 8192
    """Rows scored per validation pair each epoch (a fixed random subset of its scoring region;
    None: all of them, as ``sfl evaluate`` does)."""
    seed: int = 0
    """Seed of the weights, the item order, the row sampling and the augmentations."""
    threads: int = 2
    """torch threads."""
    name: str = "custom"
    """Preset name, recorded with the run."""

    def __post_init__(self) -> None:
        for key in ("points", "batch_size", "epochs", "smooth_k", "val_every", "threads"):
            _positive_int(key, getattr(self, key))
        _positive_int("samples_per_epoch", self.samples_per_epoch, allow_none=True)
        _positive_int("val_max_rows", self.val_max_rows, allow_none=True)
        if self.points < 16:
            raise ValueError(f"train config points must be at least 16, got {self.points}")
        for key in ("lr", "weight_decay", "grad_clip", "rigid_weight", "rigid_truncate_m", "smooth_weight",
                    "chamfer_truncate_m"):
            _non_negative(key, getattr(self, key))
        if self.lr <= 0:
            raise ValueError(f"train config lr must be > 0, got {self.lr!r}")
        _non_negative("lr_final_ratio", self.lr_final_ratio)
        if self.lr_final_ratio > 1:
            raise ValueError(f"train config lr_final_ratio must be in [0, 1], got {self.lr_final_ratio!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"train config loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.mode not in MODES:
            raise ValueError(f"train config mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.augment is not None and not isinstance(self.augment, str):
            raise ValueError(f"train config augment must be a preset name or None, got {self.augment!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise ValueError(f"train config seed must be an integer in [0, 2^32), got {self.seed!r}")
        if not isinstance(self.model, str):
            raise ValueError(f"train config model must be a network preset name, got {self.model!r}")

    def to_dict(self) -> dict:
        """Plain dict of every field (JSON-ready)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown train config keys: {', '.join(unknown)}")
        return cls(**d)


#: Named presets. ``tiny``: a network of 3 k parameters on 256 points, two epochs of four items
#: (tests; seconds). ``default``: the 62 k-parameter network on 2048 points, 20 epochs over
#: the training items. ``ablation``: the budget of ``benchmarks/train_ablation.py``, fixed in
#: items so that every row of its table trains for the same number of optimiser steps: 8 epochs
#: of 48 items, batch 4 (96 steps, 384 items, about 2.5 minutes on two idle cores), validated
#: every other epoch.
TRAIN_PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(model="tiny", points=256, batch_size=2, epochs=2, samples_per_epoch=4, val_max_rows=512,
                        name="tiny"),
    "default": TrainConfig(name="default"),
    "ablation": TrainConfig(epochs=8, samples_per_epoch=48, lr=2e-3, val_every=2, val_max_rows=4096, name="ablation"),
}


def resolve_train_config(config: "TrainConfig | str") -> TrainConfig:
    """``config`` itself or the preset it names (``ValueError`` listing them otherwise)."""
    if isinstance(config, TrainConfig):
        return config
    if isinstance(config, str) and config in TRAIN_PRESETS:
        return TRAIN_PRESETS[config]
    raise ValueError(f"unknown training preset {config!r}; choose from {', '.join(TRAIN_PRESETS)}")


def with_overrides(config: "TrainConfig | str", **changes) -> TrainConfig:
    """A copy of ``config`` (or a preset) with the non-None ``changes`` applied, validated again."""
    base = resolve_train_config(config)
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"unknown train config keys: {', '.join(unknown)}")
    return replace(base, **{k: v for k, v in changes.items() if v is not None})
