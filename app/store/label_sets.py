"""The ``label_sets`` table: an augmentation config, a seed and a variant count, tied to a fit."""

from __future__ import annotations

import hashlib

from app.errors import InvalidArgument, LabelSetNotFound

from .base import Table, from_json, to_json, utc_now


def _label_set_row(row: dict) -> dict:
    row["config"] = from_json(row["config"])
    return row


class LabelSetTable(Table):
    """``store.label_sets``: the label sets of a project's fits."""

    def ensure(self, *, fit_id: int, augment: str, config: dict, seed: int, variants: int) -> dict:
        """The label set of ``fit_id`` with this augmentation config, seed and variant count
        (created when new): ``id, fit_id, augment, config`` (dict), ``config_hash, seed, variants,
        created_at``."""
        text = to_json(config)
        digest = hashlib.sha256(text.encode()).hexdigest()
        if int(variants) < 1:
            raise InvalidArgument(f"variants must be >= 1, got {variants}")
        self.store.fits.get(fit_id)
        with self.store.write() as db:
            db.execute(
                "INSERT INTO label_sets (fit_id, augment, config, config_hash, seed, variants, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (fit_id, config_hash, seed, variants) DO NOTHING",
                [int(fit_id), augment, text, digest, int(seed), int(variants), utc_now()],
            )
        row = self._one("SELECT * FROM label_sets WHERE fit_id = ? AND config_hash = ? AND seed = ? AND variants = ?",
                        [int(fit_id), digest, int(seed), int(variants)])
        return _label_set_row(row)

    def get(self, label_set_id: int) -> dict:
        """A label set row (as :meth:`ensure`)."""
        row = self._one("SELECT * FROM label_sets WHERE id = ?", [int(label_set_id)])
        if row is None:
            raise LabelSetNotFound(label_set_id)
        return _label_set_row(row)
