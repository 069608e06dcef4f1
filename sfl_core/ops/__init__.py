"""Geometry and nearest-neighbour ops used by the optimiser and the augmenter.

One op family per module, numpy in and out:

- :mod:`sfl_core.ops.boxes`: the box layout ``(K, 7) = [cx, cy, cz, l, w, h, yaw]`` (drawn there),
  corners, points in boxes, bird's-eye-view IoU and NMS, tightening.
- :mod:`sfl_core.ops.knn`: a KD-tree nearest-neighbour index.
- :mod:`sfl_core.ops.occlusion`: returns along (about) the same sensor ray, nearer: what hides a point.
- :mod:`sfl_core.ops.planar_icp`: point-to-plane ICP over a planar rigid motion.
- :mod:`sfl_core.ops.robust`: Tukey's biweight of residuals.
- :mod:`sfl_core.ops.so3`: SO(3) exp/log, SE(3) helpers.

Importing this package does not import torch. The torch ops are imported from their modules:
``from sfl_core.ops.membership import soft_membership_dense, soft_membership_sparse,
box_candidates``, ``from sfl_core.ops.knn import gathered_sq_distance, nearest_sq_distance`` and
``from sfl_core.ops.so3 import so3_exp_torch, hat_torch, yaw_rotation_torch``.
"""

from .boxes import bev_corners as bev_corners
from .boxes import bev_iou as bev_iou
from .boxes import bev_nms as bev_nms
from .boxes import box_corners as box_corners
from .boxes import box_point_pairs as box_point_pairs
from .boxes import boxes_to_corners as boxes_to_corners
from .boxes import boxes_to_local as boxes_to_local
from .boxes import points_in_boxes as points_in_boxes
from .boxes import points_in_boxes_mask as points_in_boxes_mask
from .boxes import grown_box as grown_box
from .boxes import points_to_box_frame as points_to_box_frame
from .boxes import tighten_boxes as tighten_boxes
from .boxes import yaw_to_matrix as yaw_to_matrix
from .knn import NNIndex as NNIndex
from .occlusion import RayIndex as RayIndex
from .knn import nearest as nearest
from .planar_icp import apply_planar_motion as apply_planar_motion
from .planar_icp import planar_icp as planar_icp
from .robust import tukey_weights as tukey_weights
from .so3 import hat as hat
from .so3 import is_rigid as is_rigid
from .so3 import make_transform as make_transform
from .so3 import rotation_about_point as rotation_about_point
from .so3 import se3_compose as se3_compose
from .so3 import se3_inverse as se3_inverse
from .so3 import settle_transform as settle_transform
from .so3 import so3_exp as so3_exp
from .so3 import so3_log as so3_log
from .so3 import vee as vee
from .so3 import yaw_rotation as yaw_rotation

__all__ = [
    "NNIndex",
    "RayIndex",
    "bev_corners",
    "bev_iou",
    "bev_nms",
    "box_corners",
    "box_point_pairs",
    "boxes_to_corners",
    "boxes_to_local",
    "hat",
    "is_rigid",
    "make_transform",
    "nearest",
    "apply_planar_motion",
    "planar_icp",
    "points_in_boxes",
    "points_in_boxes_mask",
    "grown_box",
    "points_to_box_frame",
    "rotation_about_point",
    "se3_compose",
    "se3_inverse",
    "settle_transform",
    "so3_exp",
    "so3_log",
    "tighten_boxes",
    "tukey_weights",
    "vee",
    "yaw_rotation",
    "yaw_to_matrix",
]
