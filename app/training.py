"""``sfl train``, ``sfl predict`` and ``sfl evaluate``: training the scene flow network on exported
labels, running it on a pair, and scoring any flow source against ground truth.

    sfl train EXPORT... --out RUN   train_run: export folders (or pair files) -> sfl_core.flownet.train
    sfl predict RUN SRC TGT --out   predict_pair: run folder + two scans (or --pair) -> an `sfl estimate`-style npz
    sfl evaluate FLOWS --pairs ...  evaluate: a run folder, `sfl estimate` outputs, a project's fits or
                                    zero flow, scored on pairs with ground truth by app.labelling.fit_metrics

Pair specs (``--val``, ``--pairs``, pair sources of ``sfl train``): a path :func:`sfl_core.io.load_pair`
reads (a pair file or pair folder), a folder holding pair files (every ``*.npz`` in it), or
``synthetic:PRESET:SEEDS`` (``synthetic:benchmark:100-103``, ``synthetic:urban:5,7``): scenes of
:func:`sfl_core.synthetic.simulate_pair` with exact ground truth.

Scores are those of every fit in the store and of the benchmarks: :func:`app.labelling.fit_metrics`
per pair (the pair's own ground and the 35 m box as the mask, the real second scan as target),
pooled over pairs by :func:`sfl_core.flownet.validate.pool_metrics` (the mean of each pair's
figure; the Argoverse 2 challenge metric pooled point by point).

Importing this module imports neither numpy nor torch.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

from app.errors import InvalidArgument

SYNTHETIC_PREFIX = "synthetic:"
EVALUATE_KINDS: tuple[str, ...] = ("run", "estimate-file", "estimate-folder", "project", "zero")
"""What ``sfl evaluate`` can score: a training run (its network predicts), an ``sfl estimate``
output file or a folder of them, a project's current fits, or zero flow (the baseline)."""


def parse_seeds(text: str) -> list[int]:
    """``"100-103"``, ``"1,4,9-12"`` -> seeds (``InvalidArgument`` naming a bad one)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise InvalidArgument(f"{part!r} is not a seed or seed range (use 100, 100-103 or 1,4,9-12)") from None
        if a < 0 or b < a or b >= 2**32 or b - a > 10_000:
            raise InvalidArgument(f"{part!r} is not a valid seed range (0 <= first <= last < 2^32, at most 10000 seeds)")
        out.extend(range(a, b + 1))
    if not out:
        raise InvalidArgument(f"no seeds in {text!r}")
    return list(dict.fromkeys(out))


def load_pair_spec(spec: str) -> list[tuple[str, object]]:
    """``[(name, ScanPair)]`` of one pair spec (module docstring); errors name the spec or file."""
    if spec.startswith(SYNTHETIC_PREFIX):
        from sfl_core.synthetic import SCENE_PRESETS, simulate_pair

        preset, sep, seeds = spec[len(SYNTHETIC_PREFIX):].partition(":")
        if not sep or preset not in SCENE_PRESETS:
            raise InvalidArgument(f"{spec!r}: write synthetic:PRESET:SEEDS with PRESET one of {', '.join(SCENE_PRESETS)}")
        return [(f"synthetic {preset} s{s}", simulate_pair(preset, seed=s).pair) for s in parse_seeds(seeds)]
    from sfl_core.io import load_pair

    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"pair path {path} does not exist")
    if path.is_dir():
        try:
            pair = load_pair(path)
        except ValueError:
            files = sorted(path.glob("*.npz"))
            if not files:
                raise ValueError(f"{path}: neither a pair folder nor a folder of pair .npz files") from None
            return [(f.stem, load_pair(f)) for f in files]
        return [(pair.name or path.name, pair)]
    return [(path.stem, load_pair(path))]


def load_pair_specs(specs: list[str]) -> list[tuple[str, object]]:
    """Every pair of ``specs``, names made unique by a ``#k`` suffix where two collide."""
    out, seen = [], {}
    for spec in specs:
        for name, pair in load_pair_spec(spec):
            k = seen.get(name, 0)
            seen[name] = k + 1
            out.append((name if k == 0 else f"{name}#{k}", pair))
    return out


def is_export_folder(path: Path) -> bool:
    """True when ``path`` is a folder with an ``sfl export`` manifest."""
    return path.is_dir() and (path / "manifest.json").is_file()


def training_sources(paths: list[str], config) -> tuple[list, list[dict]]:
    """``(sources, descriptions)`` for :func:`sfl_core.flownet.train.train`: each export folder
    becomes :class:`~sfl_core.flownet.data.LabelSamples` (``config.mode``, ``config.augment``),
    every other path a pair spec whose pairs become :class:`~sfl_core.flownet.data.PairSamples`
    (ground-truth supervised, or unlabelled with ``config.self_supervised``)."""
    from sfl_core.augment.dataset import AugmentedFlowDataset
    from sfl_core.flownet.data import LabelSamples, PairSamples

    if not paths:
        raise InvalidArgument("give at least one export folder (or pair file) to train on")
    sources, described = [], []
    for spec in paths:
        path = Path(spec)
        if not spec.startswith(SYNTHETIC_PREFIX) and is_export_folder(path):
            if config.self_supervised:
                raise InvalidArgument(f"{path}: self-supervised training needs real pairs (pair files), not an "
                                      "export: an export's targets are made from its labels")
            if config.mode == "exported" and config.augment is not None:
                raise InvalidArgument("--augment applies to --mode augment only; --mode exported trains on the "
                                      "export's samples as written")
            ds = AugmentedFlowDataset.from_export(
                path, mode=config.mode, seed=config.seed,
                **({"config": config.augment} if config.mode == "augment" and config.augment else {}))
            sources.append(LabelSamples(ds, name=str(path)))
            described.append({"kind": "export", "path": str(path.resolve()), "mode": config.mode,
                              "augment": ds.config.name if config.mode == "augment" else None, "items": len(ds)})
        else:
            pairs = load_pair_specs([spec])
            sources.append(PairSamples([p for _, p in pairs], supervised=not config.self_supervised, name=spec))
            described.append({"kind": "pairs", "spec": spec, "pairs": [n for n, _ in pairs],
                              "labels": None if config.self_supervised else "ground truth"})
    return sources, described


def validation_sets(specs: list[str]) -> list:
    """One :class:`~sfl_core.flownet.train.ValidationSet` per ``--val`` spec, named by the spec."""
    from sfl_core.flownet.train import ValidationSet

    sets = []
    for spec in specs:
        pairs = load_pair_specs([spec])
        sets.append(ValidationSet(spec, tuple(p for _, p in pairs), tuple(n for n, _ in pairs)))
    return sets


def train_config(preset: str | None, *, resume_from: Path | None = None, **overrides):
    """The :class:`~sfl_core.flownet.config.TrainConfig` of ``preset`` (None: ``default``, or with
    ``resume_from`` the run's own config) with the non-None overrides (``InvalidArgument`` for an
    unknown preset or a bad value)."""
    from sfl_core.flownet.config import TrainConfig, with_overrides
    from sfl_core.flownet.run import read_run_config

    try:
        if preset is None and resume_from is not None:
            base = TrainConfig.from_dict(read_run_config(resume_from)["train"])
        else:
            base = preset or "default"
        return with_overrides(base, **overrides)
    except ValueError as exc:
        raise InvalidArgument(str(exc)) from None


def train_run(paths: list[str], out: Path, config, *, val: list[str] = (), resume: bool = False,
              on_progress: Callable[[dict], None] | None = None):
    """Train on ``paths`` (exports and/or pair specs) into run folder ``out``; the
    :class:`~sfl_core.flownet.train.TrainResult`."""
    from sfl_core.flownet.train import set_threads, train

    set_threads(config.threads)
    sources, described = training_sources(list(paths), config)
    sets = validation_sets(list(val))
    return train(sources, config, out, validation=sets, resume=resume, on_progress=on_progress,
                 describe={"sources": described, "command": "sfl train"})


def _ground_for_network(points):
    from sfl_core.preprocess.ground import ground_mask

    return ground_mask(points)


def predict_with_run(model, config, pair, *, seed: int = 0, name: str = "pair"):
    """The network's :class:`~sfl_core.flownet.infer.Prediction` for every row of ``pair`` and the
    ground mask it used for the source (fitted, as in training)."""
    from sfl_core.flownet.infer import predict_flow

    ground1, ground2 = _ground_for_network(pair.pc1), _ground_for_network(pair.pc2)
    pred = predict_flow(model, pair.pc1, pair.pc2, n_points=config.points, ground1=ground1, ground2=ground2,
                        seed=seed, name=name)
    return pred, ground1


def predict_pair(*, run: Path, source: Path | None, target: Path | None, pair: Path | None, out: Path,
                 checkpoint: str = "best", seed: int = 0, threads: int = 2) -> str:
    """``sfl predict``: the run's network on one pair, written as ``sfl estimate`` writes a fit
    (``flow``, ``ego_T``, no boxes, ``point_box`` all -1, ``ground1``, a JSON ``meta``); returns the
    summary line (and the metrics line when the pair has ground truth)."""
    import numpy as np

    from app.estimate import metrics_line
    from app.labelling import fit_metrics
    from sfl_core.flownet.train import load_model, set_threads
    from sfl_core.io import load_pair, load_pair_from_scans
    from sfl_core.labeller.fit import MotionFit, save_fit

    out = Path(out)
    if out.suffix != ".npz":
        raise InvalidArgument(f"--out must end in .npz, got {out}")
    if not out.parent.exists():
        raise FileNotFoundError(f"{out.parent}: output folder does not exist")
    set_threads(threads)
    model, config = load_model(run, checkpoint)
    p = load_pair(pair) if pair is not None else load_pair_from_scans(source, target)
    t0 = time.perf_counter()
    pred, ground1 = predict_with_run(model, config, p, seed=seed, name=str(pair or source))
    elapsed = time.perf_counter() - t0
    n = len(p.pc1)
    fit = MotionFit(
        ego_T=pred.ego_T, boxes=np.zeros((0, 7)), box_T=np.zeros((0, 4, 4)), motion_prob=np.zeros(0),
        kept=np.zeros(0, dtype=bool), box_points=np.zeros(0, dtype=np.int64), point_box=np.full(n, -1, np.int64),
        flow=pred.flow, timings={"predict_s": elapsed, "forward_s": pred.seconds}, ground1=ground1,
        config={"run": str(Path(run).resolve()), "checkpoint": checkpoint, "train": config.to_dict()},
        info={"frame": "lidar", "source": list(p.source), "method": "sfl.flownet",
              "pair": str(Path(pair).resolve()) if pair is not None else None,
              "predicted_rows": int(pred.predicted.sum())},
    )
    metrics = fit_metrics(p, fit)
    if metrics is not None:
        fit = dataclasses.replace(fit, info=dict(fit.info, metrics={k: v for k, v in metrics.items()
                                                                    if not k.endswith("buckets")}))
    save_fit(out, fit)
    t = np.linalg.norm(pred.ego_T[:3, 3])
    line = (f"{out}: {elapsed:.2f} s, {n} source rows, {int(pred.predicted.sum())} predicted by the network "
            f"(the rest follow its ego motion, |t| {t:.3f} m), run {run} ({checkpoint})")
    return line if metrics is None else line + "\n" + metrics_line(metrics, p.flow_kind)


def _estimate_flow(path: Path):
    """``(flow (N, 3) lidar frame, sources, pair path or None)`` of an ``sfl estimate`` / ``sfl
    predict`` output file: the source files the flow was made from as recorded in its ``meta``,
    and the pair file or folder ``sfl predict --pair`` was given."""
    from sfl_core.frames import camera_to_lidar
    from sfl_core.labeller.fit import load_fit

    fit = load_fit(path)
    flow = fit.flow
    if fit.info.get("frame") == "camera":
        flow = camera_to_lidar(flow)
    return flow, [str(Path(s).resolve()) for s in fit.info.get("source", [])], fit.info.get("pair")


def flow_kind(flows: str) -> str:
    """Which of :data:`EVALUATE_KINDS` the FLOWS argument of ``sfl evaluate`` is."""
    from sfl_core.flownet.run import is_run_folder

    if flows == "zero":
        return "zero"
    path = Path(flows)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run folder, estimate output or project (or write 'zero')")
    if path.is_dir():
        if is_run_folder(path):
            return "run"
        if (path / "project.db").is_file():
            return "project"
        if any(path.glob("*.npz")):
            return "estimate-folder"
        raise ValueError(f"{path}: not a training run (no config.json), a project (no project.db) or a folder of "
                         "`sfl estimate` outputs (no .npz)")
    return "estimate-file"


def _project_pairs(root: Path, ids: list[int] | None):
    """``[(name, pair, flow, None)]``: the project's pairs with ground truth and their current fits' flows."""
    from app.pair_io import read_fit_files, read_pair
    from app.store import PairFilter, Store

    out = []
    with Store.open(root) as store:
        rows = store.pairs.select(PairFilter(ids=tuple(ids) if ids else None, has_gt=True))
        if not rows:
            raise ValueError(f"{root}: no pair with ground truth" + (" among the ids given" if ids else ""))
        for r in rows:
            if r["fit_id"] is None:
                raise ValueError(f"{root}: pair {r['id']} ({r['name']}) has no fit yet; run `sfl label` first")
            pair = read_pair(store.pairs.source(r["id"]))
            fit_row = store.fits.get(r["fit_id"])
            fit, _ = read_fit_files(store.project_file(fit_row["path"]), None, n_rows=len(pair.pc1),
                                    what=f"the fit of pair {r['id']}")
            out.append((r["name"], pair, fit.flow, None))
    return out


def evaluate(flows: str, pair_specs: list[str], *, checkpoint: str = "best", ids: list[int] | None = None,
             seed: int = 0, threads: int = 2, on_pair: Callable[[str], None] | None = None) -> dict:
    """``sfl evaluate``: score FLOWS (a run, estimate outputs, a project or ``zero``) on pairs with
    ground truth. Returns ``{"flows", "kind", "pairs": [{"name", "metrics", "seconds"}],
    "summary": pooled}`` (metrics without the challenge's bucket sums, JSON-ready)."""
    import numpy as np

    from app.labelling import fit_metrics
    from sfl_core.flownet.validate import pool_metrics

    kind = flow_kind(flows)
    if kind == "project":
        if pair_specs:
            raise InvalidArgument("a project is scored on its own pairs with ground truth; use --ids, not --pairs")
        cases = _project_pairs(Path(flows), ids)
    else:
        if ids:
            raise InvalidArgument("--ids selects a project's pairs; give --pairs for other flow sources")
        if not pair_specs and kind != "estimate-file":
            raise InvalidArgument("give the pairs to score with --pairs (paths or synthetic:PRESET:SEEDS)")
        cases = _flows_for_pairs(flows, kind, pair_specs, checkpoint=checkpoint, seed=seed, threads=threads)
    rows, per_pair = [], []
    for name, pair, flow, seconds in cases:
        if not pair.has_gt:
            raise ValueError(f"pair {name}: no ground-truth flow to score against (flow {pair.flow_kind!r})")
        if flow.shape != pair.pc1.shape:
            raise ValueError(f"pair {name}: the flow has {len(flow)} rows, its source scan {len(pair.pc1)}")
        m = fit_metrics(pair, SimpleNamespace(flow=np.asarray(flow, dtype=np.float32)))
        per_pair.append(m)
        rows.append({"name": name, "seconds": seconds,
                     "metrics": {k: v for k, v in m.items() if not k.endswith("buckets")}})
        if on_pair is not None:
            on_pair(name)
    return {"flows": flows, "kind": kind, "checkpoint": checkpoint if kind == "run" else None,
            "pairs": rows, "summary": pool_metrics(per_pair)}


def _flows_for_pairs(flows: str, kind: str, specs: list[str], *, checkpoint: str, seed: int, threads: int):
    """``[(name, pair, flow (N, 3), seconds or None)]`` for every pair of ``specs``."""
    import numpy as np

    if kind == "estimate-file" and not specs:
        from sfl_core.io import load_pair

        flow, sources, pair_path = _estimate_flow(Path(flows))
        if pair_path is None and len(sources) != 1:
            raise ValueError(f"{flows}: the file does not name the one pair file it was made from; give --pairs")
        pair = load_pair(pair_path or sources[0])
        return [(pair.name or Path(flows).stem, pair, flow, None)]
    pairs = load_pair_specs(list(specs))
    if kind == "zero":
        return [(n, p, np.zeros_like(p.pc1), None) for n, p in pairs]
    if kind == "run":
        from sfl_core.flownet.train import load_model, set_threads

        set_threads(threads)
        model, config = load_model(flows, checkpoint)
        out = []
        for k, (n, p) in enumerate(pairs):
            t0 = time.perf_counter()
            pred, _ = predict_with_run(model, config, p, seed=seed + k, name=n)
            out.append((n, p, pred.flow, time.perf_counter() - t0))
        return out
    if kind == "estimate-file":
        if len(pairs) != 1:
            raise InvalidArgument(f"{flows} is one flow file; give exactly one pair with --pairs (got {len(pairs)})")
        return [(pairs[0][0], pairs[0][1], _estimate_flow(Path(flows))[0], None)]
    files = sorted(Path(flows).glob("*.npz"))
    by_source, by_stem = {}, {}
    for f in files:
        try:
            _, sources, _ = _estimate_flow(f)
        except ValueError:
            continue  # not a flow file (a pair file, say): it can still be named by stem below
        if sources:
            by_source.setdefault(tuple(sources), f)
        by_stem[f.stem] = f
    out = []
    for n, p in pairs:
        key = tuple(str(Path(s).resolve()) for s in p.source)
        f = (by_source.get(key) if key else None) or by_stem.get(n) or by_stem.get(p.name)
        if f is None:
            raise ValueError(f"{flows}: no flow file for pair {n} (none made from {', '.join(p.source) or 'it'} "
                             f"and none named {n}.npz)")
        out.append((n, p, _estimate_flow(f)[0], None))
    return out


TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("EPE3D", "epe3d"), ("AccS", "acc3d_strict"), ("AccR", "acc3d_relax"), ("Outl", "outliers"),
    ("EPEdyn", "epe_dynamic"), ("EPEsta", "epe_static"), ("mDyn", "mdyn"), ("3-way", "epe_threeway"),
)


def evaluation_table(report: dict) -> str:
    """The report of :func:`evaluate` as a text table: one row per pair and the pooled row."""
    def cell(v):
        return "-" if v is None else f"{v:.4f}"

    rows = [(r["name"], r["metrics"]) for r in report["pairs"]]
    summary = dict(report["summary"])
    if isinstance(summary.get("threeway"), dict):
        summary["epe_threeway"] = summary["threeway"].get("mean")
    rows.append((f"all ({report['summary']['pairs']} pairs)", summary))
    w = max([4] + [len(n) for n, _ in rows])
    lines = ["pair".ljust(w) + "".join(t.rjust(9) for t, _ in TABLE_COLUMNS) + "n".rjust(9)]
    lines.append("-" * len(lines[0]))
    for name, m in rows:
        lines.append(name.ljust(w) + "".join(cell(m.get(k)).rjust(9) for _, k in TABLE_COLUMNS)
                     + f"{int(m.get('n') or 0):>9}")
    lines.append(f"{report['flows']} ({report['kind']}); protocol: |x|, |y| < 35 m, not ground (each pair's own "
                 "ground), real second scan; 'all' = mean over pairs, mDyn and 3-way pooled point by point")
    return "\n".join(lines)


def report_json(report: dict) -> str:
    """The report as one JSON line (NaN-free)."""
    return json.dumps(report, allow_nan=False, separators=(",", ":"))
