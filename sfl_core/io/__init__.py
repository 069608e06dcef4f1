"""Readers for scans, frame sequences and scan pairs (numpy only; open3d/pyarrow imported lazily).

- :func:`load_scan`: one scan file (KITTI .bin, nuScenes .pcd.bin, Argoverse 2 .feather, .npy/.npz,
  .pcd/.ply, .xyz/.txt) -> :class:`~sfl_core.types.Scan`, every row kept in file order.
- :func:`load_sequence`: a folder of frames -> lazily loaded :class:`FrameSequence`;
  :func:`consecutive_pairs` pairs only truly consecutive frames (gaps detected).
- :func:`load_pair` / :func:`save_pair`: pairs in the canonical schema and its adapters.
"""

from .pairs import (
    PAIR_FORMATS as PAIR_FORMATS,
    detect_pair_format as detect_pair_format,
    load_pair as load_pair,
    load_pair_from_scans as load_pair_from_scans,
    load_peer_flow as load_peer_flow,
    save_pair as save_pair,
)
from .poses import (
    kitti_velo_poses as kitti_velo_poses,
    read_av2_poses as read_av2_poses,
    read_kitti_calib as read_kitti_calib,
    read_kitti_poses as read_kitti_poses,
    relative_transform as relative_transform,
)
from .presets import preset_for as preset_for
from .scan import (
    SCAN_EXTENSIONS as SCAN_EXTENSIONS,
    SCAN_FORMATS as SCAN_FORMATS,
    detect_scan_format as detect_scan_format,
    is_scan_file as is_scan_file,
    load_scan as load_scan,
)
from .sequence import (
    FrameRef as FrameRef,
    FrameSequence as FrameSequence,
    PairRef as PairRef,
    consecutive_pairs as consecutive_pairs,
    detect_sequence_format as detect_sequence_format,
    load_frame_pair as load_frame_pair,
    load_sequence as load_sequence,
)

__all__ = [
    "PAIR_FORMATS", "SCAN_EXTENSIONS", "SCAN_FORMATS", "FrameRef", "FrameSequence", "PairRef",
    "consecutive_pairs", "detect_pair_format", "detect_scan_format", "detect_sequence_format",
    "is_scan_file", "kitti_velo_poses", "load_frame_pair", "load_pair", "load_pair_from_scans",
    "load_peer_flow", "load_scan", "load_sequence", "preset_for", "read_av2_poses", "read_kitti_calib",
    "read_kitti_poses", "relative_transform", "save_pair",
]
