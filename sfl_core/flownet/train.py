"""Training the scene flow network: the loop, its validation pass and its checkpoints.

    sources (data.LabelSamples / data.PairSamples) -> data.TrainingSet (points per cloud, items per epoch)
      -> per step: a batch -> SceneFlowNet -> losses.supervised_loss | losses.self_supervised_loss
         -> Adam (cosine learning rate, gradient clipping) -> on_progress({"kind": "step", ...})
      -> per epoch: validate() on pairs with ground truth -> run folder (run.py): metrics.jsonl,
         metrics.csv, last.pt, best.pt, plot.png, run.json -> on_progress({"kind": "epoch", ...})

Deterministic for a seed and a thread count: the weights are initialised from ``seed``, items
come from :class:`~sfl_core.flownet.data.TrainingSet` (a function of seed, epoch and index), and
validation samples its rows with fixed seeds. ``resume=True`` continues a run from its
``last.pt`` (model, optimiser, epoch, best so far) and draws exactly what the uninterrupted run
would have drawn, so it ends with the same weights.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..metrics import evaluation_mask
from ..types import ScanPair
from . import run as runfiles
from .config import TrainConfig, resolve_train_config
from .data import LabelSamples, PairSamples, TrainingSet
from .infer import predict_flow
from .losses import self_supervised_loss, supervised_loss
from .model import FlowNetConfig, SceneFlowNet, resolve_flownet_config
from .validate import pair_metrics, pool_metrics

#: Fields of a run's config that ``resume`` may change; any other difference is refused.
RESUMABLE_CHANGES: tuple[str, ...] = ("epochs", "threads", "val_every")


@dataclass(frozen=True)
class ValidationSet:
    """Pairs with ground-truth flow scored after each epoch. name: the set's name in the metrics
    (e.g. ``synthetic`` or ``real``); pairs: lidar-frame pairs; keys: one unique name per pair
    (default: the pairs' names)."""

    name: str
    pairs: tuple[ScanPair, ...]
    keys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.pairs:
            raise ValueError(f"validation set {self.name!r} has no pairs")
        for p in self.pairs:
            if not p.has_gt:
                raise ValueError(f"validation pair {p.name or p.source} has no ground-truth flow "
                                 f"(flow {p.flow_kind!r})")
        keys = self.keys or tuple(p.name or f"{self.name}[{k}]" for k, p in enumerate(self.pairs))
        if len(set(keys)) != len(keys) or len(keys) != len(self.pairs):
            raise ValueError(f"validation set {self.name!r}: pair names must be unique, got {list(keys)}")
        object.__setattr__(self, "keys", tuple(keys))


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, one metrics row per epoch (as metrics.jsonl),
    the best epoch, the parameter count and the wall time of this call."""

    run: Path
    rows: list[dict] = field(default_factory=list)
    best_epoch: int | None = None
    n_parameters: int = 0
    seconds: float = 0.0


def set_threads(threads: int) -> None:
    """Use ``threads`` torch threads (the inter-op pool only if it can still be set)."""
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:
        pass  # Only settable before the first parallel op of the process.


def learning_rate(config: TrainConfig, step: int, total: int) -> float:
    """The cosine schedule from ``lr`` at step 0 to ``lr * lr_final_ratio`` at the last step."""
    if total <= 1:
        return config.lr
    c = 0.5 * (1.0 + math.cos(math.pi * min(step, total - 1) / (total - 1)))
    return config.lr * (config.lr_final_ratio + (1.0 - config.lr_final_ratio) * c)


def validation_rows(pair: ScanPair, max_rows: int | None, seed: int) -> np.ndarray | None:
    """A fixed random subset of ``max_rows`` rows of the pair's scoring region (None: all rows)."""
    if max_rows is None:
        return None
    mask = evaluation_mask(pair.pc1, ground=pair.ground1)
    pool = np.flatnonzero(mask)
    if len(pool) <= max_rows:
        return None
    rows = np.zeros(len(mask), dtype=bool)
    rows[np.random.default_rng(seed).choice(pool, size=max_rows, replace=False)] = True
    return rows


def validate(model: SceneFlowNet, sets: list[ValidationSet], *, points: int, max_rows: int | None,
             seed: int = 0) -> dict | None:
    """Score ``model`` on every pair of ``sets``: ``{"all": pooled, "sets": {name: pooled},
    "pairs": {key: flat metrics}}`` (:mod:`sfl_core.flownet.validate`; bucket sums dropped from the
    per-pair entries), or None without sets. ``max_rows``: rows scored per pair (None: all)."""
    if not sets:
        return None
    every, per_set, pairs = [], {}, {}
    for s in sets:
        ms = []
        for k, (key, pair) in enumerate(zip(s.keys, s.pairs)):
            rows = validation_rows(pair, max_rows, seed + k)
            pred = predict_flow(model, pair.pc1, pair.pc2, n_points=points, rows=rows, seed=seed + k, name=key)
            m = pair_metrics(pair, pred.flow, rows=rows)
            ms.append(m)
            pairs[key] = {k2: v for k2, v in m.items() if not k2.endswith("buckets")}
        per_set[s.name] = pool_metrics(ms)
        every += ms
    return {"all": pool_metrics(every), "sets": per_set, "pairs": pairs}


def _check_sources(sources, config: TrainConfig) -> None:
    for s in sources:
        if not isinstance(s, (LabelSamples, PairSamples)):
            raise ValueError(f"training sources must be LabelSamples or PairSamples, got {type(s).__name__}")
        if config.self_supervised and (isinstance(s, LabelSamples) or s.labelled):
            raise ValueError(f"self-supervised training needs real pairs without labels, but {s.name} carries labels "
                             "(an export's targets are made from its labels, so they would leak into the loss)")
        if not config.self_supervised and not s.labelled:
            raise ValueError(f"supervised training needs labelled sources, but {s.name} has none")


def _save(path: Path, state: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(run: str | Path, which: str = "best") -> dict:
    """The checkpoint ``which`` (``best`` or ``last``) of run folder ``run`` (``FileNotFoundError``
    / ``ValueError`` naming the file)."""
    if which not in ("best", "last"):
        raise ValueError(f"checkpoint must be 'best' or 'last', got {which!r}")
    path = Path(run) / (runfiles.BEST if which == "best" else runfiles.LAST)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint (the run has not finished an epoch)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors on damaged files
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or "model" not in state or "model_config" not in state:
        raise ValueError(f"{path}: not an sfl training checkpoint")
    return state


def load_model(run: str | Path, which: str = "best") -> tuple[SceneFlowNet, TrainConfig]:
    """The trained network of run folder ``run`` (eval mode) and the run's :class:`TrainConfig`."""
    cfg = runfiles.read_run_config(run)
    state = load_checkpoint(run, which)
    model = SceneFlowNet(FlowNetConfig.from_dict(state["model_config"]))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise ValueError(f"{Path(run) / (which + '.pt')}: weights do not fit the network ({exc})") from None
    model.eval()
    return model, TrainConfig.from_dict(cfg["train"])


def _prepare_folder(run: Path, config: TrainConfig, resume: bool) -> tuple[TrainConfig, dict | None]:
    if not resume:
        if run.exists() and (not run.is_dir() or any(run.iterdir())):
            raise ValueError(f"{run} already exists and is not empty; pass resume=True (--resume) to continue "
                             "the run in it, or choose another folder")
        return config, None
    saved = TrainConfig.from_dict(runfiles.read_run_config(run)["train"])
    changed = [f for f in saved.to_dict() if f not in RESUMABLE_CHANGES
               and saved.to_dict()[f] != config.to_dict()[f]]
    if changed:
        before, now = saved.to_dict(), config.to_dict()
        raise ValueError(f"{run / runfiles.CONFIG_FILE}: cannot resume with different "
                         + ", ".join(f"{f} ({before[f]!r} there, {now[f]!r} now)" for f in changed))
    return config, load_checkpoint(run, "last")


def train(sources, config: TrainConfig | str, run: str | Path, *, validation: list[ValidationSet] = (),
          resume: bool = False, on_progress: Callable[[dict], None] | None = None,
          describe: dict | None = None) -> TrainResult:
    """Train a :class:`~sfl_core.flownet.model.SceneFlowNet` on ``sources`` and write the run folder ``run``.

    sources: :class:`~sfl_core.flownet.data.LabelSamples` / :class:`~sfl_core.flownet.data.PairSamples`
    (labelled for supervised training; unlabelled real pairs with ``self_supervised``).
    config: a :class:`TrainConfig` or preset name. validation: sets scored after each epoch.
    resume: continue the run in ``run`` from its ``last.pt`` (only :data:`RESUMABLE_CHANGES`
    may differ from its config). on_progress: called with ``{"kind": "step", "epoch", "epochs",
    "step", "steps", "loss", "samples_per_s", "lr"}`` after each step and ``{"kind": "epoch",
    **metrics row}`` after each epoch. describe: extra JSON recorded in ``config.json`` (what
    the sources and validation sets are). Returns a :class:`TrainResult`.
    """
    config = resolve_train_config(config)
    run = Path(run)
    _check_sources(sources, config)
    config, checkpoint = _prepare_folder(run, config, resume)
    set_threads(config.threads)
    t_start = time.perf_counter()
    torch.manual_seed(config.seed)
    net_cfg = resolve_flownet_config(config.model)
    model = SceneFlowNet(net_cfg)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    data = TrainingSet(sources, points=config.points, samples_per_epoch=config.samples_per_epoch, seed=config.seed,
                       independent_pc2=config.independent_pc2)
    steps = -(-len(data) // config.batch_size)
    total = steps * config.epochs
    rows: list[dict] = []
    best_value, start = math.inf, 0
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        opt.load_state_dict(checkpoint["optimizer"])
        start, best_value = int(checkpoint["epoch"]), float(checkpoint["best_value"])
        rows = [r for r in runfiles.read_metrics(run) if r["epoch"] <= start]
    else:
        run.mkdir(parents=True, exist_ok=True)
    info = {
        "schema": runfiles.RUN_SCHEMA, "schema_version": runfiles.RUN_SCHEMA_VERSION, "train": config.to_dict(),
        "model": net_cfg.to_dict(), "n_parameters": model.n_parameters(), "items_per_epoch": len(data),
        "steps_per_epoch": steps, "validation": [{"name": s.name, "pairs": list(s.keys)} for s in validation],
        "software": {"torch": torch.__version__, "numpy": np.__version__}, **(describe or {}),
    }
    if checkpoint is None:
        info["created_at"] = runfiles.now()
    else:
        info["created_at"] = runfiles.read_run_config(run).get("created_at")
        info["resumed_at"] = runfiles.now()
    runfiles.write_json(run / runfiles.CONFIG_FILE, info)

    for epoch in range(start, config.epochs):
        data.set_epoch(epoch)
        model.train()
        t0, losses, parts_sum, skipped, seen = time.perf_counter(), [], {}, 0, 0
        for step in range(steps):
            items = [data[i] for i in range(step * config.batch_size, min(len(data), (step + 1) * config.batch_size))]
            pc1, pc2, flow = (torch.stack(t) for t in zip(*items))  # (B, n, 3) each
            lr = learning_rate(config, epoch * steps + step, total)
            for g in opt.param_groups:
                g["lr"] = lr
            out = model(pc1, pc2)
            if config.self_supervised:
                loss, parts = self_supervised_loss(out, pc1, pc2, smooth_weight=config.smooth_weight,
                                                   smooth_k=config.smooth_k, rigid_weight=config.rigid_weight,
                                                   truncate_m=config.chamfer_truncate_m)
            else:
                loss, parts = supervised_loss(out, flow, kind=config.loss, rigid_weight=config.rigid_weight,
                                              rigid_truncate_m=config.rigid_truncate_m)
            seen += len(items)
            if not torch.isfinite(loss):
                skipped += 1
                continue
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            for k, v in parts.items():
                parts_sum[k] = parts_sum.get(k, 0.0) + v
            if on_progress is not None:
                on_progress({"kind": "step", "epoch": epoch + 1, "epochs": config.epochs, "step": step + 1,
                             "steps": steps, "loss": losses[-1], "lr": lr,
                             "samples_per_s": seen / max(time.perf_counter() - t0, 1e-9)})
        seconds = time.perf_counter() - t0
        last = epoch + 1 == config.epochs
        val = None
        if validation and ((epoch + 1) % config.val_every == 0 or last):
            val = validate(model, list(validation), points=config.points, max_rows=config.val_max_rows,
                           seed=config.seed)
        train_loss = float(np.mean(losses)) if losses else None
        key = val["all"]["epe3d"] if val is not None else train_loss
        if validation and val is None:
            key = None
        is_best = key is not None and key < best_value
        if is_best:
            best_value = key
        row = {"epoch": epoch + 1, "train_loss": train_loss,
               "loss_parts": {k: v / max(len(losses), 1) for k, v in parts_sum.items()}, "samples": seen,
               "skipped_steps": skipped, "seconds": seconds, "samples_per_s": seen / max(seconds, 1e-9),
               "lr": lr, "val": val, "best": is_best}
        rows.append(row)
        runfiles.write_metrics(run, rows)
        state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                 "best_value": best_value, "model_config": net_cfg.to_dict(), "train_config": config.to_dict()}
        _save(run / runfiles.LAST, state)
        if is_best or not (run / runfiles.BEST).exists():
            shutil.copyfile(run / runfiles.LAST, run / runfiles.BEST)
        runfiles.plot_run(run, rows)
        runfiles.write_summary(run, rows, epochs=config.epochs, n_parameters=model.n_parameters(), done=last)
        if on_progress is not None:
            on_progress({"kind": "epoch", "epochs": config.epochs, **row})
    if start >= config.epochs:
        runfiles.write_summary(run, rows, epochs=config.epochs, n_parameters=model.n_parameters(), done=True)
    best = [r["epoch"] for r in rows if r.get("best")]
    return TrainResult(run=run, rows=rows, best_epoch=best[-1] if best else None, n_parameters=model.n_parameters(),
                       seconds=time.perf_counter() - t_start)

