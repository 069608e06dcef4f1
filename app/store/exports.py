"""The ``exports`` table: what was exported, when, where, and the manifest's checksum."""

from __future__ import annotations

from app.errors import ExportNotFound

from .base import Table, from_json, software_version, to_json, utc_now


def _export_row(row: dict) -> dict:
    row["params"] = from_json(row["params"])
    return row


class ExportTable(Table):
    """``store.exports``: the finished exports of a project."""

    def add(self, *, path: str, format: str, params: dict, n_pairs: int, n_samples: int,
            manifest_sha256: str) -> dict:
        """Record a finished export; returns its row (as :meth:`get`)."""
        with self.store.write() as db:
            cur = db.execute(
                "INSERT INTO exports (path, format, params, n_pairs, n_samples, manifest_sha256, software_version, "
                "created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [path, format, to_json(params), int(n_pairs), int(n_samples), manifest_sha256, software_version(),
                 utc_now()],
            )
        return self.get(int(cur.lastrowid))

    def get(self, export_id: int) -> dict:
        """Export row: ``id, path, format, params`` (dict), ``n_pairs, n_samples, manifest_sha256,
        software_version, created_at``."""
        row = self._one("SELECT * FROM exports WHERE id = ?", [int(export_id)])
        if row is None:
            raise ExportNotFound(export_id)
        return _export_row(row)

    def select(self) -> list[dict]:
        """Every export, newest first."""
        return [_export_row(r) for r in self._q("SELECT * FROM exports ORDER BY id DESC")]
