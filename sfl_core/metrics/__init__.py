"""Scene flow metrics and the scoring protocol.

- :mod:`.epe`: EPE3D, Acc3DS / Acc3DR, Outliers, dynamic / static splits, the scoring mask.
- :mod:`.bucketed`: the Argoverse 2 challenge metric (bucketed normalised EPE per meta-class,
  mean dynamic error) and the three-way EPE, as the official evaluator computes them.
- :mod:`.classes`: the Argoverse 2 categories and meta-classes.
"""

from .bucketed import SPEED_EDGES as SPEED_EDGES
from .bucketed import BucketTable as BucketTable
from .bucketed import bucketed_epe as bucketed_epe
from .bucketed import challenge_metrics as challenge_metrics
from .bucketed import mean_dynamic as mean_dynamic
from .bucketed import summarise as summarise
from .bucketed import threeway_scores as threeway_scores
from .bucketed import threeway_table as threeway_table
from .classes import AV2_CATEGORIES as AV2_CATEGORIES
from .classes import AV2_CATEGORY_IDS as AV2_CATEGORY_IDS
from .classes import FOREGROUND_META as FOREGROUND_META
from .classes import META_CLASSES as META_CLASSES
from .classes import meta_class_index as meta_class_index
from .epe import evaluation_mask as evaluation_mask
from .epe import format_metrics_table as format_metrics_table
from .epe import scene_flow_metrics as scene_flow_metrics

__all__ = [
    "AV2_CATEGORIES", "AV2_CATEGORY_IDS", "BucketTable", "FOREGROUND_META", "META_CLASSES", "SPEED_EDGES",
    "bucketed_epe", "challenge_metrics", "evaluation_mask", "format_metrics_table", "mean_dynamic",
    "meta_class_index", "scene_flow_metrics", "summarise", "threeway_scores", "threeway_table",
]
