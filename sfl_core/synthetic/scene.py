"""Synthetic street scenes seen by a simulated LiDAR, with exact scene flow, masks and boxes.

A scene is drawn from a seed (:func:`draw_scene`) and scanned twice, ``dt`` apart
(:func:`simulate_pair`). Its world frame is private to the scene: z up, the road runs along +x
centred on y = 0, and the ground is the plane ``z = gx x + gy y`` (a gentle grade, so ground removal
is not a plain height cut). The sensor stays level (yaw only, no pitch or roll) at ``mount_height``
above the ground beneath it, so in the sensor frame the ground is tilted by the grade.

Contents: buildings (boxes) along both road sides beyond the sidewalks, poles (vertical cylinders)
along the curbs, vehicles (cars, trucks) parked in parking strips or moving in the lanes, and
pedestrians walking on the sidewalks. Between the scans every mover and the ego vehicle follow a
constant speed and yaw rate (a circular arc), their height following the ground.

Boxes use the sfl layout ``(K,7) = [cx, cy, cz, l, w, h, yaw]`` (l along the heading, yaw 0 = +x,
counter-clockwise about +z). Poses are ``T_world_sensor`` (4,4) float64, column vectors.
Class ids are in :data:`CLASS_NAMES`; instance ids are the rows of the object arrays (0..K-1).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np

from ..frames import apply_transform
from ..metrics.classes import AV2_CATEGORIES, AV2_CATEGORY_IDS
from ..types import Scan, ScanPair
from .lidar import KIND_BOX, KIND_GROUND, LidarModel, LidarScan, Surfaces, scan

CLASS_BACKGROUND = AV2_CATEGORY_IDS["BACKGROUND"]
CLASS_CAR = AV2_CATEGORY_IDS["REGULAR_VEHICLE"]
CLASS_PEDESTRIAN = AV2_CATEGORY_IDS["PEDESTRIAN"]
CLASS_TRUCK = AV2_CATEGORY_IDS["BOX_TRUCK"]
CLASS_BICYCLIST = AV2_CATEGORY_IDS["BICYCLIST"]
#: Semantic class ids used in ``classes`` arrays: the Argoverse 2 challenge ids
#: (:data:`sfl_core.metrics.AV2_CATEGORIES`); -1 is everything that is not an object.
CLASS_NAMES: dict[int, str] = {
    c: AV2_CATEGORIES[c] for c in (CLASS_BACKGROUND, CLASS_CAR, CLASS_PEDESTRIAN, CLASS_TRUCK, CLASS_BICYCLIST)
}

_EGO_SIZE = (4.6, 1.9)
_PARKING_WIDTH = 2.4
_PLACEMENT_TRIES = 500
_INTENSITY_NOISE = 0.03


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and bool(np.isfinite(value))


@dataclass(frozen=True)
class SceneConfig:
    """How a synthetic scene is drawn and scanned. Intervals ``(lo, hi)`` are drawn uniformly.

    Object counts are inclusive integer intervals. Speeds are in m/s, yaw rates in rad/s (the
    magnitude is drawn uniformly in [0, max] with a random sign), lengths in metres.
    """

    name: str = "custom"
    """Preset name; used in pair names such as ``synthetic-benchmark-seed3``."""
    lidar: LidarModel = field(default_factory=LidarModel)
    """The sensor that scans the scene."""
    dt: float = 0.1
    """Time between the two scans (s)."""
    lanes: tuple[int, ...] = (2, 4)
    """Choices for the number of driving lanes (right-hand traffic: lanes with y < 0 go +x)."""
    lane_width: float = 3.5
    """Width of one lane (m)."""
    parking: bool = True
    """Whether a 2.4 m parking strip lines each road edge (parked vehicles go there, else in lanes)."""
    sidewalk_width: tuple[float, float] = (2.5, 4.0)
    """Sidewalk width (m), drawn per side."""
    road_extent: float = 90.0
    """Buildings and poles cover x in [-road_extent, road_extent] around the start (m)."""
    ground_slope: float = 0.03
    """Largest grade of the ground plane along the road (rise over run); the cross slope is half of it."""
    building_length: tuple[float, float] = (8.0, 30.0)
    """Building length along the road (m)."""
    building_gap: tuple[float, float] = (0.0, 6.0)
    """Gap between consecutive buildings (m)."""
    building_setback: tuple[float, float] = (0.0, 2.0)
    """Distance from the sidewalk's outer edge to a building's front (m)."""
    building_depth: tuple[float, float] = (6.0, 15.0)
    """Building depth away from the road (m)."""
    building_height: tuple[float, float] = (4.0, 18.0)
    """Building height above the ground (m)."""
    pole_spacing: tuple[float, float] = (12.0, 25.0)
    """Distance between consecutive poles along a curb (m)."""
    pole_radius: tuple[float, float] = (0.08, 0.2)
    """Pole radius (m)."""
    pole_height: tuple[float, float] = (4.0, 9.0)
    """Pole height above the ground (m)."""
    n_vehicles: tuple[int, int] = (4, 8)
    """Number of vehicles (parked plus moving)."""
    n_moving: tuple[int, int] = (2, 4)
    """How many of the vehicles move (at most the number of vehicles drawn)."""
    truck_fraction: float = 0.15
    """Probability that a vehicle is a truck or van (BOX_TRUCK) rather than a car (REGULAR_VEHICLE)."""
    vehicle_speed: tuple[float, float] = (3.0, 15.0)
    """Speed of a moving vehicle (m/s)."""
    vehicle_yaw_rate: float = 0.3
    """Largest yaw rate of a moving vehicle (rad/s)."""
    n_pedestrians: tuple[int, int] = (0, 3)
    """Number of pedestrians; every pedestrian walks."""
    pedestrian_speed: tuple[float, float] = (0.8, 1.8)
    """Walking speed (m/s)."""
    pedestrian_yaw_rate: float = 0.5
    """Largest yaw rate of a pedestrian (rad/s)."""
    n_crossing: tuple[int, int] = (0, 0)
    """Pedestrians crossing the road (walking across the lanes), besides those on the sidewalks."""
    n_cyclists: tuple[int, int] = (0, 0)
    """Cyclists riding along the outer lanes (class BICYCLIST)."""
    cyclist_speed: tuple[float, float] = (3.0, 6.0)
    """Riding speed (m/s)."""
    n_slow: tuple[int, int] = (0, 0)
    """Slow vehicles, creeping or pulling away in the lanes, besides the ``n_moving`` ones."""
    slow_speed: tuple[float, float] = (0.5, 3.0)
    """Speed of a slow vehicle (m/s)."""
    object_range: float = 30.0
    """Vehicles and pedestrians are centred within this distance of the sensor at scan 1 (m)."""
    ego_speed: tuple[float, float] = (5.0, 12.0)
    """Speed of the ego vehicle (m/s)."""
    ego_yaw_rate: float = 0.2
    """Largest yaw rate of the ego vehicle (rad/s)."""
    spin_period: float = 0.0
    """Seconds per lidar revolution; 0 scans each frame at one instant. Otherwise every return is
    taken at its azimuth's moment of the sweep and a moving object is seen where it was then (the
    sweep is otherwise ego-compensated, as Argoverse 2's are), and the pair carries each row's
    time after its scan's timestamp (``time1``, ``time2``)."""
    spin_phases: tuple[float, ...] = (0.0,)
    """The phase (share of a revolution) of each lidar, the beams split evenly among them in order:
    ``(0.0, 0.5)`` is two lidars half a turn apart, as Argoverse 2's two VLP-32C."""

    def __post_init__(self) -> None:
        if not isinstance(self.lidar, LidarModel):
            raise ValueError(f"SceneConfig.lidar must be a LidarModel, got {type(self.lidar).__name__}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("name", "lidar", "parking", "lanes", "spin_phases"):
                continue
            if isinstance(f.default, tuple):
                ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_real(v) and v >= 0 for v in value)
                if not ok or value[0] > value[1]:
                    raise ValueError(f"SceneConfig.{f.name} must be an interval (lo, hi) with 0 <= lo <= hi, got {value!r}")
                if f.name.startswith("n_") and not all(isinstance(v, (int, np.integer)) for v in value):
                    raise ValueError(f"SceneConfig.{f.name} must hold integers, got {value!r}")
                object.__setattr__(self, f.name, tuple(value))
            elif not (_is_real(value) and value >= 0):
                raise ValueError(f"SceneConfig.{f.name} must be a finite number >= 0, got {value!r}")
        lanes = self.lanes
        if (not isinstance(lanes, (tuple, list)) or not lanes
                or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1 for n in lanes)):
            raise ValueError(f"SceneConfig.lanes must be a non-empty tuple of positive integers, got {lanes!r}")
        object.__setattr__(self, "lanes", tuple(int(n) for n in lanes))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"SceneConfig.name must be a non-empty string, got {self.name!r}")
        if self.dt <= 0:
            raise ValueError(f"SceneConfig.dt must be > 0, got {self.dt}")
        if self.lane_width < 2.5:
            raise ValueError(f"SceneConfig.lane_width must be at least 2.5 m, got {self.lane_width}")
        if self.sidewalk_width[0] < 1.5:
            raise ValueError(f"SceneConfig.sidewalk_width must be at least 1.5 m, got {self.sidewalk_width}")
        if self.building_length[0] <= 0 or self.building_depth[0] <= 0 or self.building_height[0] <= 0:
            raise ValueError("SceneConfig building_length, building_depth and building_height must be > 0")
        if self.pole_spacing[0] <= 1.0 or self.pole_radius[0] <= 0 or self.pole_height[0] <= 0:
            raise ValueError("SceneConfig pole_spacing must be > 1 m and pole_radius, pole_height > 0")
        if self.ground_slope > 0.2:
            raise ValueError(f"SceneConfig.ground_slope must be at most 0.2 (a gentle grade), got {self.ground_slope}")
        if self.n_moving[0] > self.n_vehicles[0] or self.n_moving[1] > self.n_vehicles[1]:
            raise ValueError(f"SceneConfig.n_moving {self.n_moving} must not exceed n_vehicles {self.n_vehicles}")
        if self.truck_fraction > 1:
            raise ValueError(f"SceneConfig.truck_fraction must be in [0, 1], got {self.truck_fraction}")
        phases = self.spin_phases
        if (not isinstance(phases, (tuple, list)) or not phases
                or not all(_is_real(v) and 0 <= v < 1 for v in phases) or len(phases) > self.lidar.beams):
            raise ValueError(f"SceneConfig.spin_phases must be 1 to {self.lidar.beams} shares of a revolution in "
                             f"[0, 1), got {phases!r}")
        object.__setattr__(self, "spin_phases", tuple(float(v) for v in phases))
        if self.object_range < 8.0:
            raise ValueError(f"SceneConfig.object_range must be at least 8 m, got {self.object_range}")


_HDL64 = LidarModel(beams=64, elevation_max_deg=2.0, elevation_min_deg=-24.8, azimuth_resolution_deg=0.18,
                    min_range=1.0, max_range=80.0, range_noise_std=0.02, mount_height=1.73)

#: Named scene presets. ``tiny`` is for fast unit tests. ``benchmark`` is frozen: the labeller's
#: benchmark figures are measured on it, so its values must not change (add a new preset instead).
SCENE_PRESETS: dict[str, SceneConfig] = {
    "tiny": SceneConfig(
        name="tiny",
        lidar=LidarModel(beams=16, elevation_max_deg=2.0, elevation_min_deg=-24.8, azimuth_resolution_deg=0.8,
                         min_range=1.0, max_range=40.0, range_noise_std=0.02, mount_height=1.73),
        lanes=(2,), road_extent=45.0, building_length=(10.0, 25.0), pole_spacing=(15.0, 25.0),
        n_vehicles=(3, 3), n_moving=(2, 2), n_pedestrians=(1, 1), object_range=18.0,
        ego_speed=(6.0, 10.0),
    ),
    "default": SceneConfig(
        name="default",
        lidar=LidarModel(beams=32, elevation_max_deg=10.67, elevation_min_deg=-30.67, azimuth_resolution_deg=0.2,
                         min_range=1.0, max_range=70.0, range_noise_std=0.02, mount_height=1.8),
        road_extent=80.0, n_vehicles=(4, 8), n_moving=(2, 4), n_pedestrians=(0, 3),
    ),
    "benchmark": SceneConfig(
        name="benchmark", lidar=_HDL64, dt=0.1, lanes=(2, 4), road_extent=90.0, ground_slope=0.03,
        n_vehicles=(6, 9), n_moving=(3, 5), truck_fraction=0.15, vehicle_speed=(3.0, 15.0), vehicle_yaw_rate=0.3,
        n_pedestrians=(1, 3), object_range=30.0, ego_speed=(5.0, 12.0), ego_yaw_rate=0.2,
    ),
}
SCENE_PRESETS["urban"] = replace(
    SCENE_PRESETS["benchmark"], name="urban", n_pedestrians=(3, 5), n_crossing=(2, 3), n_cyclists=(1, 2),
    n_slow=(1, 2),
)
"""``urban``: the ``benchmark`` scene plus every kind of small or slow mover: 5-8 pedestrians
(3-5 on the sidewalks, 2-3 crossing the road), 1-2 cyclists along the outer lanes and 1-2 slow
vehicles (0.5-3 m/s) besides the fast ones."""


SCENE_PRESETS["urban-spin"] = replace(SCENE_PRESETS["urban"], name="urban-spin", spin_period=0.1, spin_phases=(0.0, 0.5))
"""``urban-spin``: the ``urban`` scene scanned by two lidars half a turn apart, 0.1 s per
revolution, each return taken at its moment of the sweep: a car at 10 m/s shows two copies half
a metre apart, as on Argoverse 2 (what the labeller's capture step undoes)."""


def resolve_config(config: SceneConfig | str) -> SceneConfig:
    """Return ``config`` itself or the preset it names; ``ValueError`` naming the presets otherwise."""
    if isinstance(config, SceneConfig):
        return config
    if isinstance(config, str) and config in SCENE_PRESETS:
        return SCENE_PRESETS[config]
    raise ValueError(f"unknown scene preset {config!r}; choose one of {', '.join(SCENE_PRESETS)} or pass a SceneConfig")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _stream(seed: int, stream: int) -> np.random.Generator:
    """Independent generator ``stream`` of ``seed``: 0 draws the scene, 1 and 2 the two scans."""
    return np.random.default_rng([seed, stream])


def _yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def _box_pose(box: np.ndarray) -> np.ndarray:
    return _yaw_pose(box[0], box[1], box[2], box[6])


def _arc(x: float, y: float, yaw: float, speed: float, yaw_rate: float, dt: float) -> tuple[float, float, float]:
    """Pose after ``dt`` at constant speed and yaw rate (exact circular arc)."""
    turn = yaw_rate * dt
    if abs(turn) < 1e-9:
        fwd, left = speed * dt, 0.0
    else:
        fwd, left = speed / yaw_rate * np.sin(turn), speed / yaw_rate * (1.0 - np.cos(turn))
    c, s = np.cos(yaw), np.sin(yaw)
    return x + c * fwd - s * left, y + s * fwd + c * left, yaw + turn


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _perp(v: np.ndarray) -> np.ndarray:
    """2D vectors (...,2) turned 90 degrees counter-clockwise."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _footprint_overlaps(rect: np.ndarray, others: np.ndarray, margin: float) -> bool:
    """Whether the rectangle ``[cx, cy, l, w, yaw]`` comes within ``margin`` of any of ``others (M,5)`` (separating axes)."""
    if others.shape[0] == 0:
        return False
    ha = np.array([np.cos(rect[4]), np.sin(rect[4])])
    ho = np.stack([np.cos(others[:, 4]), np.sin(others[:, 4])], axis=1)  # (M, 2)
    axes = np.stack([np.broadcast_to(ha, ho.shape), np.broadcast_to(_perp(ha), ho.shape), ho, _perp(ho)], axis=1)  # (M, 4, 2)
    r_a = rect[2] / 2 * np.abs(axes @ ha) + rect[3] / 2 * np.abs(axes @ _perp(ha))  # (M, 4)
    r_o = (others[:, None, 2] / 2 * np.abs(np.einsum("mkj,mj->mk", axes, ho))
           + others[:, None, 3] / 2 * np.abs(np.einsum("mkj,mj->mk", axes, _perp(ho))))
    gap = np.abs(np.einsum("mkj,mj->mk", axes, others[:, :2] - rect[:2]))
    separated = (gap > r_a + r_o + margin).any(axis=1)
    return bool((~separated).any())


def _corners_y(rect: np.ndarray) -> np.ndarray:
    c, s = np.cos(rect[4]), np.sin(rect[4])
    dx = np.array([1, 1, -1, -1]) * rect[2] / 2
    dy = np.array([1, -1, -1, 1]) * rect[3] / 2
    return rect[1] + s * dx + c * dy


@dataclass(frozen=True, eq=False)
class SceneLayout:
    """World-frame contents of one drawn scene at both scan times (see :func:`draw_scene`).

    ground: (4,) float64 ground plane ``[nx, ny, nz, d]`` in the world frame (unit normal, up).
    grade: (2,) float64 ``(gx, gy)``, the ground is ``z = gx x + gy y``.
    buildings: (S,7) float64 static boxes; building_reflectivity (S,) float64 in [0, 1].
    poles: (C,5) float64 vertical cylinders ``[cx, cy, z_bottom, z_top, radius]``.
    boxes1 / boxes2: (K,7) float64 vehicle and pedestrian boxes at scan 1 / scan 2 (world frame).
    classes: (K,) int32 class id per object (see CLASS_NAMES); moving: (K,) bool.
    speeds: (K,) float64 m/s; yaw_rates: (K,) float64 rad/s (0 for parked vehicles).
    reflectivity: (K,) float64 in [0, 1], the mean intensity of each object.
    pose1 / pose2: (4,4) float64 ``T_world_sensor`` at scan 1 / scan 2.
    ego_speed (m/s), ego_yaw_rate (rad/s), dt (s).
    lane_lines: (L,2) float64 painted lines ``[y, dashed]`` (world y; dashed 1.0 or solid 0.0).
    curb: (2,) float64 world y of the right (y < 0) and left curbs.
    boxes3 / pose3: the objects and the sensor one more ``dt`` on (scan 3, the scan after the
    pair; every object and the ego keep their speed and yaw rate), for :func:`simulate_next_scan`.
    """

    ground: np.ndarray
    grade: np.ndarray
    buildings: np.ndarray
    building_reflectivity: np.ndarray
    poles: np.ndarray
    boxes1: np.ndarray
    boxes2: np.ndarray
    classes: np.ndarray
    moving: np.ndarray
    speeds: np.ndarray
    yaw_rates: np.ndarray
    reflectivity: np.ndarray
    pose1: np.ndarray
    pose2: np.ndarray
    ego_speed: float
    ego_yaw_rate: float
    dt: float
    lane_lines: np.ndarray
    curb: np.ndarray
    boxes3: np.ndarray
    pose3: np.ndarray

    @property
    def n_objects(self) -> int:
        """Number of vehicles and pedestrians K."""
        return int(self.boxes1.shape[0])

    @staticmethod
    def _time(time) -> int:
        if isinstance(time, bool) or time not in (1, 2, 3):
            raise ValueError(f"time must be 1, 2 or 3, got {time!r}")
        return int(time)

    def pose(self, time: Literal[1, 2, 3]) -> np.ndarray:
        """``T_world_sensor`` (4,4) float64 at scan ``time`` (1, 2 or 3)."""
        return (self.pose1, self.pose2, self.pose3)[self._time(time) - 1]

    def object_boxes(self, time: Literal[1, 2, 3], *, frame: Literal["world", "sensor"] = "sensor") -> np.ndarray:
        """Object boxes (K,7) float64 at scan ``time``, in the world frame or that scan's sensor frame."""
        boxes = (self.boxes1, self.boxes2, self.boxes3)[self._time(time) - 1]
        if frame == "world":
            return boxes.copy()
        if frame != "sensor":
            raise ValueError(f"frame must be 'world' or 'sensor', got {frame!r}")
        return _boxes_to_sensor(boxes, self.pose(time))

    def surfaces(self, time: Literal[1, 2, 3]) -> Surfaces:
        """Every shape of the scene at scan ``time`` in that scan's sensor frame.

        Box rows 0..K-1 are the objects (row = instance id), the buildings follow.
        """
        pose = self.pose(time)
        R, p = pose[:3, :3], pose[:3, 3]
        normal = R.T @ self.ground[:3]
        plane = np.concatenate([normal, [self.ground[3] - self.ground[:3] @ p]])
        boxes = np.concatenate([self.object_boxes(time), _boxes_to_sensor(self.buildings, pose)], axis=0)
        cyl = self.poles.copy()
        cyl[:, :2] = (self.poles[:, :2] - p[:2]) @ R[:2, :2]
        cyl[:, 2:4] -= p[2]
        return Surfaces(plane=plane, boxes=boxes, cylinders=cyl)


def _boxes_to_sensor(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes (B,7) from the world frame into the sensor frame of a yaw-only ``pose`` (T_world_sensor)."""
    out = boxes.copy()
    R, p = pose[:3, :3], pose[:3, 3]
    out[:, :3] = (boxes[:, :3] - p) @ R
    out[:, 6] = _wrap(boxes[:, 6] - np.arctan2(R[1, 0], R[0, 0]))
    return out


def draw_scene(config: SceneConfig | str = "default", *, seed: int = 0) -> SceneLayout:
    """Draw the world-frame layout of the scene for ``seed`` (no ray casting; deterministic).

    :func:`simulate_pair` with the same config and seed scans exactly this layout.
    """
    cfg = resolve_config(config)
    seed = _check_seed(seed)
    rng = _stream(seed, 0)
    dt, lw = cfg.dt, cfg.lane_width

    def uni(interval: tuple[float, float], size: int | None = None):
        return rng.uniform(interval[0], interval[1], size)

    # Road cross-section and ground.
    n_lanes = int(rng.choice(cfg.lanes))
    half_road = n_lanes * lw / 2
    parking = _PARKING_WIDTH if cfg.parking else 0.0
    half_drive = half_road + parking
    sidewalk = uni(cfg.sidewalk_width, 2)  # right (y < 0), left (y > 0)
    gx = rng.uniform(-cfg.ground_slope, cfg.ground_slope)
    gy = rng.uniform(-cfg.ground_slope / 2, cfg.ground_slope / 2)
    ground = np.array([-gx, -gy, 1.0, 0.0]) / np.sqrt(1.0 + gx * gx + gy * gy)

    def ground_z(x, y):
        return gx * np.asarray(x, dtype=np.float64) + gy * np.asarray(y, dtype=np.float64)

    lane_centres = -half_road + (np.arange(n_lanes) + 0.5) * lw
    lane_heading = np.where(lane_centres <= 1e-9, 0.0, np.pi)
    lines = [[-half_road, 0.0], [half_road, 0.0]]
    for k in range(1, n_lanes):
        y = -half_road + k * lw
        same_way = lane_heading[k - 1] == lane_heading[k]
        lines.append([y, 1.0 if same_way else 0.0])

    # Ego motion.
    ego_y = float(rng.choice(lane_centres[lane_heading == 0.0])) + rng.uniform(-0.3, 0.3)
    ego_yaw = rng.uniform(-0.03, 0.03)
    ego_speed = uni(cfg.ego_speed)
    ego_yaw_rate = rng.uniform(-1, 1) * cfg.ego_yaw_rate
    h = cfg.lidar.mount_height
    pose1 = _yaw_pose(0.0, ego_y, ground_z(0.0, ego_y) + h, ego_yaw)
    x2, y2, yaw2 = _arc(0.0, ego_y, ego_yaw, ego_speed, ego_yaw_rate, dt)
    pose2 = _yaw_pose(x2, y2, ground_z(x2, y2) + h, yaw2)
    x3, y3, yaw3 = _arc(x2, y2, yaw2, ego_speed, ego_yaw_rate, dt)
    pose3 = _yaw_pose(x3, y3, ground_z(x3, y3) + h, yaw3)

    # Buildings and poles on both sides.
    curb = np.array([-half_drive, half_drive])
    buildings, building_refl, poles = [], [], []
    for side, sign in enumerate((-1.0, 1.0)):
        x = -cfg.road_extent - rng.uniform(0.0, 10.0)
        while x < cfg.road_extent:
            length, gap = uni(cfg.building_length), uni(cfg.building_gap)
            depth, height = uni(cfg.building_depth), uni(cfg.building_height)
            front = half_drive + sidewalk[side] + uni(cfg.building_setback)
            cx, cy = x + length / 2, sign * (front + depth / 2)
            corner_z = ground_z([x, x, x + length, x + length], [sign * front, sign * (front + depth)] * 2)
            bottom, top = corner_z.min() - 1.0, ground_z(cx, cy) + height
            buildings.append([cx, cy, (bottom + top) / 2, length, depth, top - bottom, 0.0])
            building_refl.append(rng.uniform(0.2, 0.5))
            x += length + gap
        x = -cfg.road_extent + rng.uniform(0.0, cfg.pole_spacing[0])
        while x < cfg.road_extent:
            y = sign * (half_drive + 0.5)
            z0 = ground_z(x, y)
            poles.append([x, y, z0 - 0.5, z0 + uni(cfg.pole_height), uni(cfg.pole_radius)])
            x += uni(cfg.pole_spacing)
    poles_arr = np.array(poles, dtype=np.float64).reshape(-1, 5)

    # Objects: footprints [cx, cy, l, w, yaw] already taken, at both scan times.
    taken = [np.array([0.0, ego_y, *_EGO_SIZE, ego_yaw]), np.array([x2, y2, *_EGO_SIZE, yaw2])]
    taken += [np.array([c[0], c[1], 2 * c[4], 2 * c[4], 0.0]) for c in poles_arr]
    objects: list[tuple] = []  # (class, l, w, h, x, y, yaw, speed, yaw_rate, reflectivity)

    def place(kind: str, k: int) -> None:
        for _ in range(_PLACEMENT_TRIES):
            if kind in ("pedestrian", "crossing"):
                cls, size = CLASS_PEDESTRIAN, (rng.uniform(0.4, 0.7), rng.uniform(0.5, 0.7), rng.uniform(1.5, 1.9))
            elif kind == "cyclist":
                cls, size = CLASS_BICYCLIST, (rng.uniform(1.6, 1.9), rng.uniform(0.5, 0.7), rng.uniform(1.6, 1.8))
            elif rng.random() < cfg.truck_fraction:
                cls, size = CLASS_TRUCK, (rng.uniform(5.5, 8.0), rng.uniform(2.0, 2.5), rng.uniform(2.2, 3.2))
            else:
                cls, size = CLASS_CAR, (rng.uniform(3.8, 5.0), rng.uniform(1.6, 2.0), rng.uniform(1.4, 1.9))
            x = rng.uniform(-cfg.object_range, cfg.object_range)
            if kind == "pedestrian":
                side = int(rng.integers(2))
                sign = (-1.0, 1.0)[side]
                y = sign * (half_drive + rng.uniform(0.8, sidewalk[side] - 0.5))
                yaw = rng.choice([0.0, np.pi]) + rng.uniform(-0.3, 0.3)
                speed, yaw_rate = uni(cfg.pedestrian_speed), rng.uniform(-1, 1) * cfg.pedestrian_yaw_rate
                lo, hi = half_drive + 0.2, half_drive + sidewalk[side] - 0.2
                refl, margin = rng.uniform(0.15, 0.4), 0.3
            elif kind == "crossing":
                y = rng.uniform(-half_drive, half_drive)
                yaw = rng.choice([np.pi / 2, -np.pi / 2]) + rng.uniform(-0.3, 0.3)
                speed, yaw_rate = uni(cfg.pedestrian_speed), rng.uniform(-1, 1) * cfg.pedestrian_yaw_rate
                lo, hi = 0.0, half_drive + min(sidewalk) - 0.2
                refl, margin = rng.uniform(0.15, 0.4), 0.3
            elif kind == "cyclist":
                lane = int(rng.choice([0, n_lanes - 1]))
                y = lane_centres[lane] + np.sign(lane_centres[lane]) * rng.uniform(0.5, 1.0)
                yaw = lane_heading[lane] + rng.uniform(-0.05, 0.05)
                speed, yaw_rate = uni(cfg.cyclist_speed), rng.uniform(-1, 1) * cfg.vehicle_yaw_rate
                lo, hi = 0.0, half_road - 0.05
                refl, margin = rng.uniform(0.2, 0.6), 0.4
            elif kind == "parked" and cfg.parking:
                sign = rng.choice([-1.0, 1.0])
                y = sign * (half_road + parking / 2) + rng.uniform(-0.15, 0.15)
                yaw = rng.choice([0.0, np.pi]) + rng.uniform(-0.05, 0.05)
                speed = yaw_rate = 0.0
                lo, hi = 0.0, half_drive - 0.05
                refl, margin = rng.uniform(0.2, 0.8), 0.4
            else:
                lane = int(rng.integers(n_lanes))
                y = lane_centres[lane] + rng.uniform(-0.3, 0.3)
                yaw = lane_heading[lane] + rng.uniform(-0.05, 0.05)
                if kind == "moving":
                    speed, yaw_rate = uni(cfg.vehicle_speed), rng.uniform(-1, 1) * cfg.vehicle_yaw_rate
                elif kind == "slow":
                    speed, yaw_rate = uni(cfg.slow_speed), rng.uniform(-1, 1) * cfg.vehicle_yaw_rate
                else:
                    speed = yaw_rate = 0.0
                lo, hi = 0.0, half_road - 0.05
                refl, margin = rng.uniform(0.2, 0.8), 0.6
            if np.hypot(x, y - ego_y) > cfg.object_range:
                continue
            xe, ye, yawe = _arc(x, y, yaw, speed, yaw_rate, dt)
            rects = [np.array([x, y, size[0], size[1], yaw]), np.array([xe, ye, size[0], size[1], yawe])]
            bounds_y = np.abs(np.concatenate([_corners_y(r) for r in rects]))
            if bounds_y.min() < lo or bounds_y.max() > hi:
                continue
            others = np.stack(taken)
            if any(_footprint_overlaps(r, others, margin) for r in rects):
                continue
            taken.extend(rects)
            objects.append((cls, *size, x, y, yaw, speed, yaw_rate, refl))
            return
        raise ValueError(
            f"scene {cfg.name!r} seed {seed}: could not place {kind} object {k} without overlaps in "
            f"{_PLACEMENT_TRIES} tries; lower the object counts or raise object_range"
        )

    n_vehicles = int(rng.integers(cfg.n_vehicles[0], cfg.n_vehicles[1] + 1))
    n_moving = int(rng.integers(cfg.n_moving[0], min(cfg.n_moving[1], n_vehicles) + 1))
    n_peds = int(rng.integers(cfg.n_pedestrians[0], cfg.n_pedestrians[1] + 1))
    for k in range(n_vehicles):
        place("moving" if k < n_moving else "parked", k)
    for k in range(n_peds):
        place("pedestrian", n_vehicles + k)
    # Drawn after every object above, and only when asked for, so presets without them draw
    # exactly the scenes they always drew.
    k = n_vehicles + n_peds
    for kind, counts in (("crossing", cfg.n_crossing), ("cyclist", cfg.n_cyclists), ("slow", cfg.n_slow)):
        if counts[1] > 0:
            for _ in range(int(rng.integers(counts[0], counts[1] + 1))):
                place(kind, k)
                k += 1

    obj = np.array(objects, dtype=np.float64).reshape(-1, 10)
    cls, l, w, hh, x, y, yaw, speed, yaw_rate, refl = obj.T
    ends = np.array([_arc(*args, dt) for args in zip(x, y, yaw, speed, yaw_rate)]).reshape(-1, 3)
    boxes1 = np.stack([x, y, ground_z(x, y) + hh / 2, l, w, hh, _wrap(yaw)], axis=1)
    x_e, y_e, yaw_e = ends.T
    boxes2 = np.stack([x_e, y_e, ground_z(x_e, y_e) + hh / 2, l, w, hh, _wrap(yaw_e)], axis=1)
    x_n, y_n, yaw_n = np.array([_arc(*args, dt) for args in zip(x_e, y_e, yaw_e, speed, yaw_rate)]).reshape(-1, 3).T
    boxes3 = np.stack([x_n, y_n, ground_z(x_n, y_n) + hh / 2, l, w, hh, _wrap(yaw_n)], axis=1)
    return SceneLayout(
        ground=ground, grade=np.array([gx, gy]),
        buildings=np.array(buildings, dtype=np.float64).reshape(-1, 7),
        building_reflectivity=np.array(building_refl, dtype=np.float64),
        poles=poles_arr, boxes1=boxes1, boxes2=boxes2,
        classes=cls.astype(np.int32), moving=speed > 0, speeds=speed, yaw_rates=yaw_rate, reflectivity=refl,
        pose1=pose1, pose2=pose2, ego_speed=float(ego_speed), ego_yaw_rate=float(ego_yaw_rate), dt=float(dt),
        lane_lines=np.array(lines, dtype=np.float64), curb=curb, boxes3=boxes3, pose3=pose3,
    )


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """A simulated scan pair with exact ground truth (see :func:`simulate_pair`).

    pair: the canonical :class:`~sfl_core.types.ScanPair` (lidar frame, flow_kind "gt"): pc1 (N,3)
        float32 in sensor frame 1, pc2 (M,3) float32 in sensor frame 2, flow (N,3) float32 with
        ego motion included, ground1/ground2, dynamic, classes, instances, ego_T, intensities,
        timestamps (0, dt).
    boxes1 / boxes2: (K,7) float64 every object's box in sensor frame 1 / sensor frame 2.
    box_T: (K,4,4) float64 maps object k's points from sensor frame 1 to sensor frame 2
        (static objects: equal to ego_T).
    moving: (K,) bool, objects that move in the world; instance_ids: (K,) int32 (= 0..K-1, the
        values of ``pair.instances``); object_classes: (K,) int32 class per object.
    pose1 / pose2: (4,4) float64 ``T_world_sensor`` of the two scans.
    ring1, column1 / ring2, column2: (N,) / (M,) int32 beam and azimuth column of every point.
    classes2 / instances2: (M,) int32 class and instance of every pc2 point (-1 = background).
    config, seed: what produced the pair; layout: the world-frame scene it scanned.
    """

    pair: ScanPair
    boxes1: np.ndarray
    boxes2: np.ndarray
    box_T: np.ndarray
    moving: np.ndarray
    instance_ids: np.ndarray
    object_classes: np.ndarray
    pose1: np.ndarray
    pose2: np.ndarray
    ring1: np.ndarray
    column1: np.ndarray
    ring2: np.ndarray
    column2: np.ndarray
    classes2: np.ndarray
    instances2: np.ndarray
    config: SceneConfig
    seed: int
    layout: SceneLayout

    @property
    def ego_T(self) -> np.ndarray:
        """(4,4) float64 sensor-1 to sensor-2 transform (``pair.ego_T``)."""
        return self.pair.ego_T

    def next_scan(self) -> Scan:
        """The scan after the pair (scan 3, ``config.dt`` after scan 2), every object and the ego
        moving on at their constant speed and yaw rate; deterministic for the seed.

        Returns a :class:`~sfl_core.types.Scan`, sensor frame 3 (lidar frame, z up), timestamp
        ``2 dt``, capture times when the config's lidars spin. The third scan of a sequence, as
        ``estimate(..., next_scan=)`` takes it; its pose is ``layout.pose3``.
        """
        cfg, layout = self.config, self.layout
        rng = _stream(self.seed, 3)
        hits = scan(cfg.lidar, layout.surfaces(3), rng)
        intensity = _intensity(layout, hits, 3, rng)
        points, time = hits.points, None
        if cfg.spin_period > 0:
            inst, _ = _labels(hits, layout)
            points, time = _smear(hits, inst, layout, cfg, layout.pose3)
        points = np.asarray(points, dtype=np.float32)
        return Scan(points=points, valid=np.isfinite(points).all(axis=1), intensity=intensity,
                    path="", frame="lidar", timestamp=2.0 * float(cfg.dt), time=time,
                    notes=(f"synthetic {cfg.name} scene, seed {self.seed}: scan 3",))

    def surface_distance(self, points, *, time: Literal[1, 2, 3] = 2) -> np.ndarray:
        """Exact distance ``(P,) float64`` from ``points (P,3)`` (sensor frame of scan ``time``) to the nearest scene surface.

        Surfaces at that time: the ground plane, the buildings, the poles and every object at its
        scan-``time`` pose.
        """
        return self.layout.surfaces(time).distance(points)


def _intensity(layout: SceneLayout, hits: LidarScan, time: Literal[1, 2, 3], rng: np.random.Generator) -> np.ndarray:
    """Plausible intensities (N,) float32 in [0, 1]: a constant per material or object plus noise.

    Ground: asphalt 0.08, painted lines 0.7 (dashed lines in 3 m of every 9 m), sidewalks 0.25.
    """
    K = layout.n_objects
    n_build = layout.buildings.shape[0]
    base = np.full(hits.kind.shape[0], 0.45)  # poles
    box = hits.kind == KIND_BOX
    box_refl = np.concatenate([layout.reflectivity, layout.building_reflectivity]) if K + n_build else np.zeros(0)
    base[box] = box_refl[hits.index[box]]
    ground = hits.kind == KIND_GROUND
    if ground.any():
        world = apply_transform(layout.pose(time), hits.clean[ground])
        gy, gx = world[:, 1], world[:, 0]
        value = np.full(gy.shape, 0.08)
        for y_line, dashed in layout.lane_lines:
            painted = np.abs(gy - y_line) < 0.075
            if dashed:
                painted &= np.mod(gx, 9.0) < 3.0
            value[painted] = 0.7
        value[(gy < layout.curb[0]) | (gy > layout.curb[1])] = 0.25
        base[ground] = value
    noise = rng.standard_normal(base.shape) * _INTENSITY_NOISE
    return np.clip(base + noise, 0.0, 1.0).astype(np.float32)


def _labels(hits: LidarScan, layout: SceneLayout) -> tuple[np.ndarray, np.ndarray]:
    """Instance (N,) int32 (-1 = background) and class (N,) int32 of every return."""
    on_object = (hits.kind == KIND_BOX) & (hits.index < layout.n_objects)
    instances = np.where(on_object, hits.index, -1).astype(np.int32)
    classes = np.where(on_object, layout.classes[np.maximum(instances, 0)] if layout.n_objects else -1, -1)
    return instances, classes.astype(np.int32)


def _smear(hits: LidarScan, instances: np.ndarray, layout: SceneLayout, cfg: SceneConfig,
           pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(points (N,3) float32, time (N,) float32)``: each return's capture time in its sweep (its
    azimuth's moment, its lidar's phase; the rings split evenly among the lidars) and the point
    where its object was then, moving at its constant velocity from the scan's instant. pose:
    the sensor's world pose at that instant."""
    az = np.arctan2(hits.clean[:, 1], hits.clean[:, 0])
    lidar = np.minimum(hits.ring * len(cfg.spin_phases) // cfg.lidar.beams, len(cfg.spin_phases) - 1)
    share = np.mod((az + np.pi) / (2 * np.pi) + np.asarray(cfg.spin_phases)[lidar], 1.0)
    time = share * cfg.spin_period
    points = hits.points.astype(np.float64)
    for k in np.flatnonzero(layout.moving):
        rows = instances == k
        if not rows.any():
            continue
        motion = _box_pose(layout.boxes2[k]) @ np.linalg.inv(_box_pose(layout.boxes1[k]))  # world, over dt
        world = apply_transform(pose, points[rows])
        world += (apply_transform(motion, world) - world) * (time[rows] / cfg.dt)[:, None]
        points[rows] = apply_transform(np.linalg.inv(pose), world)
    return points.astype(np.float32), time.astype(np.float32)


def simulate_pair(config: SceneConfig | str = "default", *, seed: int = 0) -> SyntheticPair:
    """Draw the scene for ``seed`` and scan it twice, ``config.dt`` apart; deterministic for a seed.

    Flow: for a scan-1 point p on object k, ``flow = box_T[k] @ p - p``; for every other point,
    ``flow = ego_T @ p - p``. The transform is applied to the observed (noisy) point, so
    ``pc1 + flow`` is that point moved rigidly with its surface: it lies within the range noise of
    the scan-2 surfaces, exactly as pc1 lies within the noise of the scan-1 surfaces. (Attaching
    the flow to the noise-free hit instead would differ by ``(R - I) noise``, under 1 mm here.)

    ``dynamic`` marks the points on objects that move in the world (moving vehicles and walking
    pedestrians); ``ground1`` / ``ground2`` mark exactly the returns from the ground plane.
    """
    cfg = resolve_config(config)
    seed = _check_seed(seed)
    layout = draw_scene(cfg, seed=seed)
    K = layout.n_objects

    hits, intensity = [], []
    for time in (1, 2):
        rng = _stream(seed, time)
        h = scan(cfg.lidar, layout.surfaces(time), rng)
        hits.append(h)
        intensity.append(_intensity(layout, h, time, rng))
    h1, h2 = hits
    inst1, cls1 = _labels(h1, layout)
    inst2, cls2 = _labels(h2, layout)

    ego_T = np.linalg.inv(layout.pose2) @ layout.pose1
    box_T = np.stack([
        np.linalg.inv(layout.pose2) @ _box_pose(b2) @ np.linalg.inv(_box_pose(b1)) @ layout.pose1
        for b1, b2 in zip(layout.boxes1, layout.boxes2)
    ]) if K else np.zeros((0, 4, 4))

    pc1, pc2, time1, time2 = h1.points, h2.points, None, None
    if cfg.spin_period > 0:
        pc1, time1 = _smear(h1, inst1, layout, cfg, layout.pose1)
        pc2, time2 = _smear(h2, inst2, layout, cfg, layout.pose2)
    moved = apply_transform(ego_T, pc1.astype(np.float64))
    for k in range(K):
        rows = inst1 == k
        if rows.any():
            moved[rows] = apply_transform(box_T[k], pc1[rows].astype(np.float64))
    flow = (moved - pc1).astype(np.float32)
    dynamic = (inst1 >= 0) & (layout.moving[np.maximum(inst1, 0)] if K else False)

    name = f"synthetic-{cfg.name}-seed{seed}"
    how = ("instantaneous scans" if cfg.spin_period == 0 else
           f"spinning lidars, {cfg.spin_period} s per revolution at phases {', '.join(map(str, cfg.spin_phases))}")
    pair = ScanPair(
        pc1=pc1, pc2=pc2, flow=flow, flow_kind="gt", frame="lidar", name=name, time1=time1, time2=time2,
        ground1=h1.kind == KIND_GROUND, ground2=h2.kind == KIND_GROUND,
        dynamic=np.asarray(dynamic, dtype=bool), classes=cls1, instances=inst1, ego_T=ego_T,
        intensity1=intensity[0], intensity2=intensity[1], timestamps=(0.0, float(cfg.dt)),
        notes=(f"synthetic {cfg.name} scene, seed {seed}: {K} objects, {int(layout.moving.sum())} moving; "
               f"{how}, range noise {cfg.lidar.range_noise_std} m",),
    )
    return SyntheticPair(
        pair=pair,
        boxes1=layout.object_boxes(1), boxes2=layout.object_boxes(2), box_T=box_T,
        moving=layout.moving.copy(), instance_ids=np.arange(K, dtype=np.int32), object_classes=layout.classes.copy(),
        pose1=layout.pose1.copy(), pose2=layout.pose2.copy(),
        ring1=h1.ring, column1=h1.column, ring2=h2.ring, column2=h2.column,
        classes2=cls2, instances2=inst2, config=cfg, seed=seed, layout=layout,
    )
