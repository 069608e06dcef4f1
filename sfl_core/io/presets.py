"""One rule for the labeller preset that fits a data source: by the frame its points are in.

The labeller presets (``sfl_core.labeller.LABELLER_PRESETS``) differ in where they expect the
sensor and the ground: ``kitti`` assumes the sensor's own frame (sensor at the origin, ground about
1.7 m below), ``argoverse2`` the Argoverse 2 vehicle frame (ground at z = 0, the lidars 1.35 m
ahead of and 1.58 m above the origin), ``nuscenes`` the nuScenes LIDAR_TOP frame. The rule:

- Argoverse 2 data in the vehicle frame (``.feather`` sweeps, AV2 logs, the AV2 pair npz files
  and the ZeroFlow / ICP-Flow export) -> ``argoverse2``;
- nuScenes ``.pcd.bin`` sweeps -> ``nuscenes``;
- everything else is in a sensor frame -> ``kitti``: KITTI ``.bin``, ``.pcd``, ``.ply``, ``.npy``,
  ``.npz``, text, parquet scans, multi-frame npz recordings, sfl's own pair files, the KITTI
  ego-flow npz, the DDF-loss triple (converted from the camera frame) and the 3DSFLabelling
  example folders (all three of which are cropped sensor-frame clouds, the AV2 one included).

:func:`preset_for` is what ``sfl import``, ``sfl estimate``, ``sfl demo`` and the web jobs use.
"""

from __future__ import annotations

_BY_FORMAT: dict[str, str] = {
    # scan formats
    "argoverse2": "argoverse2", "nuscenes": "nuscenes",
    # pair formats that fix the AV2 vehicle frame
    "av2-log": "argoverse2", "av2-pair-npz": "argoverse2", "icpflow-npz": "argoverse2",
}


def preset_for(format: str | None) -> str:
    """The labeller preset for data read as ``format`` (a scan, sequence or pair format name).

    Sequence formats name their scans' frame (``kitti``, ``argoverse2``, ``nuscenes``); a
    ``folder`` sequence must be resolved to its scan format by the caller. Unknown or None -> ``kitti``.
    """
    return _BY_FORMAT.get(format or "", "kitti")
