"""``sfl estimate``: one pair in, one motion fit out (a thin client of ``sfl_core.estimate``)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np


def _with_overrides(preset: str, *, points, iters, seed):
    from sfl_core.labeller.config import resolve_labeller_config

    cfg = resolve_labeller_config(preset)
    pre, opt = cfg.preprocess, cfg.optimize
    if points is not None:  # "all": no sampling, every non-ground row in the crop
        pre = dataclasses.replace(pre, n_points=None if points == "all" else points)
    if seed is not None:
        pre = dataclasses.replace(pre, seed=seed)
    if iters is not None:
        opt = dataclasses.replace(opt, iterations=iters)
    return dataclasses.replace(cfg, preprocess=pre, optimize=opt)


def fit_to_camera(fit):
    """The same fit expressed in the camera frame (x right, y down, z forward).

    Flow, transforms and box centres are converted; box sizes keep their meaning and yaw stays
    the heading about the vertical (camera -y) axis, measured from the camera +z (forward) axis.
    """
    from sfl_core.frames import lidar_to_camera, transform_lidar_to_camera

    boxes = fit.boxes.copy()
    if len(boxes):
        boxes[:, :3] = lidar_to_camera(boxes[:, :3])
    box_T = np.stack([transform_lidar_to_camera(T) for T in fit.box_T]) if len(fit.box_T) else fit.box_T
    info = dict(fit.info, frame="camera")
    return dataclasses.replace(
        fit, ego_T=transform_lidar_to_camera(fit.ego_T), boxes=boxes, box_T=box_T,
        flow=lidar_to_camera(fit.flow), info=info,
    )


def default_preset(*, source=None, pair=None) -> str:
    """The labeller preset that fits the input (:func:`sfl_core.io.preset_for`): by scan format
    for SOURCE, by pair format for --pair. Unrecognised inputs get ``kitti`` and fail later, at
    loading, with the reason."""
    from sfl_core.io import preset_for
    from sfl_core.io.pairs import detect_pair_format
    from sfl_core.io.scan import detect_scan_format

    try:
        return preset_for(detect_pair_format(pair) if pair is not None else detect_scan_format(source))
    except (ValueError, OSError):
        return "kitti"


def run_estimate(*, source, target, pair, out, preset, frame, points, iters, seed, threads,
                 ego: str | None = None, next_scan=None, log_next: bool = True) -> str:
    """Load, fit, save; return the one-line summary. Raises ValueError/FileNotFoundError on bad input.

    preset: a labeller preset name, or None to pick one from the input's format (:func:`default_preset`).
    points: None (the preset's sample size), a number of points per scan, or ``"all"``.
    ego: ``estimate``, ``poses`` or ``poses-init`` (None: the preset's); a pair file's ``ego_T``
    (its poses) is what the last two use, two scans have none and are estimated.
    next_scan: optional path of the scan after the target (any scan format, in ``frame``): slow
    movers are looked for against it too (:mod:`sfl_core.labeller.next_scan`). log_next: a
    ``pair`` that is an Argoverse 2 log with a sweep after the pair's gets that sweep as its
    next scan (and its pose, where the log has one), unless False or ``next_scan`` is given.
    """
    import torch

    from app.labelling import fit_metrics
    from sfl_core.io import load_pair, load_pair_from_scans, load_scan
    from sfl_core.io.pairs import av2_sweep_after, detect_pair_format
    from sfl_core.labeller.fit import save_fit
    from sfl_core.pipeline import estimate

    torch.set_num_threads(threads)
    if preset is None:
        preset = default_preset(source=source, pair=pair)
    cfg = _with_overrides(preset, points=points, iters=iters, seed=seed)
    if ego is not None:
        cfg = dataclasses.replace(cfg, ego_mode=ego)
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"--out must end in .npz, got {out}")
    if not out.parent.exists():
        raise FileNotFoundError(f"{out.parent}: output folder does not exist")
    t_load = time.perf_counter()
    if pair is not None:
        p = load_pair(pair, frame=frame if frame == "camera" else None)
    else:
        p = load_pair_from_scans(source, target, frame=frame)
    later = None if next_scan is None else load_scan(next_scan, frame=frame)
    later_ego, later_path = None, next_scan
    if later is None and log_next and pair is not None and detect_pair_format(pair) == "av2-log":
        found = av2_sweep_after(p.source[0], p.source[1])  # the pair's two sweeps
        if found is not None:
            later_path, later_ego = found
            later = load_scan(later_path, format="argoverse2")
    t0 = time.perf_counter()
    fit = estimate(p, cfg, pose_ego=p.ego_T, next_scan=later, next_pose_ego=later_ego)
    elapsed = time.perf_counter() - t0
    metrics = fit_metrics(p, fit)
    info = dict(fit.info, frame="lidar", load_s=t0 - t_load, source=list(p.source))
    if later_path is not None:
        info["next_scan"] = dict(info["next_scan"], scan=str(later_path))
    if metrics is not None:
        info["metrics"] = {k: v for k, v in metrics.items() if not k.endswith("buckets")}
    fit = dataclasses.replace(fit, info=info)
    if frame == "camera":
        fit = fit_to_camera(fit)
    save_fit(out, fit)
    line = (f"{out}: {elapsed:.2f} s, {len(p.pc1)} source rows, {fit.n_kept} of {len(fit.boxes)} boxes kept, "
            f"{int(fit.dynamic.sum())} dynamic rows, final loss {fit.final_loss:.4f}, preset {preset}"
            + _ego_words(fit.info.get("ego")) + _capture_words(fit.info.get("capture"))
            + _next_words(fit.info.get("next_scan"), log=later is not None and next_scan is None))
    return line if metrics is None else line + "\n" + metrics_line(metrics, p.flow_kind)


def _ego_words(ego: dict | None) -> str:
    """``, ego poses-init (0.002 m, 0.01 deg from the poses)``: where the fit's ego motion came from."""
    if not ego:
        return ""
    words = f", ego {ego.get('mode')}"
    if ego.get("dt_m") is not None:
        words += f" ({ego['dt_m']:.3f} m, {ego['drot_deg']:.2f} deg from the poses)"
    return words


def _capture_words(capture: dict | None) -> str:
    """``, 3 of 4 fast boxes refitted with the capture times``: what the capture step did, when it ran."""
    if not capture or not capture.get("boxes"):
        return ""
    return f", {capture['refitted']} of {capture['boxes']} fast boxes refitted with the capture times"


def _next_words(report: dict | None, *, log: bool = False) -> str:
    """``, next scan: 2 slow movers (3 found against it, 1 contradicted by the pair)``: what the
    next-scan step did, when it ran (:func:`app.labelling.next_scan_words`); ``log``: the scan
    was the log's next sweep, which the line names."""
    from app.labelling import next_scan_words

    if not report or "found" not in report:
        return ""
    where = f" (the log's next sweep {Path(report['scan']).name})" if log and report.get("scan") else ""
    return f", next scan{where}: {next_scan_words(report)}"


def metrics_line(m: dict, flow_kind: str) -> str:
    """One line of the fit's scores against the pair's flow (``fit_metrics``), saying what that flow is."""
    def f(key):
        v = m.get(key)
        return "-" if v is None else f"{v:.4f}"

    what, name = {"gt": ("ground truth", "EPE3D"), "ego-only": ("ego-motion-only flow", "ego EPE"),
                  "pseudo": ("pseudo-labels", "pseudo EPE")}.get(flow_kind, (f"{flow_kind} flow", "EPE"))
    parts = [f"against the {what}: {name} {f('epe3d')} m", f"AccS {f('acc3d_strict')}", f"AccR {f('acc3d_relax')}"]
    if "epe_dynamic" in m:
        parts.append(f"dynamic EPE {f('epe_dynamic')} m")
    if "mdyn" in m:
        parts.append(f"mDyn {f('mdyn')} (CAR {f('dyn_car')}, OTHER_VEHICLES {f('dyn_other_vehicles')}, "
                     f"PEDESTRIAN {f('dyn_pedestrian')}, WHEELED_VRU {f('dyn_wheeled_vru')})")
        parts.append(f"three-way {f('epe_threeway')} (FD {f('epe_fg_dynamic')}, FS {f('epe_fg_static')}, "
                     f"BS {f('epe_bg_static')})")
    return ", ".join(parts)
