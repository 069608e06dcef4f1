"""The project store: a project folder with ``project.db`` (SQLite through sqlite-utils, WAL mode,
foreign keys on, versioned by migrations) and the array files it references.

``Store`` owns the connection; each table has its own module and object (``store.pairs``,
``store.fits``, ...). Errors are in :mod:`app.errors`. Importing this package imports neither
numpy nor torch, so ``sfl status`` and ``sfl pairs`` start in a fraction of a second.
"""

from .base import software_version as software_version
from .base import utc_now as utc_now
from .db import DB_NAME as DB_NAME
from .db import Store as Store
from .fits import FITS_DIR as FITS_DIR
from .pairs import LABELLED_STATUSES as LABELLED_STATUSES
from .pairs import PENDING_STATUSES as PENDING_STATUSES
from .pairs import SORT_KEYS as SORT_KEYS
from .pairs import FrameSource as FrameSource
from .pairs import PairFilter as PairFilter
from .pairs import PairSource as PairSource
from .schema import DECISIONS as DECISIONS
from .schema import FLOW_KINDS as FLOW_KINDS
from .schema import GT_FLOW_KINDS as GT_FLOW_KINDS
from .schema import PAIR_STATUSES as PAIR_STATUSES
from .schema import SCHEMA_VERSION as SCHEMA_VERSION

__all__ = [
    "DB_NAME", "DECISIONS", "FITS_DIR", "FLOW_KINDS", "FrameSource", "GT_FLOW_KINDS", "LABELLED_STATUSES",
    "PAIR_STATUSES", "PENDING_STATUSES", "PairFilter", "PairSource", "SCHEMA_VERSION", "SORT_KEYS", "Store",
    "software_version", "utc_now",
]
