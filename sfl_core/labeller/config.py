"""The auto-labeller's configuration: one frozen record per step, and named presets.

Every step's settings live here, beside :class:`LabellerConfig` that gathers them, so listing the
presets or reading a stored fit's config needs neither torch nor open3d. The steps that use them:

- :class:`EgoInitConfig`: :func:`sfl_core.labeller.ego.estimate_ego`;
- :class:`AnchorConfig`: :mod:`sfl_core.labeller.anchors`;
- :class:`OptimizeConfig`: :func:`sfl_core.labeller.optimize.optimize_motion`;
- :class:`KeepConfig`: :func:`sfl_core.labeller.keep.keep_boxes` and the vertical rise of
  :mod:`sfl_core.labeller.flow`;
- :class:`PolishConfig`: :func:`sfl_core.labeller.ego.polish_ego`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal

from ..preprocess.pipeline import PREPROCESS_PRESETS, PreprocessConfig

ALPHA_RULES = ("fixed", "anneal", "paper", "official")
"""How the optimiser's membership slope changes (see :mod:`sfl_core.labeller.optimize`)."""

MOTION_SOLVERS = ("gauss-newton", "adam")
"""How the optimiser updates the per-box motions (see :attr:`OptimizeConfig.motion_solver`)."""

VERTICAL_MODES = ("ground", "surfaces", "none")
"""How kept boxes get their rise relative to the ego motion (see :attr:`KeepConfig.vertical`)."""

EgoMode = Literal["estimate", "poses", "poses-init"]
EGO_MODES: tuple[str, ...] = ("estimate", "poses", "poses-init")
"""Where the fit's ego motion comes from (see :attr:`LabellerConfig.ego_mode`)."""


@dataclass(frozen=True)
class EgoInitConfig:
    """How the initial ego motion is found."""

    score_truncation: float = 0.3
    """tau (m): nearest-neighbour distances are capped at this in the candidate score."""
    score_points: int = 1024
    """Source points (deterministic subsample) used to score coarse candidates."""
    search_forward: tuple[float, float, float] = (-2.0, 2.0, 0.5)
    """Coarse search over forward translation (m): start, stop, step (0.1 s at up to 20 m/s)."""
    search_lateral: tuple[float, float, float] = (-0.5, 0.5, 0.5)
    """Coarse search over sideways translation (m): start, stop, step."""
    search_yaw_deg: tuple[float, float, float] = (-3.0, 3.0, 1.5)
    """Coarse search over yaw (degrees): start, stop, step."""
    icp_distances: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1)
    """Correspondence distances (m) of the ICP stages, coarse to fine."""
    fine_from_coarse: bool = True
    """When ICP from the best coarse candidate ends more than half a grid step away from it, also
    refine the candidate without the widest ICP stage: when many points move together (a fifth
    of the scene, measured on a synthetic pair), the widest stage lets them pull a good coarse
    start (0.08 m off) to a wrong motion (0.4 m off); the score picks the better."""
    icp_iterations: int = 30
    """Iterations per ICP stage."""
    normals_knn: int = 30
    """Neighbours for the target normals used by point-to-plane ICP."""


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor layout and the residual seeding."""

    layout: str = "grid"
    """"grid" (staggered grid, filtered to non-empty anchors) or "none" (seeds only)."""
    x_range: tuple[float, float] = (-34.0, 34.0)
    """Grid extent along x (m): start (inclusive), stop (exclusive)."""
    y_range: tuple[float, float] = (-34.0, 34.0)
    """Grid extent along y (m)."""
    x_step: float = 4.0
    """Spacing of grid rows along x (m)."""
    y_step: float = 6.0
    """Spacing of anchors within a row along y (m)."""
    stagger: float = 3.0
    """Shift along y (m) of every other row."""
    size: tuple[float, float, float] = (4.875, 2.0, 1.875)
    """(l, w, h) of every grid anchor (m)."""
    yaw: float = 0.0
    """Heading of every grid anchor (rad); 0 puts the long side along +x, the usual road direction."""
    height_above_ground: float = 0.95
    """Anchor centre height above the ground under the sensor (m)."""
    min_points: int = 10
    """A grid anchor is kept only if it holds at least this many source points."""
    seed_residual: float = 0.15
    """Source points whose ego-warped NN distance exceeds this (m) may belong to movers."""
    seed_cluster_eps: float = 0.8
    """DBSCAN neighbourhood (m) for clustering residual points."""
    seed_min_points: int = 8
    """Minimum residual points for a cluster to become a seed."""
    seed_search: float = 2.0
    """Translation search half-width (m) for a seed's initial motion (20 m/s at 10 Hz)."""
    seed_min_gain: float = 0.03
    """A seed is kept only if its best motion lowers the truncated NN cost by this much (m)."""
    seed_overlap: float = 0.0
    """Grid anchors covering more than this share of a seed's footprint (or the seed more than
    this share of theirs) are dropped in favour of the seed. 0 = any overlap: a grid anchor over
    part of a seeded vehicle takes some of its points and competes with the seed for the rest
    (measured on the synthetic scenes: 0.3 -> 0 finds 31 instead of 30 of 38 movers and halves
    the mean EPE, as the cars alongside the ego stop losing to a half-covering anchor)."""
    max_seeds: int = 40
    """At most this many seeds (the largest clusters first)."""
    segment_eps: float = 0.6
    """Points closer than this (m) belong to one connected piece (object) of the cloud."""
    seed_object_radius: float = 4.0
    """A seed takes the points of its pieces within this distance (m) of its residual cluster."""


@dataclass(frozen=True)
class OptimizeConfig:
    """Optimiser settings and loss weights."""

    iterations: int = 150
    """Maximum Adam iterations (measured: 150 is as accurate as 300 on the tuning pairs and
    synthetic scenes; 100-120 lose on the AV2 pair's movers)."""
    lr: float = 0.015
    """Base learning rate (box centre, size, heading, motion translation)."""
    lr_ego: float = 0.002
    """Learning rate of the ego rotation vector (rad) and translation (m), relative to lr = 1 units."""
    lr_logit: float = 0.1
    """Learning rate of the motion-probability logits."""
    lr_decay_power: float = 0.9
    """Polynomial decay of every learning rate to zero over ``iterations``."""
    nn_every: int = 5
    """Refresh nearest-neighbour correspondences every this many iterations."""
    candidates_every: int = 50
    """Refresh each box's candidate points every this many iterations."""
    candidate_margin: float = 1.0
    """Candidates are points within the box grown by this (m): covers the sigmoid tail and motion."""
    max_candidates: int = 256
    """At most this many candidate points per box (a deterministic random subset)."""
    truncation: float = 0.5
    """tau (m): distances are capped at this in the data terms."""
    normal_weight: float = 0.2
    """w_n: weight of the normal difference in the [xyz, normal] distance."""
    point_to_point: float = 0.01
    """Weight of the point-to-point part of the distance; the rest is point-to-plane along the
    target normal. Point-to-plane does not reward sliding along flat surfaces (walls, car sides),
    whose in-plane motion the scans cannot observe; 1.0 and a large value approach RSF's
    point-to-point distance."""
    tangential_slack: float = 0.2
    """Tangential offset (m) to the matched neighbour that costs nothing: about the spacing of
    scan lines on a surface. Beyond it the offset counts in full, so a point cannot be explained
    by a far-away neighbour's tangent plane."""
    eps_motion: float = 0.03
    """epsilon (m): cost per point of declaring it moving (lidar 0.03, nuScenes 0.04)."""
    hidden_cost: float | None = 0.25
    """A box's point that its motion hides from the target's sensor (turned away from it, seen
    edge-on, or moved out of its vertical field of view) costs the smaller of this (m) and what
    the ego motion charges it, and does not pull the box's motion; None switches this off. A
    car passing beside the ego shows its rear face in the source and not in the target: the
    motion explains that absence, the ego motion does not (it pays the full distance there), but
    a point the ego motion explains well gains nothing by being hidden."""
    hidden_cos: float = 0.05
    """A moved point is turned away when its normal's cosine with the direction to the sensor is
    below this (a face seen edge-on returns nothing either) ..."""
    hidden_drop: float = 0.0
    """... and the motion lowered that cosine by more than this: a surface seen at a grazing
    angle in the source (noisy normals, cosines near 0) is not hidden by a motion that keeps it
    there. Measured: without this test the AV2 pair loses its mover; 0.1 loses it too."""
    w_heading: float = 1.0
    """Heading term: a moving box's heading follows its x-y motion."""
    w_yaw: float = 0.01
    """Yaw term: penalty on squared per-box rotation angles (rad^2)."""
    w_mass: float = 0.002
    """Mass term: reward per point held by a moving box."""
    w_dims: float = 0.05
    """Dimension prior: L2 on log-size offsets from the anchor size."""
    w_reverse: float = 0.0
    """Reverse (target-to-warped) NN term; 0 switches it off."""
    reverse_points: int = 4096
    """Target points (deterministic subsample) in the reverse term."""
    alpha: float = 8.0
    """Membership sigmoid slope (1/m): the final or fixed value."""
    alpha_start: float = 2.0
    """Starting slope for the ``anneal`` rule."""
    motion_solver: str = "gauss-newton"
    """How per-box motions are updated: "gauss-newton" (a damped Gauss-Newton step on each box's
    yaw and shift at every correspondence refresh, ICP-like, while Adam updates everything else)
    or "adam" (plain gradient steps, as RSF)."""
    gn_damping: float = 0.1
    """Levenberg-Marquardt damping of the Gauss-Newton motion steps (relative to the diagonal)."""
    gn_truncation: float = 0.3
    """Point-to-plane residual (m) beyond which a pair is not a correspondence in the step."""
    alpha_rule: str = "fixed"
    """fixed | anneal | paper | official (see :mod:`sfl_core.labeller.optimize`)."""
    initial_logit: float = -2.0
    """Initial motion logit of grid anchors (P = 0.12)."""
    seed_logit: float = 1.0
    """Initial motion logit of residual seeds (P = 0.73)."""
    early_stop_window: int = 40
    """Stop when the loss improved by less than ``early_stop_tol`` (relative) over this window."""
    early_stop_tol: float = 2e-4
    """Relative improvement below which the optimisation stops."""

    def __post_init__(self) -> None:
        if self.motion_solver not in MOTION_SOLVERS:
            raise ValueError(f"motion_solver must be 'gauss-newton' or 'adam', got {self.motion_solver!r}")
        if self.alpha_rule not in ALPHA_RULES:
            raise ValueError(f"alpha_rule must be one of {ALPHA_RULES}, got {self.alpha_rule!r}")
        if self.iterations < 0 or self.nn_every < 1 or self.candidates_every < 1:
            raise ValueError("iterations must be >= 0 and the refresh intervals >= 1")


@dataclass(frozen=True)
class KeepConfig:
    """Which optimised boxes move their points."""

    keep_threshold: float = 0.85
    """Minimum motion probability P_M of a kept box."""
    min_points: int = 50
    """Minimum number of (full-resolution, non-ground) source points in a kept box (nuScenes: 20)."""
    nms_iou: float = 0.15
    """Bird's-eye-view IoU above which the less probable of two kept boxes is dropped."""
    assign_margin: float = 0.1
    """Kept boxes are grown by this (m) when assigning points, after tightening."""
    ground_reach: float = 0.3
    """Ground-labelled rows up to this far (m) below a kept box's bottom move with the box."""
    tighten_margin: float = 0.3
    """Candidate boxes are tightened over the points within this distance (m) of them."""
    structure_extent: float = 15.0
    """Connected pieces of the cloud larger than this (m, bird's-eye-view diagonal) are structure."""
    max_structure_share: float = 0.5
    """A box whose points are more than this share structure is not kept."""
    complete_share: float = 0.3
    """A connected piece of the cloud joins a kept box when this share of it lies in the box."""
    vertical: Literal["ground", "surfaces", "none"] = "ground"
    """How kept boxes get their rise relative to the ego motion after the ego polish: "ground"
    (with the road's gradient, :func:`~sfl_core.labeller.flow.ground_rises`), "surfaces"
    (fitted on their up-facing surfaces, :func:`~sfl_core.labeller.flow.vertical_offsets`) or
    "none"."""
    complete_eps: float = 0.4
    """Neighbour distance (m) that connects full-resolution rows into pieces when completing boxes."""
    complete_reach: float = 3.0
    """How far (m) beyond a kept box its completion looks for rows."""
    complete_length: float = 5.0
    """A moving kept box shorter than this (m) along its motion takes the rows beyond its far end
    (away from the sensor), within its band, up to this length (a car's), unless they hold a
    face across the motion that its motion fits worse than the ego motion (see
    :func:`~sfl_core.labeller.keep.complete_boxes`); 0 disables. Measured on synthetic seeds
    0-9: vehicles found 32 -> 35 of 38; real pairs unchanged."""
    complete_by_motion: bool = True
    """A nearby piece also joins a kept box when the box's motion explains it clearly better than
    the ego motion (see :func:`~sfl_core.labeller.keep.complete_boxes`). Both tests of the
    distance to the target hang on this: off, ``complete_length`` takes no rows either."""
    complete_margin: float = 0.3
    """A piece's rows count as inside a kept box when they lie inside it grown by this (m)."""
    complete_min_points: int = 3
    """DBSCAN's minimum neighbours of a piece's core rows; also the fewest rows near a box (or
    beyond its far end) that completion looks at."""
    complete_min_gain: float = 0.05
    """A piece outside a kept box joins it by motion when its mean distance to the target under
    the box's motion is at least this (m) below that under the ego motion."""
    complete_max_probe: int = 128
    """At most this many rows of a piece (or of the faces beyond a far end) are scored with the
    distance to the target (a deterministic random subset)."""
    complete_band: float = 0.2
    """The rows beyond a short moving box's far end (``complete_length``) are taken within this
    (m) of its width and height."""
    complete_face_share: float = 0.2
    """When at least this share of the rows beyond a far end lie on faces across the motion ..."""
    complete_extend_tolerance: float = 0.02
    """... they join only if the box's motion fits those faces no worse than this (m) beyond the
    ego motion."""
    max_size: tuple[float, float, float] = (12.0, 3.5, 4.5)
    """A completed box may not exceed this (l, w, h) in metres (the size of a bus)."""
    min_size: float = 0.3
    """Tightened boxes keep at least this extent (m) on each axis."""
    observe_step: float = 0.3
    """Probe distance (m) of the observability test (see :func:`~sfl_core.labeller.keep.observed_motion`)."""
    observe_rise: float = 1.5
    """Summed distance rise (m over the box's sampled points) that makes a direction observable:
    e.g. 15 points each fitting 0.1 m worse."""
    observe_mean_rise: float = 0.05
    """... or this mean rise per point (m)."""
    observe_min_rows: int = 10
    """The mean-rise criterion needs at least this many sampled points in the box (measured: 10
    drops two false movers of 6 and 8 sampled points on the AV2 pair, no change elsewhere)."""
    observe_hidden: bool = True
    """The observability test charges the points a box's motion hides from the target's sensor
    as the optimiser does (``OptimizeConfig.hidden_cost``)."""
    observe_margins: tuple[float, ...] = (0.0, 0.3)
    """The observability test runs once per margin (m), over the sampled points inside each box
    grown by it, and a box keeps the longest observable motion found. The optimiser's boxes
    shrink towards the points that show motion and can end 0.1-0.2 m off the face that holds the
    rest (a car passing beside the ego, measured on synthetic seeds and the AV2 mover); a grown
    box takes in other rows that dilute the mean rise of a small far car."""
    observe_slack: float | None = 0.1
    """Tangential slack (m) of the distance in the observability test; None = the optimiser's
    (0.2). Shifting a car seen side-on along itself moves only its ends off the target, by the
    step; a smaller slack lets more of that show (measured with a 0.3 m step: 0.2 puts the rise of
    one such car 1 % above the threshold, 0.1 well above; 0 makes false movers on the AV2 pair)."""
    min_observed_motion: float = 0.1
    """A kept box must move at least this far (m, x-y, relative to the ego motion) along its
    observable directions; boxes whose motion lies only along unobservable directions stay static."""

    def __post_init__(self) -> None:
        if self.vertical not in VERTICAL_MODES:
            raise ValueError(f"vertical must be one of {VERTICAL_MODES}, got {self.vertical!r}")


@dataclass(frozen=True)
class CaptureConfig:
    """The moving boxes' motion refitted with each row's capture time, when both scans record one
    (:mod:`sfl_core.labeller.capture`): a spinning lidar takes tens of milliseconds per sweep,
    and Argoverse 2's two lidars see the same car about 50 ms apart, so a car at 10 m/s shows two
    copies half a metre apart in each scan."""

    enabled: bool = True
    """Run the step (it is skipped, and the fit says so, when either scan lacks per-point times)."""
    min_motion: float = 0.2
    """Only boxes whose motion moves their centre at least this far (m per scan, 2 m/s at 10 Hz)
    relative to the ego motion: a slower object smears by a few centimetres, less than a
    pedestrian's limbs or a creeping car's registration noise (measured on the Argoverse 2 pair:
    0.05 refits a pedestrian and a slow car and scores them worse, PED 0.321 -> 0.334)."""
    min_rows: int = 10
    """A box needs at least this many rows, and as many target rows around it."""
    reach: float = 1.0
    """Target rows within the moved box's half-diagonal plus this (m) take part."""
    max_rows: int = 1500
    """At most this many of a box's rows (an even subset) are registered: a near car's ten
    thousand rows fix its motion no better than a fraction of them."""
    distances: tuple[float, ...] = (0.3, 0.15)
    """Correspondence distances (m) of the refit's stages, coarse to fine."""
    iterations: int = 8
    """At most this many Gauss-Newton steps per stage (it starts from the labeller's motion, so
    few are needed)."""
    yaw_length: float = 2.5
    """Boxes longer than this (m) refit their yaw too; shorter ones only their x-y shift."""
    tau: float = 0.2
    """Truncation (m) of the point-to-point distance that decides whether the refit is kept."""
    slack: float = 0.03
    """The refit may change the motion by at most what the smear can explain, the object's speed
    times its rows' spread of capture times, plus this (m)."""

    def __post_init__(self) -> None:
        if self.iterations < 1 or not self.distances or min(self.distances) <= 0:
            raise ValueError("capture: iterations must be at least 1 and distances positive")


@dataclass(frozen=True)
class PolishConfig:
    """Final ego refinement on the rows the fit calls static (point-to-plane ICP, Tukey kernel)."""

    enabled: bool = True
    """Refine the ego transform after the boxes are decided."""
    with_ground: bool = True
    """Use ground rows too: they pin down height, roll and pitch (measured: KITTI static EPE
    0.0088 -> 0.0052 m on 94-95, 0.021 -> 0.015 m on 198-199; neutral on the AV2 pairs)."""
    voxel: float = 0.15
    """Voxel size (m) both clouds are thinned to before the ICP."""
    distances: tuple[float, ...] = (0.3, 0.15, 0.08)
    """Correspondence distances (m) of the ICP stages."""
    iterations: int = 30
    """Iterations per stage."""
    tolerance: float = 1e-4
    """A stage stops once fitness and inlier RMSE change by less than this (relative). Measured:
    1e-4 takes 0.1-0.2 s off the polish against Open3D's 1e-6 at the same accuracy (the initial
    ego ICP keeps 1e-6: 1e-4 there lost the ego motion of one synthetic scene)."""
    crop_limit: float = 40.0
    """Only rows with max(|x|, |y|) below this (m) take part."""


@dataclass(frozen=True)
class MoversConfig:
    """The pass that looks again for movers the box optimisation left: small, slow and far
    objects, screened on the sample and verified at full resolution
    (:mod:`sfl_core.labeller.movers`)."""

    enabled: bool = True
    """Run the pass."""
    min_height: float = 0.15
    """Candidate rows lie at least this high (m) above the local ground ..."""
    segment_eps: float = 0.6
    """... and form pieces of rows closer than this (m) to each other."""
    min_residual_rows: int = 3
    """A candidate needs at least this many sampled rows."""
    residual: float = 0.015
    """A candidate's sampled rows lie at a median distance (m) of at least this from the target
    under the ego motion (the seeds' threshold is 0.15: a pedestrian walks 0.08-0.18 m per scan,
    and one crossing in front of the sensor slides along the face it shows, so that only its
    edges move off the target; measured: 0.04 -> 0.015 finds such pedestrians, urban PED 0.524
    -> 0.478, no new false rows on any pair; the verification decides)."""
    detect_slack: float = 0.05
    """Tangential slack (m) of that distance: small, as a pedestrian or cyclist seen side-on moves
    along its own surface (the optimiser's 0.2 hides such motion)."""
    max_candidates: int = 150
    """At most this many candidates (the largest first)."""
    hint_probability: float = 0.5
    """Optimised boxes the keep step dropped are candidates too when their P_M is at least this."""
    dense: bool = True
    """Look for candidates among every free row too, not only the sample's (a far pedestrian has
    one or two sampled rows): one row per ``dense_voxel`` voxel, scored against the whole target
    (:func:`~sfl_core.labeller.movers._dense_candidates`)."""
    dense_voxel: float = 0.15
    """Voxel size (m) of that search."""
    dense_min_rows: int = 4
    """A dense candidate needs at least this many voxels."""
    dense_candidates: int = 40
    """At most this many dense candidates (those farthest from the target under the ego motion
    first), after the sample's."""
    min_points: int = 12
    """An object needs at least this many full-resolution rows."""
    max_size: tuple[float, float, float] = (9.0, 3.2, 4.0)
    """An object larger than this (l, w, h in m) is structure, not a mover; rows higher than h
    above the local ground are not part of one."""
    face_thickness: float = 0.6
    """An object whose rows lie within this (m) of one line in bird's-eye view is a single face ..."""
    max_face_length: float = 2.5
    """... and one longer than this (m) is a wall, a fence or a vehicle's side, whose apparent
    motion across itself comes from the scan pattern (measured: the only false movers of the
    tuning scenes were such faces): not a mover, unless it moves along itself, is at most
    ``end_length`` long and both its ends are its own silhouette in both scans (a car passing
    beside the sensor, of which the lidar sees only the side)."""
    min_range: float = 2.5
    """Objects nearer than this (m, x-y) to the sensor are the ego vehicle's own body or in the
    lidar's blind zone: not movers."""
    sample_points: int = 300
    """Full-resolution rows of an object the verification uses (a deterministic subset)."""
    search: float = 2.0
    """Half-width (m) of the verification's translation grid (20 m/s at 10 Hz)."""
    search_step: float = 0.4
    """Step (m) of that grid; point-to-plane ICP refines from its best cells."""
    tau: float = 0.3
    """Distances are truncated at this (m) when scoring a motion."""
    slack: float = 0.1
    """Tangential slack (m) of the scoring distance (see :func:`~sfl_core.labeller.distance.plane_residual`)."""
    min_gain: float = 0.02
    """A motion is kept when it lowers the object's mean distance by at least this (m) ..."""
    screen_gain: float = 0.01
    """(The screen sends an object on to the verification at this gain (m), or its own smaller
    bar: its x-y shift of 60 rows without a yaw finds less than the verification's registration
    of all of them, 0.016 against 0.032 for a car passing 6 m beside the sensor.)"""
    max_ratio: float = 0.6
    """... to at most this share of its distance under the ego motion ..."""
    min_motion: float = 0.05
    """... and moves it at least this far (m per scan, x-y, relative to the ego motion) along the
    directions its surfaces observe (the Argoverse 2 threshold of dynamic is 0.05 m per scan)."""
    min_information: float = 0.1
    """A direction is observed when the object's inlier normals give it at least this mean
    information (the mean squared normal component along it over the object's rows: a face
    across the direction gives about 1, surfaces parallel to it nothing)."""
    end_band: float = 0.15
    """Rows within this (m) of an object's extreme along a direction are its end there ..."""
    end_probes: tuple[float, ...] = (0.25, 0.5)
    """... probed this far (m) beyond it, along the sensor's rays ..."""
    end_angle: float = 0.008
    """... for returns within this angle (rad) of a probe's ray ..."""
    end_margin: float = 0.5
    """... at least this much (m) nearer than the probe: something in front hides the end ...;"""
    end_occluded: float = 0.3
    """... an end is the object's own silhouette when at most this share of its probes is hidden.
    A direction the object's surfaces do not observe counts as observed when the object is at
    most ``end_length`` long along it and both its ends are silhouettes in both scans."""
    max_left_behind: float = 0.5
    """A single face the movers pass finds moving along itself moves only when at most this share
    of the stretch of its old place it vacates still has a target row within 0.2 m (see
    ``max_face_length``)."""
    end_length: float = 6.0
    """The silhouette-ends rule of ``end_occluded`` holds for objects up to this long (m) along
    the direction (a car beside the sensor shows its side and roof, both along its motion)."""
    slide_step: float = 0.05
    """Step (m) of the point-to-point scan along a verified object's long side ..."""
    slide_reach: float = 0.5
    """... up to this far (m) either way from the registered motion (the band its slack leaves
    open; farther, a fence's posts or a facade's windows repeat) ..."""
    slide_slack: float = 0.0
    """... scored with this tangential slack (m) on the object's rows within ``end_reach`` (m) of
    either end ...;"""
    end_reach: float = 0.6
    """(see ``slide_slack``)"""
    slide_tolerance: float = 0.002
    """... whose best motion replaces the registration's when it costs at most this much (m)
    more: along its own faces the scoring distance is flat within its slack, and the ends decide
    (see :func:`~sfl_core.labeller.movers._slide`)."""
    max_hidden: float = 0.5
    """A motion is not kept when something in the target scan hides more than this share of the
    object's old place: an object that vanished behind another is not known to have moved, and
    its rows match whatever lies near (measured: a pole behind a passing van)."""
    max_yaw: float = 0.1
    """Largest turn (rad per scan) of a verified object ..."""
    yaw_length: float = 2.5
    """... of those longer than this (m); shorter ones are registered in x-y only."""
    motion_prob: float = 0.95
    """Motion probability P_M given to the movers this pass finds."""
    small_length: float = 1.2
    """An object whose footprint is shorter than this on both sides (m; a pedestrian, a stroller,
    a wheelchair, not the rear face of a car) ..."""
    small_min_gain: float = 0.006
    """... needs a gain of only this (m: a pedestrian's 0.1 m step lowers the mean distance of
    rows that mostly slide along their own surface by little; one crossing 7 m ahead at 0.11 m
    per scan gains 0.009; and so does a single face, see ``max_face_length``, moving along itself,
    whose rows but its ends slide along it at no cost) ..."""
    small_max_motion: float = 0.8
    """... moves at most this far (m per scan; 8 m/s allows a cyclist whose box holds only its
    rider): a longer motion found for one matches it to another object of the target."""
    refit_length: float = 2.5
    """Kept boxes shorter than this (m: pedestrians, cyclists, one face of a car) are registered
    again at full resolution, their motion replaced when that fits their rows clearly better (by
    ``min_gain``), and dropped when their motion is one they cannot make and nothing better passes."""
    split_gain: float = 0.02
    """A candidate that fails the screen goes on as its moving part when the rows its shift
    brings at least this much (m) closer to the target ..."""
    split_share: float = 0.3
    """... are at least this share of its screened rows and gain twice the object's minimum
    gain on average (a slow car's corner by a bush); the part is those rows and every row of
    the object within ``split_eps`` (m) of them."""
    split_eps: float = 0.15
    """(see ``split_share``)"""
    split_min_motion: float = 0.075
    """Such a part, chosen for fitting the shift, must move at least this far (m per scan; 1.5
    times ``min_motion``: a tree's trunk and crown at 28 m fit a 5 cm step by chance)."""
    join_reach: float = 1.0
    """A candidate's rows within this (m) of a kept moving box move with it when its motion fits
    them (``min_gain``, ``max_ratio``): the part of the object its box left out."""
    small_verify_rows: int = 200
    """A pedestrian-sized candidate of at most this many rows goes on to the verification's grid
    when its screen fails (its step hides in a dozen sampled normals as a far pedestrian's does)."""
    few_rows: int = 80
    """A small object (see ``small_length``) of fewer full-resolution rows than this (a far
    pedestrian) is scored and registered point to point, as a dozen rows give no reliable
    normals ..."""
    few_spacing: float = 1.25
    """... and must step at least this many times the median spacing of its rows (two scans sample
    a far standing object at different azimuths, and a few rows match the target one column
    on) ..."""
    few_max_motion: float = 0.3
    """... and moves at most this far (m per scan: a running pedestrian); a longer step
    found for a dozen rows matches them to another object."""


@dataclass(frozen=True)
class NextScanConfig:
    """Movers found against the scan after the pair, when one is given
    (:mod:`sfl_core.labeller.next_scan`): a car creeping at 1 m/s moves 0.1 m between two scans,
    about what their sampling hides; over two intervals it moves 0.2 m."""

    enabled: bool = True
    """Run the step when ``estimate`` is given a next scan (without one it is skipped and the
    fit says so)."""
    max_misfit: float = 0.0
    """A mover found against the next scan is kept only when half its motion (the same speed
    over one interval) fits its rows to the pair's target scan at most this much worse (mean
    truncated distance, m) than standing does: the pair must not contradict it."""
    max_length: float = 1.2
    """Only objects whose footprint is shorter than this on both sides (m: pedestrians, cyclists
    seen end-on) are taken from the next scan. Along a longer face the rows' pattern moves with
    the sensor: where a lidar ring cuts a face that runs along the ego's travel moves with the
    ego, by the same step every interval, so the next scan repeats the pair's artefact instead of
    checking it (measured on ``urban``: parts of two parked cars' sides, 1.6 and 2.6 m long, fitted
    a shift along themselves in both intervals, one of them better by 0.06 m in the pair)."""


@dataclass(frozen=True)
class LabellerConfig:
    """Everything ``estimate`` needs, step by step."""

    preprocess: PreprocessConfig = field(default_factory=lambda: PREPROCESS_PRESETS["argoverse2"])
    """Crop, ground removal, sampling and normals of both scans."""
    ego: EgoInitConfig = field(default_factory=EgoInitConfig)
    """Robust initial ego motion."""
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    """Anchor grid and residual seeds."""
    seeds: bool = True
    """Add residual-seeded boxes (with an initial motion) to the anchor grid."""
    optimize: OptimizeConfig = field(default_factory=OptimizeConfig)
    """The joint optimisation and its loss weights."""
    keep: KeepConfig = field(default_factory=KeepConfig)
    """Which boxes move their points in the final flow."""
    polish: PolishConfig = field(default_factory=PolishConfig)
    """Final ego refinement on static rows."""
    movers: MoversConfig = field(default_factory=MoversConfig)
    """The full-resolution pass for the movers the optimisation left."""
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    """The moving boxes refitted with each row's capture time, when the scans have one."""
    next_scan: NextScanConfig = field(default_factory=NextScanConfig)
    """Slow movers found against the scan after the pair, when one is given."""
    ego_mode: EgoMode = "poses-init"
    """Where the ego motion comes from when the pair has a pose ego motion (from the scans'
    poses, or a pair file's ``ego_T``; ``pose_ego`` of :func:`sfl_core.pipeline.estimate`):
    "estimate" ignores it and finds the ego motion from the scans alone; "poses" holds it fixed
    (no initial search, no ego refinement, no polish); "poses-init" starts from it (robust ICP
    from the pose, then the optimiser and the polish refine it as they refine an estimate). A
    pair without a pose ego motion is labelled as "estimate" whatever this says, and the fit's
    ``info["ego"]`` notes it."""

    def __post_init__(self) -> None:
        if self.ego_mode not in EGO_MODES:
            raise ValueError(f"ego_mode must be one of {', '.join(EGO_MODES)}, got {self.ego_mode!r}")

    def to_dict(self) -> dict:
        """Plain nested dict (JSON-ready)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "LabellerConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        from ..preprocess.ground import GroundParams

        def build(cls, sub):
            try:
                return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in sub.items()})
            except TypeError as exc:
                raise ValueError(f"bad {cls.__name__} settings: {exc}") from None

        d = dict(d)
        pre = dict(d.pop("preprocess", {}))
        if "ground_params" in pre:
            pre["ground_params"] = build(GroundParams, pre["ground_params"])
        parts = {
            "preprocess": build(PreprocessConfig, pre),
            "ego": build(EgoInitConfig, d.pop("ego", {})),
            "anchors": build(AnchorConfig, d.pop("anchors", {})),
            "optimize": build(OptimizeConfig, d.pop("optimize", {})),
            "keep": build(KeepConfig, d.pop("keep", {})),
            "polish": build(PolishConfig, d.pop("polish", {})),
            "movers": build(MoversConfig, d.pop("movers", {})),
            "capture": build(CaptureConfig, d.pop("capture", {})),
            "next_scan": build(NextScanConfig, d.pop("next_scan", {})),
        }
        seeds = d.pop("seeds", True)
        ego_mode = d.pop("ego_mode", LabellerConfig.ego_mode)
        if d:
            raise ValueError(f"unknown labeller settings: {', '.join(sorted(d))}")
        return LabellerConfig(seeds=seeds, ego_mode=ego_mode, **parts)


LABELLER_PRESETS: dict[str, LabellerConfig] = {
    "argoverse2": LabellerConfig(),
    "kitti": LabellerConfig(preprocess=PREPROCESS_PRESETS["kitti"]),
    "nuscenes": LabellerConfig(
        preprocess=PREPROCESS_PRESETS["nuscenes"],
        optimize=OptimizeConfig(eps_motion=0.04, w_yaw=0.25, w_mass=0.01),
        keep=KeepConfig(min_points=20),
    ),
    "fast": LabellerConfig(
        preprocess=replace(PREPROCESS_PRESETS["argoverse2"], n_points=2048),
        optimize=OptimizeConfig(iterations=60, nn_every=3, candidates_every=20),
        keep=KeepConfig(min_points=20),
    ),
}
"""Named presets: per dataset (``kitti``, ``argoverse2``, ``nuscenes``) and ``fast`` for tests."""


def resolve_labeller_config(config: "LabellerConfig | str") -> LabellerConfig:
    """A config, or the preset of that name (``ValueError`` listing the presets otherwise)."""
    if isinstance(config, LabellerConfig):
        return config
    if config not in LABELLER_PRESETS:
        raise ValueError(f"unknown labeller preset {config!r}; choose one of {', '.join(LABELLER_PRESETS)}")
    return LABELLER_PRESETS[config]
