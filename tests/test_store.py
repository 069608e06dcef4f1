"""The project store: schema, queries for the CLI and web tool, reviews, jobs, concurrency, paths."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.cli import app
from app.errors import (
    ConflictError,
    InvalidArgument,
    InvalidProjectPath,
    PairNotFound,
    ProjectBusy,
    ProjectExists,
    ProjectNotFound,
    SchemaTooNew,
    StoreBusy,
)
from app.projects import (
    check_project_name,
    inside_project,
    project_dir_for_name,
    resolve_project_arg,
)
from app.store import PAIR_STATUSES, SCHEMA_VERSION, PairFilter, Store
from app.store.schema import migrations

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _fill(store: Store, n: int, *, gt_every: int = 2) -> list[int]:
    """Register ``n`` pairs of fake frames; pair k gets quality (k * 7 % n) / 100 once "fitted"."""
    ids = []
    with store.write():
        src = store.frames.register_source("/data/seq", "kitti", 1, [])
        frames = [store.frames.register(source_id=src, path=f"/data/seq/{i:06d}.bin", key="", name=f"{i:06d}",
                                       format="kitti", checksum=f"sha256:{i}", n_points=100)[0] for i in range(n + 1)]
        for k in range(n):
            pid, outcome = store.pairs.register(source_id=src, frame1_id=frames[k], frame2_id=frames[k + 1],
                                               name=f"p{k}", preset="fast",
                                               flow_kind="gt" if k % gt_every == 0 else "none")
            assert outcome == "added"
            ids.append(pid)
    return ids


def _fake_fit(store: Store, pair_id: int, quality: float | None, *, ok: bool = True, epe: float | None = None) -> int:
    fit = store.fits.begin(pair_id, job_id=None, preset="fast")
    store.fits.finish(fit["id"], {"ok": ok, "quality": quality, "outlier_share": 0.1, "epe3d": epe,
                                 "error": None if ok else "scan file x is missing", "config": {"a": 1},
                                 "n_boxes": 3, "n_kept": 1, "n_dynamic": 10, "final_loss": 0.5, "seconds": 1.0})
    return fit["id"]


@pytest.fixture
def store(tmp_path):
    s = Store.create(tmp_path / "proj")
    yield s
    s.close()


def test_schema_version_matches_the_migrations_and_pragmas_are_set(store):
    assert SCHEMA_VERSION == len(migrations.pending(_memory_db())) == 5
    assert store.db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert store.db.journal_mode == "wal"
    assert store.db.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert [m.name for m in migrations.applied(store.db)] == ["0001_initial", "0002_challenge_metric", "0003_fit_revisions",
                                                          "0004_fit_ego", "0005_fit_next_scan"]
    assert {"frames", "pairs", "fits", "label_sets", "reviews", "exports", "jobs"} <= set(store.db.table_names())
    assert store.integrity_check() == "ok"
    # Foreign keys are enforced: a pair cannot point at frames that do not exist.
    with pytest.raises(sqlite3.IntegrityError):
        with store.write() as db:
            db.execute("INSERT INTO pairs (source_id, frame1_id, frame2_id, name, preset, created_at, updated_at) "
                       "VALUES (99, 98, 97, 'x', 'fast', 'now', 'now')")


def _memory_db():
    from sqlite_utils import Database

    return Database(memory=True)


def test_create_open_and_refusals(tmp_path):
    with pytest.raises(ProjectNotFound, match="sfl init"):
        Store.open(tmp_path / "nothing")
    with Store.create(tmp_path / "a") as s:
        assert s.info()["name"] == "a" and (tmp_path / "a" / "fits").is_dir()
    with pytest.raises(ProjectExists, match="already an sfl project"):
        Store.create(tmp_path / "a")
    Store.create(tmp_path / "a", exist_ok=True).close()
    other = tmp_path / "data"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ProjectExists, match="other content"):
        Store.create(other)
    assert sorted(p.name for p in other.iterdir()) == ["keep.txt"]
    with pytest.raises(InvalidProjectPath):
        Store.create(tmp_path / "bad name!")


def test_permission_and_disk_errors_are_one_sentence(tmp_path, monkeypatch):
    import errno

    def denied(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", denied)
    res = runner.invoke(app, ["init", str(tmp_path / "locked" / "proj")])
    assert res.exit_code == 1 and "permission denied while creating the project folder" in res.output
    assert "Traceback" not in res.output
    from app.errors import DiskFullError, os_error

    full = os_error(OSError(errno.ENOSPC, "No space left on device", "/x/y"), "writing y")
    assert isinstance(full, DiskFullError) and str(full).startswith("disk full while writing y (/x/y)")
    assert os_error(OSError(errno.ENOENT, "gone"), "reading") is None


def test_a_newer_schema_is_refused(tmp_path):
    Store.create(tmp_path / "p").close()
    conn = sqlite3.connect(tmp_path / "p" / "project.db")
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(SchemaTooNew, match="upgrade sfl"):
        Store.open(tmp_path / "p")


def test_project_names_and_paths_cannot_escape(tmp_path):
    assert check_project_name("drive_07.v2") == "drive_07.v2"
    for bad in ("..", ".", ".hidden", "a/b", "a\\b", "", "x" * 101, "name with space", "../etc"):
        with pytest.raises(InvalidProjectPath):
            check_project_name(bad)
    assert project_dir_for_name(tmp_path, "demo") == tmp_path / "demo"
    with pytest.raises(InvalidProjectPath):
        project_dir_for_name(tmp_path, "../outside")
    assert resolve_project_arg("demo", projects_dir=tmp_path) == tmp_path / "demo"
    assert resolve_project_arg(str(tmp_path / "x" / "proj")) == tmp_path / "x" / "proj"
    for bad in ("bad name", str(tmp_path / "x" / ".hidden"), " "):
        with pytest.raises(InvalidProjectPath):
            resolve_project_arg(bad)
    root = tmp_path / "proj"
    root.mkdir()
    assert inside_project(root, "fits/000001/fit_000001.npz") == root.resolve() / "fits/000001/fit_000001.npz"
    for bad in ("../x.npz", "fits/../../x.npz", "/etc/passwd"):
        with pytest.raises(InvalidProjectPath):
            inside_project(root, bad)
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(InvalidProjectPath, match="outside the project"):
        inside_project(root, "link/secret.npz")


def test_list_pairs_pages_sorts_and_filters(store):
    ids = _fill(store, 12)
    for k, pid in enumerate(ids[:9]):
        _fake_fit(store, pid, quality=(k * 7 % 9) / 100, epe=k / 10 if k % 2 == 0 else None)
    _fake_fit(store, ids[9], quality=None, ok=False)
    counts = store.pairs.status_counts()
    assert counts == {"new": 2, "labelling": 0, "labelled": 9, "failed": 1, "accepted": 0, "rejected": 0}
    assert list(counts) == list(PAIR_STATUSES)

    worst_first = store.pairs.select(PairFilter(status="labelled"), sort="quality", descending=True)
    qualities = [r["quality"] for r in worst_first]
    assert qualities == sorted(qualities, reverse=True) and len(qualities) == 9
    best_first = store.pairs.select(sort="quality")
    assert [r["quality"] for r in best_first[:9]] == sorted(qualities)
    assert all(r["quality"] is None for r in best_first[9:])  # no value sorts last

    page1 = store.pairs.select(limit=5)
    page2 = store.pairs.select(limit=5, offset=5)
    page3 = store.pairs.select(limit=5, offset=10)
    assert [r["id"] for r in page1 + page2 + page3] == ids
    assert store.pairs.count() == 12 and store.pairs.count(PairFilter(status=["new", "failed"])) == 3
    assert {r["id"] for r in store.pairs.select(PairFilter(has_gt=True))} == set(ids[::2])
    assert all(0.02 <= r["quality"] <= 0.05 for r in store.pairs.select(PairFilter(quality_min=0.02, quality_max=0.05)))
    row = page1[0]
    assert {"id", "name", "status", "frame1", "frame2", "quality", "epe3d", "has_gt", "fit_id", "error"} <= set(row)
    assert row["frame1"] == "000000" and row["frame2"] == "000001" and row["has_gt"] is True
    failed = store.pairs.select(PairFilter(status="failed"))[0]
    assert failed["error"] == "scan file x is missing"
    with pytest.raises(InvalidArgument, match="unknown sort key"):
        store.pairs.select(sort="colour")
    with pytest.raises(InvalidArgument, match="unknown pair status"):
        store.pairs.select(PairFilter(status="done"))


def test_next_pair_to_review_is_the_worst_quality_first(store):
    ids = _fill(store, 4)
    for pid, q in zip(ids, (0.05, 0.30, 0.10, 0.20)):
        _fake_fit(store, pid, q)
    assert store.pairs.next_to_review()["id"] == ids[1]
    assert store.pairs.next_to_review(after=ids[1])["id"] == ids[3]
    store.reviews.add([ids[1]], "accept", reviewer="ana")
    assert store.pairs.next_to_review()["id"] == ids[3]
    assert store.summary()["next_review"] == ids[3]


def test_reviews_keep_history_and_the_latest_wins(store):
    ids = _fill(store, 3)
    _fake_fit(store, ids[0], 0.1)
    _fake_fit(store, ids[1], 0.2)
    store.reviews.add(ids[:2], "accept", reviewer="ana", note="looks right")
    store.reviews.add([ids[0]], "reject", reviewer="bo", note="box too small")
    assert store.pairs.get(ids[0])["status"] == "rejected" and store.pairs.get(ids[1])["status"] == "accepted"
    history = store.reviews.select(ids[0])
    assert [r["decision"] for r in history] == ["reject", "accept"] and history[0]["reviewer"] == "bo"
    assert store.pairs.get(ids[0])["review"]["note"] == "box too small"
    # Accepting needs a fit; the whole call is refused and nothing is recorded.
    with pytest.raises(ConflictError, match="no fit to accept"):
        store.reviews.add([ids[1], ids[2]], "accept", reviewer="ana")
    assert len(store.reviews.select()) == 3
    store.reviews.add([ids[2]], "reject", reviewer="ana")
    assert store.pairs.get(ids[2])["status"] == "rejected"
    with pytest.raises(PairNotFound):
        store.reviews.add([999], "reject", reviewer="ana")
    with pytest.raises(InvalidArgument):
        store.reviews.add([ids[0]], "maybe", reviewer="ana")


def test_a_decision_on_a_fit_that_is_no_longer_current_is_refused(store):
    ids = _fill(store, 2)
    first = _fake_fit(store, ids[0], 0.1)
    store.reviews.add([ids[0]], "accept", reviewer="ana", fit_id=first)  # the fit the page showed
    second = _fake_fit(store, ids[0], 0.2)  # re-labelled while another reviewer looked at the first
    assert second != first
    with pytest.raises(ConflictError, match=f"you judged fit #{first}, its current one is fit #{second}"):
        store.reviews.add([ids[0]], "reject", reviewer="bo", fit_id=first)
    assert [r["decision"] for r in store.reviews.select(ids[0])] == ["accept"]  # nothing recorded
    assert store.pairs.get(ids[0])["status"] != "rejected"
    row = store.reviews.add([ids[0]], "reject", reviewer="bo", fit_id=second)[0]
    assert row["fit_id"] == second
    with pytest.raises(ConflictError, match="its current one is no fit"):
        store.reviews.add([ids[1]], "reject", reviewer="bo", fit_id=first)
    with pytest.raises(InvalidArgument, match="one by one"):
        store.reviews.add(ids, "reject", reviewer="bo", fit_id=second)


def test_summary_counts_and_means(store):
    ids = _fill(store, 4, gt_every=1)
    _fake_fit(store, ids[0], 0.1, epe=0.2)
    _fake_fit(store, ids[1], 0.3, epe=0.4)
    _fake_fit(store, ids[2], None, ok=False)
    s = store.summary()
    assert s["pairs"] == 4 and s["frames"] == 5 and s["fits"] == 3 and s["with_gt"] == 4
    assert s["mean_quality"] == pytest.approx(0.2) and s["mean_epe3d"] == pytest.approx(0.3)
    assert s["failed"] == 1 and s["failures"] == [{"pair_id": ids[2], "name": "p2", "error": "scan file x is missing"}]
    json.dumps(s, allow_nan=False)


def test_jobs_refuse_a_second_live_run_and_recover_a_dead_one(store):
    ids = _fill(store, 3)
    job = store.jobs.start("label", {"x": 1})
    with pytest.raises(ProjectBusy, match="already running a label job"):
        store.jobs.start("label", {})
    fit = store.fits.begin(ids[0], job_id=job["id"], preset="fast")
    assert store.pairs.get(ids[0])["status"] == "labelling"
    # Pretend the process died: a pid that cannot exist on this host.
    with store.write() as db:
        db.execute("UPDATE jobs SET pid = ? WHERE id = ?", [2**22 + 12345, job["id"]])
    job2 = store.jobs.start("label", {})
    assert store.jobs.get(job["id"])["state"] == "interrupted"
    assert store.fits.get(fit["id"])["state"] == "interrupted"
    assert store.pairs.get(ids[0])["status"] == "new"
    # A late result of the dead run's task is not recorded over the recovered state.
    assert store.fits.finish(fit["id"], {"ok": True, "quality": 0.1}) is False
    assert store.pairs.get(ids[0])["status"] == "new" and store.pairs.get(ids[0])["fit_id"] is None
    store.jobs.request_cancel(job2["id"])
    assert store.jobs.cancel_requested(job2["id"])
    store.jobs.finish(job2["id"], "cancelled")
    assert store.jobs.get(job2["id"])["state"] == "cancelled"


def test_label_sets_are_created_once(store):
    ids = _fill(store, 1)
    fid = _fake_fit(store, ids[0], 0.1)
    a = store.label_sets.ensure(fit_id=fid, augment="paper", config={"x": 1.0}, seed=5, variants=3)
    b = store.label_sets.ensure(fit_id=fid, augment="paper", config={"x": 1.0}, seed=5, variants=3)
    c = store.label_sets.ensure(fit_id=fid, augment="paper", config={"x": 2.0}, seed=5, variants=3)
    assert a["id"] == b["id"] != c["id"] and a["config"] == {"x": 1.0}


def test_readers_are_not_blocked_by_a_writer_and_writers_queue(tmp_path):
    Store.create(tmp_path / "p").close()
    writer = Store.open(tmp_path / "p")
    reader = Store.open(tmp_path / "p")
    impatient = Store.open(tmp_path / "p", busy_timeout=0.2)
    _fill(writer, 2)
    entered, release = threading.Event(), threading.Event()

    def hold():
        with writer.write() as db:
            db.execute("UPDATE pairs SET preset = 'kitti'")
            entered.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    assert entered.wait(5)
    # The reader sees the last committed state while the write is open.
    assert {r["preset"] for r in reader.pairs.select()} == {"fast"}
    with pytest.raises(StoreBusy, match="locked by another writer"):
        with impatient.write() as db:
            db.execute("UPDATE pairs SET preset = 'nuscenes'")
    release.set()
    t.join()
    assert {r["preset"] for r in reader.pairs.select()} == {"kitti"}
    for s in (writer, reader, impatient):
        s.close()


def _labelled_project(tmp_path) -> Path:
    root = tmp_path / "cli-proj"
    with Store.create(root) as s:
        ids = _fill(s, 3)
        _fake_fit(s, ids[0], 0.2, epe=0.1)
        _fake_fit(s, ids[1], 0.4)
    return root


def test_status_and_pairs_json_contract(tmp_path):
    root = _labelled_project(tmp_path)
    res = runner.invoke(app, ["status", str(root), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert s["schema"] == "sfl.status" and s["schema_version"] == 1 and s["ok"] is True
    assert s["db_schema_version"] == SCHEMA_VERSION
    assert s["counts"]["labelled"] == 2 and s["counts"]["new"] == 1 and s["pairs"] == 3
    assert s["next_review"] == 2 and s["mean_quality"] == pytest.approx(0.3)
    res = runner.invoke(app, ["pairs", str(root), "--json", "--sort", "quality", "--desc"])
    p = json.loads(res.output)
    assert p["schema"] == "sfl.pairs" and p["total"] == 3
    assert [r["id"] for r in p["pairs"]] == [2, 1, 3]
    assert p["pairs"][1]["epe3d"] == pytest.approx(0.1) and p["pairs"][0]["epe3d"] is None
    res = runner.invoke(app, ["pairs", str(root), "--status", "new"])
    assert res.exit_code == 0 and "1 of 1 pairs (status new)" in res.output
    res = runner.invoke(app, ["pairs", str(root), "--sort", "colour", "--json"])
    assert res.exit_code == 2
    err = json.loads(res.stdout.splitlines()[0])
    assert err["ok"] is False and err["status"] == 2 and "unknown sort key" in err["error"]
    res = runner.invoke(app, ["status", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "no sfl project" in res.output and "Traceback" not in res.output


def test_init_review_and_status_text(tmp_path):
    root = tmp_path / "fresh"
    res = runner.invoke(app, ["init", str(root), "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["created"] is True
    res = runner.invoke(app, ["init", str(root)])
    assert res.exit_code == 0 and "already exists" in res.output
    root = _labelled_project(tmp_path)
    res = runner.invoke(app, ["review", str(root), "1-2", "accept", "--reviewer", "ana", "--note", "fine"])
    assert res.exit_code == 0 and "accepted 2 pairs: 1, 2" in res.output
    res = runner.invoke(app, ["review", str(root), "3", "accept"])
    assert res.exit_code == 1 and "no fit to accept" in res.output
    res = runner.invoke(app, ["review", str(root), "1", "perhaps"])
    assert res.exit_code == 2 and "accept or reject" in res.output
    res = runner.invoke(app, ["status", str(root)])
    assert res.exit_code == 0 and "accepted 2" in res.output and "mean quality 0.300 m" in res.output
    assert "(0 pairs on an edited revision)" in res.output


def test_fits_command_lists_a_pairs_revisions(tmp_path):
    root = _labelled_project(tmp_path)
    with Store.open(root) as s:
        newer = _fake_fit(s, 1, 0.15)
        first = s.fits.get(newer)["parent_fit_id"]
    runner.invoke(app, ["review", str(root), "1", "accept", "--reviewer", "ana", "--fit", str(newer)])
    res = runner.invoke(app, ["fits", str(root), "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["schema"] == "sfl.fits" and [f["id"] for f in out["fits"]] == [newer, first]
    top = out["fits"][0]
    assert top["current"] and top["accepted"] and top["origin"] == "auto" and top["parent_fit_id"] == first
    assert not out["fits"][1]["current"] and not out["fits"][1]["accepted"]
    res = runner.invoke(app, ["fits", str(root), "1"])
    assert res.exit_code == 0 and "* current revision" in res.output and f"{newer:>5} ok" in res.output
    res = runner.invoke(app, ["fits", str(root), "9"])
    assert res.exit_code != 0 and "9" in res.output and "Traceback" not in res.output


def test_status_and_pairs_do_not_import_torch_or_open3d(tmp_path):
    root = _labelled_project(tmp_path)
    code = (
        "import sys, time\n"
        "t = time.perf_counter()\n"
        "from typer.testing import CliRunner\n"
        "from app.cli import app\n"
        "r = CliRunner()\n"
        f"for args in (['status', {str(root)!r}], ['status', {str(root)!r}, '--json'], ['pairs', {str(root)!r}],\n"
        f"             ['pairs', {str(root)!r}, '--json'], ['label', '--help'], ['export', '--help']):\n"
        "    res = r.invoke(app, args)\n"
        "    assert res.exit_code == 0, (args, res.output)\n"
        "print(','.join(m for m in ('torch', 'open3d', 'scipy.spatial') if m in sys.modules) or 'none')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "none", out.stderr


def test_the_store_knows_the_flow_kinds_the_library_defines():
    from app.store import FLOW_KINDS, GT_FLOW_KINDS
    from sfl_core import types

    assert FLOW_KINDS == types.FLOW_KINDS and GT_FLOW_KINDS == types.GT_FLOW_KINDS


def test_a_version_1_project_is_migrated_on_open_and_keeps_its_rows(tmp_path):
    with Store.create(tmp_path / "old") as s:
        ids = _fill(s, 2)
        _fake_fit(s, ids[0], 0.1)
    conn = sqlite3.connect(tmp_path / "old" / "project.db")
    conn.executescript("DROP INDEX idx_pairs_mdyn; ALTER TABLE pairs DROP COLUMN mdyn; ALTER TABLE fits DROP COLUMN mdyn; "
                       "ALTER TABLE fits DROP COLUMN parent_fit_id; ALTER TABLE fits DROP COLUMN origin; "
                       "ALTER TABLE fits DROP COLUMN author; ALTER TABLE fits DROP COLUMN edit_log; "
                       "ALTER TABLE fits DROP COLUMN ego_mode; ALTER TABLE fits DROP COLUMN ego_dt_m; "
                       "ALTER TABLE fits DROP COLUMN ego_drot_deg; ALTER TABLE fits DROP COLUMN ego_flag; "
                       "ALTER TABLE fits DROP COLUMN next_scan; "
                       "DELETE FROM _sqlite_migrations WHERE name IN ('0002_challenge_metric', '0003_fit_revisions', "
                       "'0004_fit_ego', '0005_fit_next_scan'); PRAGMA user_version = 1;")
    conn.close()
    with Store.open(tmp_path / "old") as s:
        assert s.info()["schema_version"] == SCHEMA_VERSION == 5
        row = s.pairs.get(ids[0])
        assert row["quality"] == pytest.approx(0.1) and row["mdyn"] is None and row["fit"]["mdyn"] is None
        assert row["fit"]["origin"] == "auto" and row["fit"]["parent_fit_id"] is None
        assert row["fit"]["ego_mode"] is None and row["fit"]["ego_flag"] is None and row["fit"]["next_scan"] is None
        assert [m.name for m in migrations.applied(s.db)][-1] == "0005_fit_next_scan"


def test_fits_are_revisions_with_a_parent_origin_and_author(store):
    ids = _fill(store, 1)
    first = _fake_fit(store, ids[0], 0.3)
    second = _fake_fit(store, ids[0], 0.2)
    assert store.fits.get(first)["parent_fit_id"] is None and store.fits.get(second)["parent_fit_id"] == first
    edited = store.fits.begin(ids[0], job_id=None, preset="fast", origin="edited", author="ana",
                              edit_log=[{"op": "set_static", "box": 3}])
    assert edited["parent_fit_id"] == second and edited["origin"] == "edited" and edited["author"] == "ana"
    assert edited["edit_log"] == [{"op": "set_static", "box": 3}]
    store.fits.finish(edited["id"], {"ok": True, "quality": 0.1, "outlier_share": 0.0, "config": {"a": 1},
                                     "n_boxes": 3, "n_kept": 1, "n_dynamic": 5, "final_loss": 0.1, "seconds": 0.1})
    assert [f["id"] for f in store.fits.select(ids[0])] == [edited["id"], second, first]  # every revision kept
    assert store.summary()["edited"] == 1
    with pytest.raises(ValueError, match="origin"):
        store.fits.begin(ids[0], job_id=None, preset="fast", origin="magic")
    # An edit names the revision it was made on; checked when the revision begins, so that two
    # edits of one revision cannot both land.
    with pytest.raises(ConflictError, match=f"you edited fit #{second}, its current one is fit #{edited['id']}"):
        store.fits.begin(ids[0], job_id=None, preset="fast", origin="edited", author="bo", base_fit_id=second)
    assert [f["id"] for f in store.fits.select(ids[0])][0] == edited["id"]  # nothing recorded


def _dead_job(store) -> dict:
    """A label job whose process has already exited (as after a kill -9 or a full disk)."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    job = store.jobs.start("label", {})
    with store.write() as db:
        db.execute("UPDATE jobs SET pid = ? WHERE id = ?", [dead.pid, job["id"]])
    return job


def test_a_run_whose_process_died_reads_as_interrupted_and_its_pairs_come_back(tmp_path):
    from web_helpers import make_project

    from app.batch import label_project

    root = make_project(tmp_path / "projects", "demo", n_pairs=2, labelled=1)
    with Store.open(root) as store:
        job = _dead_job(store)
        fit = store.fits.begin(2, job_id=job["id"], preset="fast")
        assert store.pairs.get(2)["status"] == "labelling"
        seen = store.jobs.get(job["id"])
        assert seen["state"] == "interrupted" and "is gone" in seen["message"]  # read as it is, not running
        assert store.jobs.running() == [] and store.summary()["jobs_running"] == []
        assert [j["id"] for j in store.jobs.select(state="interrupted")] == [job["id"]]
        # A review of the pair goes through: nothing is labelling it any more.
        store.reviews.add([2], "reject", reviewer="x")
        assert store.pairs.get(2)["status"] == "rejected" and store.fits.get(fit["id"])["state"] == "interrupted"
        # The next label run says what an earlier dead run left and it put back.
        job2 = _dead_job(store)
        store.fits.begin(1, job_id=job2["id"], preset="fast")
        report = label_project(store, engine="inline", pair_ids=[2])
        assert report.recovered == 1 and store.pairs.get(1)["status"] == "labelled"


def test_on_a_full_disk_reads_work_and_writes_say_disk_full(tmp_path, small_disk):
    from sfl_core.io import save_pair
    from sfl_core.synthetic import simulate_pair

    from app.errors import DiskFullError
    from app.importer import import_source

    disk = small_disk(1024)
    data = tmp_path / "data"
    data.mkdir()
    save_pair(data / "pair_000.npz", simulate_pair("tiny", seed=1).pair)
    with Store.create(disk / "p") as store:
        import_source(store, data, "pairs", preset="fast")
    try:  # fill the disk to the last block
        with open(disk / "filler", "wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)
    except OSError:
        pass
    with Store.open(disk / "p") as store:
        assert store.read_only and store.summary()["pairs"] == 1  # reading works
        with pytest.raises(DiskFullError, match="disk holding .* is full"):
            store.reviews.add([1], "reject", reviewer="x")
    res = CliRunner().invoke(app, ["status", str(disk / "p")])
    assert res.exit_code == 0 and "pairs 1" in res.output and "not a readable" not in res.output
    res = CliRunner().invoke(app, ["review", str(disk / "p"), "1", "reject"])
    assert res.exit_code == 1 and "is full" in res.output
    (disk / "filler").unlink()
    with Store.open(disk / "p") as store:
        assert not store.read_only and store.reviews.add([1], "reject", reviewer="x")
