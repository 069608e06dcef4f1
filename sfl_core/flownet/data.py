"""Training samples for the network: what a batch is made of, and where it comes from.

A training item is ``pc1 (n, 3)``, ``pc2 (n, 3)`` float32 (lidar frame, z up, metres) and, for
supervised training, ``flow (n, 3)`` (pc1's flow, in pc2's frame, ego motion included), with
``n = points`` (2048 by default). Two kinds of source feed it:

- :class:`LabelSamples`: labels on a real source scan (an ``sfl export`` through
  :class:`~sfl_core.augment.dataset.AugmentedFlowDataset`, exported or freshly augmented, or fits
  held in memory). The target of such a label is the source moved by the label's motions, row
  for row (the paper's synthesised target, ``pc2 = pc1 + flow``).
- :class:`PairSamples`: real scan pairs, the real second scan as target, with their ground-truth
  flow (supervised) or without any label (self-supervised).

Each item samples ``n`` rows of the source region for pc1 and, independently, ``n`` rows of the
target region for pc2 (``independent_pc2``; otherwise the same rows, for labels only). With
labels this matters: a target drawn on the same rows holds every point's exact destination, which
no real second scan does, and a network trained on it learns to look for exact copies.
Regions are finite rows with |x|, |y| < 35 m that are not ground (:func:`~sfl_core.metrics.evaluation_mask`):
labels bring the labeller's ground, pairs use a ground fitted here (:func:`scan_region`) so that
training sees what prediction sees, whatever ground masks a dataset ships.

Randomness: item ``i`` of epoch ``e`` draws from ``SeedSequence(seed, spawn_key=(e, i))`` (row
sampling and, for augmented labels, the augmentation), so a run is reproducible and a resumed
run draws what the uninterrupted one would have.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from ..augment.dataset import AugmentedFlowDataset, LabelSource
from ..metrics import evaluation_mask
from ..types import ScanPair


def scan_region(points: np.ndarray, ground: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool rows a network input may draw: finite, |x|, |y| < 35 m, not ground.

    points: (N, 3) lidar frame. ground: (N,) bool, or None to fit one
    (:func:`sfl_core.preprocess.ground.ground_mask`, the sectors method).
    """
    if ground is None:
        from ..preprocess.ground import ground_mask

        ground = ground_mask(points)
    return evaluation_mask(points, ground=np.asarray(ground, dtype=bool))


def draw_rows(region: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows (int64) of the True rows of ``region (N,) bool``: without replacement when there
    are enough, else all of them plus random repeats. ``ValueError`` when there are none."""
    pool = np.flatnonzero(region)
    if len(pool) == 0:
        raise ValueError("no usable rows (finite, non-ground, within 35 m)")
    if len(pool) >= n:
        return rng.choice(pool, size=n, replace=False)
    return rng.permutation(np.concatenate([pool, rng.choice(pool, size=n - len(pool), replace=True)]))


class LabelSamples:
    """Labelled samples from an :class:`~sfl_core.augment.dataset.AugmentedFlowDataset` (one
    item per dataset item; the dataset's own draws are keyed by a virtual epoch, so an item drawn
    twice in one training epoch gets two different augmentations). name: for messages."""

    labelled = True

    def __init__(self, dataset: AugmentedFlowDataset, name: str = "labels") -> None:
        self.dataset, self.name = dataset, name

    def __len__(self) -> int:
        return len(self.dataset)

    def sample(self, index: int, n: int, rng: np.random.Generator, *, draw: int = 0,
               independent_pc2: bool = True) -> dict:
        """Item ``index`` in draw ``draw``: ``n`` rows of its label for pc1 and flow, and ``n``
        rows of its synthesised target (other rows with ``independent_pc2``) for pc2."""
        self.dataset.set_epoch(draw)
        s = self.dataset.sample(index)
        pc1, pc2, flow = s["pc1"], s["pc2"], s["flow"]
        if not np.array_equal(s["pc2_order"], np.arange(len(pc1))):
            raise ValueError(f"{self.name}: the dataset shuffles pc2; LabelSamples needs it row-aligned")
        everything = np.ones(len(pc1), dtype=bool)
        r1 = draw_rows(everything, n, rng)
        r2 = draw_rows(everything, n, rng) if independent_pc2 else r1
        return {"pc1": pc1[r1], "pc2": pc2[r2], "flow": flow[r1]}


def label_source(fit, pair: ScanPair, *, name: str = "") -> LabelSource:
    """A fit and the pair it was made from as an augmentation source on the export's region: rows
    that are finite, within 35 m and not ground by the fit's own ground mask (the pair's when the
    fit has none)."""
    ground = fit.ground1 if fit.ground1 is not None else pair.ground1
    usable = evaluation_mask(pair.pc1, ground=None if ground is None else np.asarray(ground, dtype=bool))
    return LabelSource(fit=fit, points=np.ascontiguousarray(pair.pc1, dtype=np.float32), usable=usable,
                       name=name or pair.name)


@dataclass
class _PairArrays:
    pc1: np.ndarray
    pc2: np.ndarray
    region1: np.ndarray
    region2: np.ndarray
    flow: np.ndarray | None


class PairSamples:
    """Real pairs as training items, the real second scan as target.

    pairs: :class:`~sfl_core.types.ScanPair` list (lidar frame). supervised: serve each pair's
    ground-truth flow (every pair must have one, ``ValueError`` naming the pair otherwise); False
    serves no flow (self-supervised training). repeats: items per pair per epoch.
    """

    def __init__(self, pairs: list[ScanPair], *, supervised: bool, repeats: int = 1, name: str = "pairs") -> None:
        if not pairs:
            raise ValueError("PairSamples needs at least one pair")
        self.labelled, self.repeats, self.name = bool(supervised), int(repeats), name
        self.items: list[_PairArrays] = []
        for p in pairs:
            if supervised and not p.has_gt:
                raise ValueError(f"pair {p.name or p.source}: supervised training needs ground-truth flow "
                                 f"(its flow is {p.flow_kind!r})")
            region1, region2 = scan_region(p.pc1), scan_region(p.pc2)
            for which, region in (("source", region1), ("target", region2)):
                if not region.any():
                    raise ValueError(f"pair {p.name or p.source}: the {which} scan has no non-ground point within 35 m")
            self.items.append(_PairArrays(p.pc1, p.pc2, region1, region2, p.flow if supervised else None))

    def __len__(self) -> int:
        return len(self.items) * self.repeats

    def sample(self, index: int, n: int, rng: np.random.Generator, *, draw: int = 0,
               independent_pc2: bool = True) -> dict:
        """Item ``index``: ``n`` rows of the source region (and their flow) and ``n`` rows of the
        target region, drawn independently (a real target has no row-to-row correspondence)."""
        it = self.items[index % len(self.items)]
        r1, r2 = draw_rows(it.region1, n, rng), draw_rows(it.region2, n, rng)
        return {"pc1": it.pc1[r1], "pc2": it.pc2[r2], "flow": None if it.flow is None else it.flow[r1]}


class TrainingSet(Dataset):
    """The items of one training run: every source's items, ``points`` rows each (module docstring).

    sources: :class:`LabelSamples` / :class:`PairSamples`, all labelled or all unlabelled.
    samples_per_epoch: items per epoch (None: one pass over every source's items); the items of
    an epoch are its shuffled list of all items, repeated as needed. seed: base seed.
    Item ``i`` is a tuple of tensors ``(pc1 (n, 3), pc2 (n, 3), flow (n, 3))`` (zeros for flow
    when unlabelled) after :meth:`set_epoch`.
    """

    def __init__(self, sources, *, points: int, samples_per_epoch: int | None = None, seed: int = 0,
                 independent_pc2: bool = True) -> None:
        self.sources = list(sources)
        if not self.sources:
            raise ValueError("a training run needs at least one training source")
        kinds = {bool(s.labelled) for s in self.sources}
        if len(kinds) != 1:
            raise ValueError("training sources must all carry labels, or none of them")
        self.labelled = kinds.pop()
        self.points, self.seed, self.independent_pc2 = int(points), int(seed), bool(independent_pc2)
        self.offsets = np.cumsum([0] + [len(s) for s in self.sources])
        self.total = int(self.offsets[-1])
        self.length = self.total if samples_per_epoch is None else int(samples_per_epoch)
        self.epoch = 0
        self._order = self._epoch_order(0)

    def _epoch_order(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(epoch, 2**31)))
        reps = -(-self.length // self.total)
        return np.concatenate([rng.permutation(self.total) for _ in range(reps)])[: self.length]

    def set_epoch(self, epoch: int) -> None:
        """Draw the items of ``epoch`` from now on."""
        self.epoch = int(epoch)
        self._order = self._epoch_order(self.epoch)

    def __len__(self) -> int:
        return self.length

    def sample(self, i: int) -> dict:
        """Item ``i`` of the current epoch as numpy arrays (``flow`` None when unlabelled)."""
        if not 0 <= i < self.length:
            raise IndexError(f"item {i} is out of range for {self.length} items")
        item = int(self._order[i])
        k = int(np.searchsorted(self.offsets, item, side="right") - 1)
        src, local = self.sources[k], item - int(self.offsets[k])
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.epoch, i)))
        # A virtual epoch per pass over the items, so that an item repeated within an epoch draws anew.
        draw = self.epoch * (-(-self.length // self.total)) + i // self.total
        return src.sample(local, self.points, rng, draw=draw, independent_pc2=self.independent_pc2)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = self.sample(i)
        flow = s["flow"] if s["flow"] is not None else np.zeros_like(s["pc1"])
        return (torch.from_numpy(np.ascontiguousarray(s["pc1"], dtype=np.float32)),
                torch.from_numpy(np.ascontiguousarray(s["pc2"], dtype=np.float32)),
                torch.from_numpy(np.ascontiguousarray(flow, dtype=np.float32)))
