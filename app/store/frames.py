"""The ``sources`` and ``frames`` tables: what was imported from where, one row per scan."""

from __future__ import annotations

from app.errors import FrameNotFound

from .base import Table, finite_or_none, from_json, to_json, utc_now


def _frame_row(row: dict) -> dict:
    row["pose"] = from_json(row["pose"])
    return row


class FrameTable(Table):
    """``store.frames``: imported sources and their scans."""

    def get(self, frame_id: int) -> dict:
        """Frame row: ``id, source_id, path, key, name, format, frame_index, timestamp, n_points,
        checksum, pose`` (pose: 16 numbers row-major or None)."""
        row = self._one("SELECT * FROM frames WHERE id = ?", [int(frame_id)])
        if row is None:
            raise FrameNotFound(frame_id)
        return _frame_row(row)

    def poses_of_pair(self, pair_id: int) -> tuple[list[float] | None, list[float] | None]:
        """The poses (16 numbers row-major ``T_world_sensor``, or None) of pair ``pair_id``'s
        source and target frames; ``(None, None)`` for an unknown pair."""
        row = self._one("SELECT f1.pose AS pose1, f2.pose AS pose2 FROM pairs p JOIN frames f1 ON f1.id = p.frame1_id "
                        "JOIN frames f2 ON f2.id = p.frame2_id WHERE p.id = ?", [int(pair_id)])
        if row is None:
            return None, None
        return from_json(row["pose1"]), from_json(row["pose2"])

    def find(self, path: str, key: str = "") -> dict | None:
        """The frame registered for ``(path, key)``, or None (rows as :meth:`get`)."""
        row = self._one("SELECT * FROM frames WHERE path = ? AND key = ?", [str(path), key])
        return None if row is None else _frame_row(row)

    def register_source(self, path: str, format: str, step: int, notes: list[str]) -> int:
        """Insert or refresh a source row; return its id. Called inside ``with store.write():``."""
        self._need_tx()
        cur = self.db.execute(
            "INSERT INTO sources (path, format, step, imported_at, notes) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT (path, format, step) DO UPDATE SET imported_at = excluded.imported_at, notes = excluded.notes "
            "RETURNING id", [path, format, int(step), utc_now(), to_json(notes)],
        )
        return int(cur.fetchone()[0])

    def by_checksum(self) -> dict[tuple[str, str], int]:
        """``{(checksum, key): frame id}`` of every registered frame (the lowest id where files repeat):
        what an import compares new scans with to find ones already in the project under other paths."""
        rows = self.db.execute("SELECT checksum, key, min(id) FROM frames GROUP BY checksum, key").fetchall()
        return {(c, k): int(i) for c, k, i in rows}

    def register(
        self, *, source_id: int, path: str, key: str, name: str, format: str, checksum: str,
        frame_index: int | None = None, timestamp: float | None = None, n_points: int | None = None,
        pose: list[float] | None = None,
    ) -> tuple[int, str]:
        """Insert a frame, or find the existing one for ``(path, key)``; return ``(id, outcome)``.

        outcome: ``"added"``, ``"kept"`` (same checksum) or ``"changed"`` (the file differs from the
        one registered; its row is updated and the pairs using it go back to ``new``). Called
        inside ``with store.write():``.
        """
        self._need_tx()
        old = self._one("SELECT id, checksum FROM frames WHERE path = ? AND key = ?", [path, key])
        pose_json = None if pose is None else to_json(pose)
        if old is None:
            cur = self.db.execute(
                "INSERT INTO frames (source_id, path, key, name, format, frame_index, timestamp, n_points, checksum, pose) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [source_id, path, key, name, format, frame_index, finite_or_none(timestamp), n_points, checksum, pose_json],
            )
            return int(cur.lastrowid), "added"
        if old["checksum"] == checksum:
            if pose_json is not None:  # poses found since (a calibration added, --poses)
                self.db.execute("UPDATE frames SET pose = ? WHERE id = ? AND pose IS NOT ?", [pose_json, old["id"], pose_json])
            return int(old["id"]), "kept"
        self.db.execute(
            "UPDATE frames SET format = ?, frame_index = ?, timestamp = ?, n_points = ?, checksum = ?, pose = ? WHERE id = ?",
            [format, frame_index, finite_or_none(timestamp), n_points, checksum, pose_json, old["id"]],
        )
        self.store.pairs.reset_for_frame(old["id"])
        return int(old["id"]), "changed"
