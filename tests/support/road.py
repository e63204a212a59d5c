"""A hand-built road scene with known geometry, ray cast by the simulator's LiDAR: a crowned,
sloped road with curbs, vehicles, a guard rail, a wall, poles and trees (shared by the ground,
clustering and detection tests)."""

from __future__ import annotations

import numpy as np

from r3_ops.sim.lidar import DEFAULT_RIG, LidarConfig, cast_sweep, ego_body_box
from r3_ops.sim.scene import MATERIAL, Scene, heightmap_from_function

ROAD_HALF_WIDTH_M = 7.0
CURB_M = 0.15
CROWN_SLOPE = 0.02
GRADE = 0.05
GRADE_FROM_M = 12.0

# Vehicles (cx, cy, length, width, height, yaw) on the road, one parked car, in base_link.
VEHICLES = np.array([
    [14.0, 1.8, 4.5, 1.85, 1.5, 0.0],
    [24.0, -2.0, 4.8, 1.9, 1.6, 0.3],
    [-12.0, -1.8, 4.4, 1.8, 1.45, 0.05],
    [8.0, -5.2, 4.3, 1.8, 1.5, 0.0],     # parked at the kerb
    [35.0, 2.2, 11.0, 2.5, 3.2, 0.0],    # truck
    [6.0, 14.0, 4.6, 1.9, 1.6, 1.5707963],
])


def road_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Crowned road (2 % each side), 0.15 m curbs at |y| = 7 m, 5 % grade beyond x = 12 m."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    h = -CROWN_SLOPE * np.minimum(np.abs(y), ROAD_HALF_WIDTH_M)
    h = h + np.where(np.abs(y) > ROAD_HALF_WIDTH_M, CURB_M, 0.0)
    return h + GRADE * np.maximum(x - GRADE_FROM_M, 0.0)


def road_scene() -> tuple[Scene, np.ndarray]:
    """The test scene and its vehicle boxes in the Scene layout."""
    def material(x, y):
        return np.where(np.abs(y) > ROAD_HALF_WIDTH_M, MATERIAL["concrete"], MATERIAL["asphalt"])

    ground = heightmap_from_function(-60.0, -60.0, 1201, 1201, 0.1, road_height, material)
    z = road_height(VEHICLES[:, 0], VEHICLES[:, 1])
    boxes = np.column_stack([VEHICLES[:, 0], VEHICLES[:, 1], z, VEHICLES[:, 2], VEHICLES[:, 3],
                             VEHICLES[:, 4], VEHICLES[:, 5]])
    clutter = np.array([
        [20.0, 9.0, road_height(20.0, 9.0) + 0.0, 30.0, 0.2, 0.8, 0.0],   # guard rail
        [0.0, -15.0, road_height(0.0, -15.0) + 0.0, 40.0, 0.4, 2.5, 0.0],  # wall
    ])
    poles = np.array([[x, 8.0, road_height(x, 8.0), 0.12, 5.0] for x in (-20.0, 0.0, 20.0)])
    trees = np.array([[x, -10.0, road_height(x, -10.0), 0.25, 2.0] for x in (-5.0, 15.0)]
                     + [[x, -10.0, road_height(x, -10.0) + 2.5, 1.5, 2.5] for x in (-5.0, 15.0)])
    scene = Scene(
        ground=ground,
        boxes=np.concatenate([boxes, clutter]),
        box_material=np.array([MATERIAL["vehicle"]] * len(boxes) + [MATERIAL["metal"],
                              MATERIAL["concrete"]], np.uint8),
        cylinders=np.concatenate([poles, trees]),
        cylinder_material=np.array([MATERIAL["metal"]] * 3 + [MATERIAL["wood"]] * 2
                                   + [MATERIAL["foliage"]] * 2, np.uint8),
    )
    return scene, boxes


def road_frame(seed: int = 0) -> np.ndarray:
    """One merged three-sensor frame of :func:`road_scene` in base_link (ego at the origin), N x 3."""
    scene, _ = road_scene()
    rng = np.random.default_rng(seed)
    body = ego_body_box(np.eye(4), DEFAULT_RIG)
    parts = []
    for name in ("front_left", "front_right", "rear"):
        mount = np.asarray(DEFAULT_RIG.mounts[name])
        sweep = cast_sweep(scene, mount, LidarConfig(), rng, occluders=body)
        xyz = np.column_stack([sweep["x"], sweep["y"], sweep["z"]]).astype(np.float64)
        parts.append(xyz @ mount[:3, :3].T + mount[:3, 3])
    return np.concatenate(parts)
