"""Labelling one registered pair: read its scans, fit, score, write the fit files.

    LabelTask (what the store knows + where the files go) -> label_pair -> PairResult
                                                                             -> store.fits.finish

:func:`label_pair` is the one per-pair step of every labelling route: ``sfl label`` (its workers,
see :mod:`app.batch`), the web tool's "Re-optimise" and "auto-label pending", and the demo. It
reads the pair (:func:`app.pair_io.read_pair`, checksums verified), takes the ego motion its
poses give (:func:`pose_ego_motion`: the two frames' poses, else the pair file's ``ego_T``), fits
it (:func:`sfl_core.pipeline.estimate`, in the task's ego mode, with the sequence's next scan
when the store has it: slow pedestrians show over two intervals), flags a large disagreement
between the poses and the fit's ego motion for review (:func:`ego_flag`), scores the fit
(:func:`sfl_core.quality.label_quality`, and every scene-flow metric against ground truth when
the pair has it), writes the fit files atomically and returns a small :class:`PairResult`. It
never raises for a bad pair: failures come back as results with a one-sentence error and its
kind. Running it twice for the same fit id writes the same files in the same place (idempotent).

Importing this module imports neither numpy nor torch (workers import them when they run a task).
"""

from __future__ import annotations

import math
import os
import socket
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

from app.errors import FileChanged, InvalidArgument, is_disk_full, is_permission_denied
from app.pair_io import read_pair, write_fit_files
from app.store import FrameSource, PairSource, software_version

EGO_FLAG_DT_M = 0.1
"""A fit whose ego translation differs from the poses' by more than this (m) is flagged for review.

The scale is the Argoverse 2 challenge's threshold of motion, 0.05 m per frame: with two ego
motions 0.1 m apart, the static world moves at twice that speed under one of them, so at most one
of the two can be right about which points are static, and a reviewer should say which. Good
poses and a good fit agree far better: on the real pairs with poses (``benchmarks/ego_modes.py``:
the Argoverse 2 log, the ICP-Flow demo, KITTI 00 94-95 and 198-199) the labeller's own ego
motion stays within 0.014 m and 0.063 degrees of the poses', 7 and 3 times below the two
thresholds."""
EGO_FLAG_DROT_DEG = 0.2
"""A fit whose ego rotation differs from the poses' by more than this angle (degrees) is flagged
for review: 0.2 degrees displaces a point 30 m away (inside the labeller's 35 m crop) by 0.1 m,
the displacement of :data:`EGO_FLAG_DT_M`."""

ERROR_KINDS: tuple[str, ...] = ("input", "fit", "disk-full", "permission", "crash", "internal")
"""Why a labelling task failed: ``input`` unreadable or missing scans, ``fit`` the labeller
refused the pair, ``disk-full``, ``permission``, ``crash`` the worker died, ``internal`` anything
else."""


@dataclass(frozen=True)
class LabelTask:
    """Everything one labelling task needs (picklable; every path absolute).

    source: the pair (:meth:`app.store.PairTable.source`); fit_id: the store's fit row;
    preset: labeller preset; fit_path / ground_path: where the fit (``.npz`` + ``.json``) and the
    fitted ground mask of the source scan go; iterations: override of the optimiser's iteration
    count (None = the preset's); threads: torch threads for this task (None = leave the process's
    setting); verify: check the scans' checksums first. ego_mode: ``estimate``, ``poses`` or
    ``poses-init`` (None = the preset's, ``poses-init``); poses: the two frames' poses from the
    store (16 numbers each, row-major ``T_world_sensor``, None where a frame has none).
    next_frame / next_pose: the scan after the target in the pair's sequence and its pose (see
    :meth:`app.store.PairTable.next_frame`), against which slow movers are looked for
    (:mod:`sfl_core.labeller.next_scan`); None: labelled from the pair alone.
    """

    source: PairSource
    fit_id: int
    preset: str
    fit_path: str
    ground_path: str
    iterations: int | None = None
    threads: int | None = 1
    verify: bool = True
    ego_mode: str | None = None
    poses: tuple[tuple[float, ...] | None, tuple[float, ...] | None] = (None, None)
    next_frame: FrameSource | None = None
    next_pose: tuple[float, ...] | None = None

    @classmethod
    def for_fit(cls, store, fit: dict, source: PairSource, *, next_scan: bool = True,
                **options: Any) -> "LabelTask":
        """The task of fit row ``fit`` (from :meth:`app.store.FitTable.begin`) of ``store``, whose
        pair is ``source``; the frames' poses come from the store, and so does the sequence's next
        scan (unless ``next_scan`` is False)."""
        poses = tuple(None if p is None else tuple(float(v) for v in p)
                      for p in store.frames.poses_of_pair(source.pair_id))
        nxt = store.pairs.next_frame(source.pair_id) if next_scan else None
        return cls(source=source, fit_id=int(fit["id"]), preset=fit["preset"],
                   fit_path=str(store.project_file(fit["path"]).resolve()),
                   ground_path=str(store.project_file(fit["ground_path"]).resolve()), poses=poses,
                   next_frame=None if nxt is None else nxt[0],
                   next_pose=None if nxt is None or nxt[1] is None else tuple(float(v) for v in nxt[1]), **options)


@dataclass(frozen=True)
class PairResult:
    """What a task returns to the driver (small: no arrays).

    ok / error / error_kind: success, or a one-sentence reason and its kind (:data:`ERROR_KINDS`;
    ``error_detail`` holds the traceback). Figures: ``final_loss``, ``quality`` /
    ``outlier_share`` (:mod:`sfl_core.quality`, metres / fraction), ``n_boxes``, ``n_kept``,
    ``n_dynamic`` (rows moved by a box), ``epe3d``, ``mdyn`` (the Argoverse 2 challenge's mean
    dynamic normalised EPE, when the ground truth has classes) and ``metrics`` (:func:`fit_metrics`)
    when the pair has ground truth, ``config`` (the labeller config dict), ``checksum`` of the fit
    file, ``seconds``, ``worker`` (host:pid), ``software_version``. The ego motion: ``ego_mode``
    used, its disagreement with the pair's poses ``ego_dt_m`` (m) and ``ego_drot_deg`` (degrees;
    None without poses) and ``ego_flag`` (:func:`ego_flag`). ``next_scan``: what the next-scan
    step did (:func:`next_scan_words`).
    """

    pair_id: int
    fit_id: int
    ok: bool
    error: str | None = None
    error_kind: str | None = None
    error_detail: str | None = None
    config: dict | None = None
    checksum: str | None = None
    final_loss: float | None = None
    quality: float | None = None
    outlier_share: float | None = None
    n_boxes: int | None = None
    n_kept: int | None = None
    n_dynamic: int | None = None
    epe3d: float | None = None
    mdyn: float | None = None
    metrics: dict | None = None
    seconds: float = 0.0
    worker: str = ""
    software_version: str = ""
    ego_mode: str | None = None
    ego_dt_m: float | None = None
    ego_drot_deg: float | None = None
    ego_flag: str | None = None
    next_scan: str | None = None

    def to_dict(self) -> dict:
        """Plain dict of every field (what :meth:`app.store.FitTable.finish` reads)."""
        return asdict(self)


def check_preset(preset: str) -> str:
    """``preset`` if it names a labeller preset, else :class:`~app.errors.InvalidArgument` listing
    them (reads the labeller's configs, which import no torch)."""
    from sfl_core.labeller.config import LABELLER_PRESETS

    if preset not in LABELLER_PRESETS:
        raise InvalidArgument(f"unknown labeller preset {preset!r}; choose from {', '.join(LABELLER_PRESETS)}")
    return preset


def check_ego_mode(mode: str | None) -> str | None:
    """``mode`` if it is None or an ego mode, else :class:`~app.errors.InvalidArgument` listing them."""
    from sfl_core.labeller.config import EGO_MODES

    if mode is not None and mode not in EGO_MODES:
        raise InvalidArgument(f"unknown ego mode {mode!r}; choose from {', '.join(EGO_MODES)}")
    return mode


def pose_ego_motion(poses, pair) -> tuple[Any, str | None]:
    """``(ego_T (4,4) or None, where it came from)``: the pair's ego motion according to its poses.

    ``inv(pose2) @ pose1`` when both frames have a pose in the store (``poses``: two lists of 16
    numbers, row-major ``T_world_sensor``, or None), else the pair file's ``ego_T`` (Argoverse 2
    ``ego_motion.npz`` or city poses, KITTI ``T_velo1_to_velo2``, a canonical pair's ``ego_T``),
    else ``(None, None)``."""
    import numpy as np

    from sfl_core.io.poses import relative_transform

    p1, p2 = poses
    if p1 is not None and p2 is not None:
        if len(p1) != 16 or len(p2) != 16:
            raise ValueError(f"a frame pose in the store has {len(p1)} and {len(p2)} numbers, not 16 "
                             "(row-major 4x4); import the sequence again")
        pose1, pose2 = (np.asarray(p, dtype=np.float64).reshape(4, 4) for p in (p1, p2))
        return relative_transform(pose1, pose2), "frame poses"
    if pair.ego_T is not None:
        return np.asarray(pair.ego_T, np.float64), "pair file"
    return None, None


def _next_scan(task: LabelTask) -> tuple[Any, Any, str | None]:
    """``(scan, source -> scan ego motion from the poses or None, why it was not read or None)``
    of the task's next scan; ``(None, None, None)`` without one. An unreadable next scan does
    not fail the pair: it is labelled from the pair alone and the fit says why."""
    import numpy as np

    from app.pair_io import read_frame
    from sfl_core.io.poses import relative_transform

    if task.next_frame is None:
        return None, None, None
    try:
        scan = read_frame(task.next_frame, verify=task.verify)
    except (ValueError, OSError, FileChanged) as exc:
        return None, None, f"the next scan could not be read: {exc}"
    ego = None
    if task.poses[0] is not None and task.next_pose is not None and len(task.poses[0]) == len(task.next_pose) == 16:
        ego = relative_transform(*(np.asarray(p, dtype=np.float64).reshape(4, 4) for p in (task.poses[0], task.next_pose)))
    return scan, ego, None


def ego_flag(dt_m: float | None, drot_deg: float | None, source: str | None) -> str | None:
    """One sentence when the fit's ego motion and the poses' disagree by more than
    :data:`EGO_FLAG_DT_M` or :data:`EGO_FLAG_DROT_DEG` (the pair needs a reviewer's look), else None."""
    if dt_m is None or drot_deg is None or (dt_m <= EGO_FLAG_DT_M and drot_deg <= EGO_FLAG_DROT_DEG):
        return None
    return (f"ego motion {dt_m:.2f} m and {drot_deg:.2f} deg from the poses' ({source or 'poses'}; flagged above "
            f"{EGO_FLAG_DT_M:g} m or {EGO_FLAG_DROT_DEG:g} deg): check the poses and the fit")


def worker_name() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


def set_torch_threads(threads: int) -> None:
    """Limit torch (and the BLAS / OpenMP pools it uses) to ``threads`` threads in this process."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:
        pass  # Only allowed before the first parallel op; later calls keep the current pool.


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def fit_metrics(pair, fit) -> dict | None:
    """Every metric of the fit's flow against the pair's flow, on the evaluation mask of the pair's
    own ground (None when the pair has no flow), with ``flow_kind`` saying what that flow is
    (``gt``; ``ego-only``, which makes ``epe3d`` an "ego EPE"; ``pseudo``): the flat floats of
    :func:`sfl_core.metrics.scene_flow_metrics` (with the Argoverse 2 challenge metric when the
    pair has classes and its ego motion), plus, then, ``buckets`` and ``threeway_buckets``, the
    challenge's sums (:meth:`sfl_core.metrics.BucketTable.to_dict`) that pool pairs into one score."""
    if pair.flow is None:
        return None
    from sfl_core.metrics import challenge_metrics, evaluation_mask, scene_flow_metrics

    mask = evaluation_mask(pair.pc1, ground=pair.ground1)
    ego_flow = pair.ego_flow if pair.classes is not None and pair.has_gt else None
    classes = pair.classes if pair.dynamic is not None or ego_flow is not None else None
    out = {k: _finite(v) for k, v in scene_flow_metrics(fit.flow, pair.flow, mask=mask, dynamic=pair.dynamic,
                                                         classes=classes, ego_flow=ego_flow).items()}
    if ego_flow is not None:
        challenge = challenge_metrics(fit.flow, pair.flow, pair.classes, ego_flow=ego_flow, mask=mask)
        out["buckets"], out["threeway_buckets"] = challenge["buckets"], challenge["threeway_buckets"]
    out["flow_kind"] = pair.flow_kind
    return out


def label_pair(task: LabelTask, *, on_step: Callable[[dict], None] | None = None,
               step_every: int = 10) -> PairResult:
    """Label one pair (module docstring); never raises for a bad pair, returns a failed result.

    on_step / step_every: the optimiser's observer (see :func:`sfl_core.pipeline.estimate`); an
    interrupt it raises (e.g. :class:`~app.errors.JobCancelled`) passes through.
    """
    t0 = time.perf_counter()
    stage = "input"
    config = None
    try:
        if task.threads is not None:
            set_torch_threads(task.threads)
        pair = read_pair(task.source, verify=task.verify)
        stage = "fit"
        from sfl_core.labeller.config import resolve_labeller_config
        from sfl_core.pipeline import estimate
        from sfl_core.quality import label_quality

        cfg = resolve_labeller_config(task.preset)
        if task.iterations is not None:
            cfg = replace(cfg, optimize=replace(cfg.optimize, iterations=int(task.iterations)))
        if task.ego_mode is not None:
            cfg = replace(cfg, ego_mode=task.ego_mode)
        config = cfg.to_dict()
        pose_ego, pose_source = pose_ego_motion(task.poses, pair)
        later, later_ego, unread = _next_scan(task)
        fit = estimate(pair, cfg, on_step=on_step, step_every=step_every, pose_ego=pose_ego, next_scan=later,
                       next_pose_ego=later_ego)
        ego = dict(fit.info.get("ego", {}), pose_source=pose_source)
        info = dict(fit.info, ego=ego)
        if unread:
            info["next_scan"] = {"skipped": unread}
        fit = replace(fit, info=info)
        report = label_quality(pair.pc1, fit, pair.pc2, ground=fit.ground1)
        metrics = fit_metrics(pair, fit)
        stage = "write"
        digest = write_fit_files(fit, task.fit_path, task.ground_path)
    except Exception as exc:  # every failure becomes a recorded result; the batch goes on
        kind, message = classify_error(exc, stage, task)
        return PairResult(
            pair_id=task.source.pair_id, fit_id=task.fit_id, ok=False, error=message, error_kind=kind,
            error_detail=traceback.format_exc(limit=8), config=config, seconds=time.perf_counter() - t0,
            worker=worker_name(), software_version=software_version(),
        )
    return PairResult(
        pair_id=task.source.pair_id, fit_id=task.fit_id, ok=True, config=config, checksum=digest,
        final_loss=_finite(fit.final_loss), quality=_finite(report.quality), outlier_share=_finite(report.outlier_share),
        n_boxes=int(len(fit.boxes)), n_kept=fit.n_kept, n_dynamic=int(fit.dynamic.sum()),
        epe3d=metrics["epe3d"] if metrics else None, mdyn=metrics.get("mdyn") if metrics else None,
        metrics=metrics,
        seconds=time.perf_counter() - t0, worker=worker_name(), software_version=software_version(),
        ego_mode=ego.get("mode"), ego_dt_m=_finite(ego.get("dt_m")), ego_drot_deg=_finite(ego.get("drot_deg")),
        ego_flag=ego_flag(ego.get("dt_m"), ego.get("drot_deg"), pose_source),
        next_scan=next_scan_words(info.get("next_scan")),
    )


def next_scan_words(report: dict | None) -> str | None:
    """What a fit's next-scan step did (its ``info["next_scan"]``, see
    :func:`sfl_core.labeller.next_scan.next_scan_movers`), in a reviewer's words:
    ``2 slow movers (3 found against it, 1 contradicted by the pair)``, ``no slow mover``, or
    ``not used: <why>`` (no next scan, one that could not be read, ...); None without a report."""
    if not report:
        return None
    if "found" not in report:
        return f"not used: {report.get('skipped', 'no next scan given')}"
    kept = int(report.get("kept", 0))
    words = f"{kept} slow mover{'s' if kept != 1 else ''}" if kept else "no slow mover"
    if report["found"] != kept:
        notes = [f"{report['found']} found against it"]
        if report.get("contradicted"):
            notes.append(f"{report['contradicted']} contradicted by the pair")
        if report.get("too_long"):
            notes.append(f"{report['too_long']} too long to confirm")
        words += f" ({', '.join(notes)})"
    return words


def crashed_result(pair_id: int, fit_id: int, message: str) -> PairResult:
    """The result of a task whose worker died or whose executor lost it (kind ``crash``)."""
    return PairResult(pair_id=pair_id, fit_id=fit_id, ok=False, error=message, error_kind="crash")


def classify_error(exc: Exception, stage: str, task: LabelTask) -> tuple[str, str]:
    """``(error_kind, one-sentence message)`` of a task that failed in ``stage`` (input / fit / write)."""
    if is_disk_full(exc):
        return "disk-full", f"disk full while writing the fit of pair {task.source.pair_id} to {Path(task.fit_path).parent}"
    if is_permission_denied(exc):
        where = task.fit_path if stage == "write" else (exc.filename or "a scan file")
        return "permission", f"permission denied {'writing' if stage == 'write' else 'reading'} {where}"
    if stage == "input":
        return "input", str(exc) if isinstance(exc, (ValueError, OSError)) else f"{type(exc).__name__}: {exc}"
    if stage == "fit" and isinstance(exc, ValueError):
        return "fit", f"the labeller refused the pair: {exc}"
    return "internal", f"{type(exc).__name__} while {'fitting' if stage == 'fit' else 'writing'}: {exc}"
