"""A reviewer's edit of a pair's fit, saved as a new revision (``sfl_core.labeller.edit`` does the
maths; this module checks the revision edited is still current, writes the files and records the
revision with its quality and metrics, as a labelling run does)."""

from __future__ import annotations

import time

from app.errors import ConflictError
from app.labelling import PairResult, _finite, fit_metrics
from app.pair_io import read_fit_files, read_pair, write_fit_files
from app.store import Store, software_version


def edit_pair(store: Store, pair_id: int, *, base_fit_id: int, ops: list[dict], author: str) -> dict:
    """Apply ``ops`` (:mod:`sfl_core.labeller.edit`) to fit ``base_fit_id`` of pair ``pair_id``
    and record the result as the pair's new current revision (origin ``edited``, parent the base,
    ``author``, the operations as its edit log). Returns the new fit row.

    :class:`ConflictError` when ``base_fit_id`` is not the pair's current fit (re-labelled or
    edited since: optimistic concurrency on the revision); ``ValueError`` for a bad operation,
    before anything is recorded.
    """
    from sfl_core.labeller.capture import capture_times
    from sfl_core.labeller.edit import edit_fit
    from sfl_core.quality import label_quality

    author = (author or "").strip()
    if not author:
        raise ValueError("an edit needs an author name")
    base = store.fits.get(base_fit_id)
    if base["pair_id"] != int(pair_id):
        raise ConflictError(f"fit #{int(base_fit_id)} is not a fit of pair {pair_id}")
    t0 = time.perf_counter()
    pair = read_pair(store.pairs.source(pair_id))
    fit, ground1 = read_fit_files(store.project_file(base["path"]),
                                  store.project_file(base["ground_path"]) if base["ground_path"] else None,
                                  n_rows=len(pair.pc1), what=f"fit {base_fit_id} of pair {pair_id}")
    edited = edit_fit(fit, pair.pc1, ops, target=pair.pc2, capture=capture_times(pair))  # ValueError for a bad operation: nothing recorded yet
    new = store.fits.begin(pair_id, job_id=None, preset=base["preset"], origin="edited", author=author,
                           edit_log=[dict(op) for op in ops], base_fit_id=base_fit_id)  # 409 when no longer current
    try:
        report = label_quality(pair.pc1, edited, pair.pc2, ground=edited.ground1)
        metrics = fit_metrics(pair, edited)
        digest = write_fit_files(edited, store.project_file(new["path"]), store.project_file(new["ground_path"]))
    except Exception as exc:
        store.fits.finish(new["id"], PairResult(pair_id=pair_id, fit_id=new["id"], ok=False, error=str(exc),
                                                error_kind="internal").to_dict())
        raise
    store.fits.finish(new["id"], PairResult(
        pair_id=pair_id, fit_id=new["id"], ok=True, config=base["config"], checksum=digest,
        final_loss=base["final_loss"], quality=_finite(report.quality), outlier_share=_finite(report.outlier_share),
        n_boxes=int(len(edited.boxes)), n_kept=edited.n_kept, n_dynamic=int(edited.dynamic.sum()),
        epe3d=metrics["epe3d"] if metrics else None, mdyn=metrics.get("mdyn") if metrics else None, metrics=metrics,
        seconds=time.perf_counter() - t0, worker=f"edit:{author}", software_version=software_version(),
        # Edits move boxes, never the ego motion: the revision keeps its base's ego record, and
        # what the labeller's next-scan step did for the base.
        ego_mode=base.get("ego_mode"), ego_dt_m=base.get("ego_dt_m"), ego_drot_deg=base.get("ego_drot_deg"),
        ego_flag=base.get("ego_flag"), next_scan=base.get("next_scan"),
    ).to_dict())
    return store.fits.get(new["id"])
