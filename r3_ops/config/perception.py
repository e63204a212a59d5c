"""The configs of the perception stage: ground removal (:mod:`r3_ops.perception.ground`),
clustering (:mod:`~r3_ops.perception.clustering`), box fitting (:mod:`~r3_ops.perception.boxfit`),
the vehicle filter and the detection stage (:mod:`~r3_ops.perception.detect`, whose docstring
explains the steps) and detection quality (:mod:`~r3_ops.perception.detection_quality`). Each
module re-exports its own (``detect.DEFAULT`` is :data:`DEFAULT_DETECTION`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PERCEPTION_DIR = Path(__file__).resolve().parents[1] / "perception"
"""The perception package's folder (rig files, the vehicle classifier's trees)."""

RIG_DIR = PERCEPTION_DIR / "rigs"
"""The rig files shipped with the project (public datasets' sensors and the simulator's rig,
read by :mod:`r3_ops.perception.rigs`)."""

PROJECT_RIG_FILE = RIG_DIR / "r3_sim_ioniq.toml"
"""The project's car: which LiDAR model each sensor of a log is and the ego body box; a log's
``/tf_static`` says where the sensors sit (:func:`r3_ops.perception.rigs.log_rig`)."""


@dataclass(frozen=True)
class GroundConfig:
    """Parameters of the polar-grid ground removal."""

    version: str = "1"
    ground_z_m: float = 0.0
    """Ground height under the frame origin, m (0 for ``base_link``; -1.73 for KITTI's Velodyne frame)."""
    sector_deg: float = 2.0
    """Azimuth width of a polar cell, degrees."""
    range_bin_m: float = 1.0
    """Radial length of a polar cell, m."""
    max_range_m: float = 100.0
    """Points farther than this (horizontal range, m) are not ground-tested and count as non-ground."""
    max_slope: float = 0.08
    """Largest ground rise per metre of range accepted between two ground cells (8 %)."""
    tolerance_m: float = 0.12
    """Extra rise, m, allowed on top of the slope gate (range noise, crown, most of a curb step)."""
    max_drop: float = 3.0
    """A cell may drop below the ground line by up to this multiple of the rise gate (embankments
    and ditches are followed; isolated low outliers, e.g. multipath returns, are not)."""
    height_threshold_m: float = 0.2
    """Points less than this above the local ground estimate are ground, m (above curb height)."""
    max_height_m: float = 4.5
    """Points more than this above the local ground are dropped (foliage, gantries), m."""


@dataclass(frozen=True)
class ClusterConfig:
    """Parameters of the two clustering steps."""

    version: str = "1"
    tolerance_m: float = 0.5
    """Euclidean clustering tolerance d, m: points at most this far apart (3-D) share a cluster."""
    merge_distance_m: float = 0.6
    """Hulls whose bird's-eye-view GJK distance is below this are merged, m."""


@dataclass(frozen=True)
class SplitConfig:
    """Cutting a cluster of parked cars in a row between their roofs
    (:func:`r3_ops.perception.split.split_rows`)."""

    version: str = "1"
    min_extent_m: float = 4.0
    """Only clusters whose hull spans more than this (bounding-box diagonal) are tested, m: two
    of the shortest cars (3.6 m, e.g. Kia Morning) in a row span more."""
    max_top_m: float = 2.3
    """Only clusters lower than this are tested, m (``VehicleFilter.min_long_vehicle_top_m``:
    vans, trucks and buses are as high and longer than a car by design, whatever their cab shows)."""
    cabin_floor_m: float = 1.0
    """The cabin band starts at least this high above the ground, m (above car bonnets and boot
    lids, 0.7-1.0 m: ``VehicleFilter.interior_below_m``)..."""
    cabin_depth_m: float = 0.4
    """...and at most this far below the cluster's top, m. A pickup's bed rails lie 0.45-0.55 m
    below its cab roof (the simulator's models: 1.30-1.40 m under 1.84-1.97 m), so its bed is no
    second roof; a sedan (1.45 m) beside an SUV (up to 1.75 m) still is one. Measured on the
    simulator's streets cast from a roof HDL-32E: at 0.6 m pickups were cut into cab and bed."""
    cabin_tolerance_m: float = 0.8
    """Band returns at most this far apart in bird's-eye view are one group, m: shorter than a
    bonnet (0.9-1.2 m from windscreen base to front bumper), longer than the ring spacing a roof
    sensor leaves on a roof within 30 m."""
    min_cabin_points: int = 8
    """Fewest returns of a roof (``VehicleFilter.min_points``)."""
    min_cabin_extent_m: float = 0.6
    """Shortest extent of a roof in bird's-eye view, m (``VehicleFilter.min_upper_extent_m``:
    roofs are 1.0-1.4 m wide; mirrors, posts and a person's shoulders are less)."""
    min_roof_width_m: float = 0.5
    """Narrowest roof across its principal axis in bird's-eye view, m: seen from above a roof is a
    patch (1.0-1.4 m wide, 0.8-1.6 m of it sampled on PandaSet's parked cars), a wall's or a
    fence's top a line as thin as the wall (on the simulator's streets cast from roof sensors:
    0.01-0.09 m for nearly every wall piece; garden walls are 0.1-0.3 m thick)."""
    min_roof_m: float = 1.35
    """Lowest roof above the ground, m: passenger cars are 1.4-1.9 m high (sedans 1.42-1.47 m,
    e.g. Hyundai Avante 1.42 m; only sports cars are lower, a Porsche 911 1.30 m); rails, fences
    and low walls topping out at 1.0-1.3 m between posts are not roofs (SUSTech's roadside
    railing: 1.09-1.28 m)."""
    max_cabin_extent_m: float = 6.5
    """A band group longer than a car (``VehicleFilter.max_car_length_m``) is a wall's or a hedge's
    top edge: a cluster holding one is not cut, m."""
    min_cabin_spacing_m: float = 2.3
    """Roofs whose centres are closer than this are one vehicle, m (a pickup's cab and the far
    rail of its bed): cars side by side stand at least a parking bay apart (bays 2.3-2.5 m
    wide, e.g. 2.4 m in UK guidance, 2.5 m in the German EAR), in a row a car length."""


@dataclass(frozen=True)
class BoxFitConfig:
    """Weights of the loss, priors and optimiser settings."""

    version: str = "1"
    weight_width: float = 0.05
    """a_w, per m^2 of width deviation from w_g."""
    weight_length: float = 0.05
    """a_l, per m^2 of length deviation from l_g."""
    weight_points: float = 1.0
    """a_p, per m^2 of mean squared vertex-to-outline distance."""
    weight_hull: float = 0.5
    """a_cvh, per m^2 of (hull distance - box distance) from the origin."""
    expected_length_m: float = 4.0
    """Smallest expected vehicle length l_g, m (the prior completing a partly seen vehicle)."""
    expected_width_m: float = 1.7
    """Smallest expected vehicle width w_g, m."""
    max_face_width_m: float = 2.6
    """A single seen face shorter than this is a front/rear face (its extent is the width), m."""
    thin_m: float = 0.4
    """A hull thinner than this shows one face only ("I shape"), m."""
    initial_step_m: float = 0.1
    """Initial gradient step size, m per unit gradient."""
    min_step_m: float = 1e-5
    """The descent stops when the adapted step falls below this, m."""
    tolerance: float = 1e-9
    """The descent stops when an accepted step lowers the loss by less than this."""
    max_iterations: int = 200
    """Upper bound on steps (accepted or rejected) per box."""


VLP16_ELEVATIONS_DEG: tuple[float, ...] = tuple(float(e) for e in np.linspace(-10.0, 10.0, 16))
"""VLP-16 Hi-Res laser elevations, deg (sorted; 1.33 degrees apart)."""


@dataclass(frozen=True)
class VehicleFilter:
    """What a vehicle looks like (:mod:`r3_ops.perception.detect` docstring, step 7)."""

    version: str = "3"
    min_points: int = 8
    """Fewest points of a reported object."""
    min_top_m: float = 0.85
    """Lowest acceptable top of the cluster above the local ground, m (a car 30 m from a 0.6 m
    high VLP-16 shows returns up to about 1 m)."""
    max_top_m: float = 4.0
    """Highest acceptable top above the local ground, m (trucks are lower; walls and trees taller)."""
    tall_cell_m: float = 1.0
    """Bird's-eye-view cell size of the check above the clustering ceiling, m."""
    tall_fraction: float = 0.5
    """A cluster with at least this fraction of its points under returns above the ceiling is tall."""
    tall_gap_m: float = 0.5
    """Returns above the ceiling count over a cell only when they start at most this much (plus
    the ring spacing there) above the cell's highest obstacle point, m: a truck's or a wall's
    face continues above the ceiling; a tree crown or a sign over a parked car floats above its
    roof (street-tree crowns are kept at least 2.4-2.5 m above footways, e.g. the London Tree
    Officers' Association and US municipal clearance codes, car roofs are at 1.4-1.9 m)."""
    bottom_margin_m: float = 0.3
    """Largest bottom above the lowest visible height at the cluster's range, m."""
    shadow_bin_deg: float = 0.5
    """Azimuth bins of the occlusion shadow test, deg."""
    shadow_gap_m: float = 0.5
    """Obstacles at least this much nearer than a cluster's return can shadow the cluster there, m."""
    min_observed_m: float = 1.0
    """Shortest acceptable longer extent of the hull itself, m (poles, trunks, bollards)."""
    min_length_m: float = 2.0
    """Shortest fitted box, m."""
    max_length_m: float = 18.75
    """Longest fitted box and longest observed hull extent, m (EU type-approval limit of an
    articulated vehicle, Directive 96/53/EC annex I)."""
    min_width_m: float = 1.0
    """Narrowest fitted box, m."""
    max_width_m: float = 3.2
    """Widest fitted box, m (EU limit 2.55 m, Directive 96/53/EC, plus mirrors and fit error)."""
    thin_m: float = 0.4
    """A hull thinner than this across the box heading shows one face, m."""
    max_low_side_m: float = 6.0
    """Longest single seen face allowed for an object lower than ``min_long_side_top_m``, m."""
    min_long_side_top_m: float = 2.0
    """Top above ground a long single-face object must reach (a truck side), m."""
    max_car_length_m: float = 6.5
    """Longest car-height vehicle, m: the longest pickups (Ford F-150 SuperCrew 6.5 ft bed 6.36 m,
    RAM 1500 crew cab 6.14 m) are about 2.0 m high; longer vehicles are vans, trucks and buses,
    at least ``min_long_vehicle_top_m`` high. Longer, lower hulls are hedges, walls, fences."""
    min_long_vehicle_top_m: float = 2.3
    """Top a hull longer than ``max_car_length_m`` must reach, m (long-wheelbase vans are 2.5 m
    and more, e.g. Mercedes Sprinter 7.4 m long, 2.4-2.8 m high; buses about 3 m)."""
    min_truck_length_m: float = 5.5
    """Shortest observed extent of a tall cluster (a truck, two faces seen), m."""
    max_truck_length_m: float = 13.5
    """Longest box of a tall cluster seen on two faces whose top is not seen, m: the longest rigid
    vehicles, a two-axle bus (13.5 m, EU Directive 96/53/EC as amended by 2002/7/EC) and a
    rigid truck in Korea (13 m); longer is a facade (articulated vehicles seen on two faces are
    left out: at 18.75 m the simulator's facades gave 33 more false positives within 30 m on
    the `small` preset for 13 vehicles more; at 13.5 m, 3 more for 7 trucks more)."""

    min_truck_width_m: float = 2.0
    """Narrowest box of a tall cluster, m."""
    interior_below_m: float = 0.7
    """Only returns lower than this above the ground are tested for being interior, m: below a
    car's bonnet (leading edges about 0.7-1.0 m high) a sensor sees body panels only, while a
    roof sensor sees the bonnet and roof inside the box outline."""
    interior_depth_m: float = 0.35
    """Depth inside the box outline beyond which a return is interior, m."""
    max_interior_fraction: float = 0.6
    """Largest fraction of interior returns (below ``interior_below_m``) of a vehicle. Measured
    on the real sources (within 30 m): vehicles 0-0.3 (a few partly seen ones to 0.77),
    bushes and hedges 0.1-0.9."""
    interior_max_depression_deg: float = 3.0
    """The interior test applies only to clusters whose top the sensor sees at most this far below
    the horizontal, deg. Looking down onto a car (a roof sensor near it) the rays pass its
    windscreen, side windows and sunroof onto seats and floor, all inside the outline and below
    the bonnet; a low sensor never looks down on a car. Measured on the real sources (within
    30 m): every non-vehicle with an interior fraction above 0.6 is seen at 3 deg or less, while
    three cars next to the roof sensors (3.9-7.7 m away) are seen at 3.8-11 deg and hold 0.75-0.96
    interior returns."""
    max_rms_m: float = 0.3
    """Largest RMS distance of the valid hull vertices to the box outline, m."""
    upper_band_m: float = 0.4
    """Depth of a cluster's upper part below its top, m: a car's glasshouse, from the window
    line to the roof, is about 0.4-0.5 m high."""
    upper_top_rank: int = 3
    """The cluster's top for its upper part is its ``upper_top_rank``-th highest return, so that
    one or two stray returns above the body (an antenna, a branch tip) do not set it."""
    min_upper_extent_m: float = 0.6
    """Shortest extent (the longer of along and across its box) of a vehicle's upper part, m. A
    car's roof is 1.0-1.4 m wide and longer than that; a person's shoulders (bideltoid breadth,
    95th percentile of men about 0.51 m, ANSUR II) are what a cyclist's, a rider's or a
    pedestrian's upper part spans. Measured (vehicles within 30 m, centre within 2 m): on the
    recorded sources no vehicle below 0.84 m, 8 of 41 false positives below 0.6 m (riders,
    pedestrian groups, tree bases); on the ``small`` preset (every fifth frame) 7 of 996
    vehicles and 33 of 181 false positives below 0.6 m."""
    min_vehicle_probability: float | None = None
    """Lowest vehicle probability the learned classifier (:mod:`r3_ops.perception.vehicle_classifier`,
    trained on simulated streets only) may give an object the rules keep. None: the threshold
    stored with the trees, chosen on simulated streets they were not trained on (the largest that
    loses at most ``max_vehicle_loss`` of those streets' vehicles, :mod:`r3_ops.sim.vehicle_training`);
    0 switches the classifier off."""
    classifier: str = "vehicle_classifier.json"
    """The classifier's tree file: a name in ``r3_ops/perception/`` or a path."""

    @property
    def classifier_file(self) -> Path:
        """The file :attr:`classifier` names."""
        path = Path(self.classifier)
        return path if path.is_absolute() or len(path.parts) > 1 else PERCEPTION_DIR / path


@dataclass(frozen=True)
class DetectionConfig:
    """The detection stage: all steps' parameters. ``version`` covers the nested configs."""

    version: str = "5"
    ground: GroundConfig = field(default_factory=GroundConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    boxfit: BoxFitConfig = field(default_factory=BoxFitConfig)
    tall_boxfit: BoxFitConfig = field(default_factory=lambda: BoxFitConfig(
        expected_length_m=8.0, expected_width_m=2.4, max_face_width_m=3.2))
    """Box fitting of clusters reaching the clustering ceiling (truck priors)."""
    vehicle: VehicleFilter = field(default_factory=VehicleFilter)
    origin_xy: tuple[float, float] = (0.0, 0.0)
    """Ego origin O in the points' frame (x, y), m: the viewpoint of the occlusion rule."""
    sensor_z_m: float = 0.6
    """Height of the LiDARs in the points' frame, m (0.6 in base_link; 0 in a sensor frame)."""
    elevations_deg: tuple[float, ...] = VLP16_ELEVATIONS_DEG
    """Laser elevations of the sensor, deg (the beam layout; order irrelevant)."""
    ego_body: tuple[float, float, float, float, float, float] | None = None
    """Ego body box (x_min, x_max, y_min, y_max, z_min, z_max) in the points' frame, m: returns
    inside are the car itself and are dropped first (the rig's self-filter); None: none."""


DEFAULT_DETECTION = DetectionConfig(ground=GroundConfig(max_height_m=1.95))
"""The project's rig: three VLP-16 Hi-Res about 0.6 m high, points in ``base_link`` (ground at z 0)."""


@dataclass(frozen=True)
class QualityConfig:
    """How detections are scored (:mod:`r3_ops.perception.detection_quality` docstring)."""

    version: str = "2"
    range_bins_m: tuple[float, ...] = (0.0, 15.0, 30.0, 50.0)
    """Edges of the range bins (horizontal distance of a box centre from the origin), m."""
    iou_threshold: float = 0.5
    """Smallest bird's-eye-view IoU of a match."""
    centre_threshold_m: float = 1.0
    """Largest centre distance of a match, m."""
    min_returns: int = 20
    """Fewest points inside a ground-truth box for it to be evaluated."""
    box_margin_m: float = 0.1
    """Growth of a ground-truth box (each side and the top) when counting its returns, m."""
    clearance_m: float = 0.2
    """Returns count from this height above the box bottom: the road under a box's edges is not a
    return from the vehicle, m."""
    count_parked: bool = True
    """Parked cars are vehicles to detect (:mod:`r3_ops.perception.detection_quality` docstring)."""
