"""The project store: a project folder with ``project.db`` (SQLite through sqlite-utils, WAL mode,
foreign keys on, versioned by migrations) and the array files it references.

Importing this package imports neither numpy nor torch, so ``sfl status`` and ``sfl pairs``
start in a fraction of a second.
"""

from .db import DB_NAME as DB_NAME
from .db import FITS_DIR as FITS_DIR
from .db import GT_FLOW_KINDS as GT_FLOW_KINDS
from .db import LABELLED_STATUSES as LABELLED_STATUSES
from .db import PENDING_STATUSES as PENDING_STATUSES
from .db import SORT_KEYS as SORT_KEYS
from .db import Store as Store
from .db import software_version as software_version
from .db import utc_now as utc_now
from .errors import (
    ConflictError as ConflictError,
    DiskFullError as DiskFullError,
    ExportError as ExportError,
    ExportNotFound as ExportNotFound,
    FileChanged as FileChanged,
    FitNotFound as FitNotFound,
    FrameNotFound as FrameNotFound,
    InvalidArgument as InvalidArgument,
    InvalidProjectPath as InvalidProjectPath,
    JobNotFound as JobNotFound,
    LabelSetNotFound as LabelSetNotFound,
    NotFoundError as NotFoundError,
    PairNotFound as PairNotFound,
    ProjectBusy as ProjectBusy,
    ProjectExists as ProjectExists,
    ProjectNotFound as ProjectNotFound,
    SchemaTooNew as SchemaTooNew,
    StoreBusy as StoreBusy,
    StoreError as StoreError,
    StorePermissionError as StorePermissionError,
)
from .schema import DECISIONS as DECISIONS
from .schema import PAIR_STATUSES as PAIR_STATUSES
from .schema import SCHEMA_VERSION as SCHEMA_VERSION

__all__ = [
    "ConflictError", "DB_NAME", "DECISIONS", "DiskFullError", "ExportError", "ExportNotFound", "FITS_DIR",
    "FileChanged", "FitNotFound", "FrameNotFound", "GT_FLOW_KINDS", "InvalidArgument", "InvalidProjectPath",
    "JobNotFound", "LABELLED_STATUSES", "LabelSetNotFound", "NotFoundError", "PAIR_STATUSES", "PENDING_STATUSES",
    "PairNotFound", "ProjectBusy", "ProjectExists", "ProjectNotFound", "SCHEMA_VERSION", "SORT_KEYS",
    "SchemaTooNew", "Store", "StoreBusy", "StoreError", "StorePermissionError", "software_version", "utc_now",
]
