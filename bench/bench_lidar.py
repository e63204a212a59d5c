"""Benchmark: the numba VLP-16 ray caster vs a straightforward pure-numpy vectorised caster.

Scene: a 240 m x 240 m heightmap at 0.2 m (crowned four-lane road on a 2 % grade, 0.15 m curbs,
sidewalks, lane paint), 30 boxes (cars, trucks, parked cars, guard rails, a wall), 50 cylinders
(poles, trunks, crowns), the ego body as occluder; three sensors of ``DEFAULT_RIG`` per frame.
Both casters run single-threaded (NUMBA_NUM_THREADS=1, OMP_NUM_THREADS=1) on the same scene and pose.
The numpy reference marches every ray at a fixed step through the ground's height band and refines
by bisection; it tests every ray against every box and cylinder.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r3_ops.sim.lidar import DEFAULT_RIG, LidarConfig, VLP16_HIRES, cast_sweep, ego_body_box  # noqa: E402
from r3_ops.sim.scene import MATERIAL, Heightmap, Scene, heightmap_from_function  # noqa: E402

ROAD_HALF_WIDTH_M = 7.0
CURB_M = 0.15


def demo_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """2 % grade along x, 0.12 m road crown, 0.15 m curbs at |y| = 7 m, flat sidewalks."""
    on_road = np.abs(y) < ROAD_HALF_WIDTH_M
    crown = 0.12 * (1.0 - (y / ROAD_HALF_WIDTH_M) ** 2)
    return 0.02 * x + np.where(on_road, crown, CURB_M)


def demo_material(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Asphalt road, dashed lane paint at |y| = 3.5 m and solid at y = 0, concrete sidewalk."""
    material = np.where(np.abs(y) < ROAD_HALF_WIDTH_M, MATERIAL["asphalt"], MATERIAL["concrete"])
    dashed = (np.abs(np.abs(y) - 3.5) < 0.075) & (np.mod(x, 9.0) < 3.0)
    solid = np.abs(y) < 0.075
    return np.where(dashed | solid, MATERIAL["lane_paint"], material).astype(np.uint8)


def demo_scene(seed: int = 7) -> tuple[Scene, np.ndarray]:
    """The benchmark scene and the ego's world <- base_link pose (at the origin, heading +x)."""
    rng = np.random.default_rng(seed)
    ground = heightmap_from_function(-120.0, -120.0, 1201, 1201, 0.2, demo_height, demo_material)
    boxes, box_material = [], []
    lanes = (-5.25, -1.75, 1.75, 5.25)
    for k in range(22):  # traffic: cars, SUVs, trucks
        x = float(rng.choice([-1.0, 1.0]) * rng.uniform(8.0, 70.0))
        length, width, height = [(4.5, 1.8, 1.45), (4.8, 1.95, 1.75), (9.0, 2.5, 3.2)][k % 3]
        boxes.append((x, lanes[k % 4] + rng.normal(0, 0.2), 0.0, length, width, height, rng.normal(0, 0.05)))
        box_material.append(MATERIAL["vehicle"])
    for k in range(4):  # parked cars beyond the right curb
        boxes.append((-30.0 + 15.0 * k, -8.2, 0.0, 4.5, 1.8, 1.5, 0.0))
        box_material.append(MATERIAL["vehicle"])
    for side in (-1.0, 1.0):  # guard rails
        boxes.append((0.0, side * 11.0, 0.0, 150.0, 0.3, 0.8, 0.0))
        box_material.append(MATERIAL["metal"])
    boxes.append((40.0, 14.0, 0.0, 30.0, 0.4, 3.0, 0.1))  # wall
    box_material.append(MATERIAL["concrete"])
    boxes.append((-60.0, -14.0, 0.0, 20.0, 0.4, 2.5, 0.0))
    box_material.append(MATERIAL["concrete"])
    boxes_array = np.array(boxes, dtype=np.float64)
    boxes_array[:, 2] = ground.height_at(boxes_array[:, 0], boxes_array[:, 1])
    cylinders, cylinder_material = [], []
    for k in range(30):  # poles
        cylinders.append((-90.0 + 6.0 * k, 9.0 * (1 if k % 2 else -1), 0.0, 0.12, 6.0))
        cylinder_material.append(MATERIAL["metal"])
    for k in range(10):  # tree trunks and crowns
        x, y = -80.0 + 17.0 * k, 16.0 * (1 if k % 2 else -1)
        cylinders.append((x, y, 0.0, 0.25, 2.5))
        cylinder_material.append(MATERIAL["wood"])
        cylinders.append((x, y, 2.5, 2.0, 3.5))
        cylinder_material.append(MATERIAL["foliage"])
    cylinders_array = np.array(cylinders, dtype=np.float64)
    cylinders_array[:, 2] += ground.height_at(cylinders_array[:, 0], cylinders_array[:, 1])
    scene = Scene(ground, boxes_array, np.array(box_material, np.uint8), cylinders_array,
                  np.array(cylinder_material, np.uint8))
    world_from_base = np.eye(4)
    world_from_base[2, 3] = float(ground.height_at(np.array([0.0]), np.array([0.0]))[0])
    return scene, world_from_base


def _bilinear(ground: Heightmap, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear height and an inside-the-grid mask (no clamping: outside means no ground)."""
    ny, nx = ground.height_m.shape
    u = (x - ground.x0) / ground.resolution_m
    v = (y - ground.y0) / ground.resolution_m
    inside = (u >= 0) & (u <= nx - 1) & (v >= 0) & (v <= ny - 1)
    i = np.clip(np.floor(u).astype(np.int64), 0, nx - 2)
    j = np.clip(np.floor(v).astype(np.int64), 0, ny - 2)
    fu, fv = np.clip(u - i, 0, 1), np.clip(v - j, 0, 1)
    h = ground.height_m.astype(np.float64)
    height = ((h[j, i] * (1 - fu) + h[j, i + 1] * fu) * (1 - fv)
              + (h[j + 1, i] * (1 - fu) + h[j + 1, i + 1] * fu) * fv)
    return height, inside


def _ray_directions(config: LidarConfig, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) world-frame unit directions of the sweep's rays in firing order."""
    steps, lasers = config.azimuth_steps, len(config.elevations_deg)
    cycle_s = 1.0 / (config.rate_hz * steps)
    ring = np.tile(np.arange(lasers), steps)
    time_s = np.repeat(np.arange(steps), lasers) * cycle_s + ring * 2.304e-6
    azimuth = np.radians(config.start_azimuth_deg) - 2.0 * np.pi * config.rate_hz * time_s
    elevation = np.radians(np.asarray(config.elevations_deg))[ring]
    local = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                      np.sin(elevation)], axis=1)
    return local @ rotation.T


def _reference_boxes(boxes, origin: np.ndarray, d: np.ndarray, best: np.ndarray,
                     returns: np.ndarray) -> None:
    """Slab test of every ray against every (box array, visible) of ``boxes``; updates ``best``
    and ``returns`` in place."""
    for array, visible in boxes:
        for cx, cy, zb, length, width, height, yaw in array:
            c, s = np.cos(yaw), np.sin(yaw)
            p = origin - (cx, cy, zb + height / 2)
            lo = np.array([c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]])
            ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            half = np.array([length, width, height]) / 2
            with np.errstate(divide="ignore", invalid="ignore"):
                ta, tb = (-half - lo) / ld, (half - lo) / ld
            t_near = np.nanmax(np.minimum(ta, tb), axis=1)
            t_far = np.nanmin(np.maximum(ta, tb), axis=1)
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < best)
            best[hit], returns[hit] = t_near[hit], visible


def _reference_cylinders(cylinders, origin: np.ndarray, d: np.ndarray, best: np.ndarray,
                         returns: np.ndarray) -> None:
    """Side and cap intersections of every ray with every cylinder; updates in place."""
    for cx, cy, zb, radius, height in cylinders:
        px, py = origin[0] - cx, origin[1] - cy
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (px * d[:, 0] + py * d[:, 1])
        c = px * px + py * py - radius * radius
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
            z = origin[2] + t * d[:, 2]
            side = (c > 0) & (t > 0) & (z >= zb) & (z <= zb + height)
            candidates = [np.where(side, t, np.inf)]
            for cap_z, up in ((zb, -1.0), (zb + height, 1.0)):
                tc = (cap_z - origin[2]) / d[:, 2]
                ex, ey = px + tc * d[:, 0], py + tc * d[:, 1]
                ok = ((origin[2] - cap_z) * up > 0) & (tc > 0) & (ex * ex + ey * ey <= radius * radius)
                candidates.append(np.where(ok, tc, np.inf))
        t_cyl = np.min(candidates, axis=0)
        hit = t_cyl < best
        best[hit], returns[hit] = t_cyl[hit], True


def _reference_ground(ground: Heightmap, origin: np.ndarray, d: np.ndarray, t_end: np.ndarray,
                      step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """First ground crossing of rays ``d`` before ``t_end``: a fixed-step march through the
    height band, then bisection; (found, t)."""
    h_min, h_max = float(ground.height_m.min()), float(ground.height_m.max())
    dz = d[:, 2]
    with np.errstate(divide="ignore"):
        t_enter = np.where(dz < 0, (h_max - origin[2]) / dz, 0.0)
    t_enter = np.maximum(t_enter, 0.0)
    t_stop = t_end.copy()
    with np.errstate(divide="ignore"):
        t_stop = np.where(dz < 0, np.minimum(t_stop, (h_min - origin[2]) / dz + step_m), t_stop)
        t_stop = np.where(dz > 0, np.minimum(t_stop, (h_max - origin[2]) / dz + step_m), t_stop)
    n_steps = int(np.ceil(np.max(np.maximum(t_stop - t_enter, 0.0)) / step_m)) + 1
    t = t_enter[:, None] + step_m * np.arange(n_steps)[None, :]
    t = np.minimum(t, t_stop[:, None])
    x = origin[0] + t * d[:, 0, None]
    y = origin[1] + t * d[:, 1, None]
    z = origin[2] + t * d[:, 2, None]
    height, inside = _bilinear(ground, x, y)
    below = (z <= height) & inside
    first = np.argmax(below, axis=1)
    found = below[np.arange(len(first)), first]
    k = np.where(found, first, 0)
    hi = t[np.arange(len(k)), k]
    lo = np.where(k > 0, t[np.arange(len(k)), np.maximum(k - 1, 0)], t_enter)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        g, _inside = _bilinear(ground, origin[0] + mid * d[:, 0], origin[1] + mid * d[:, 1])
        under = origin[2] + mid * d[:, 2] <= g
        hi, lo = np.where(under, mid, hi), np.where(under, lo, mid)
    return found, hi


def reference_ranges(scene: Scene, world_from_sensor: np.ndarray, config: LidarConfig,
                     occluders: np.ndarray | None = None, step_m: float = 0.1,
                     chunk: int = 4096) -> np.ndarray:
    """Noise-free range per ray in firing order (NaN: no return), pure numpy, every object per ray."""
    rotation, origin = world_from_sensor[:3, :3], world_from_sensor[:3, 3]
    d = _ray_directions(config, rotation)
    n = len(d)
    best = np.full(n, np.inf)
    returns = np.zeros(n, dtype=bool)
    boxes = [(scene.boxes, True)] + ([(np.asarray(occluders, float), False)] if occluders is not None else [])
    _reference_boxes(boxes, origin, d, best, returns)
    _reference_cylinders(scene.cylinders, origin, d, best, returns)
    t_end = np.minimum(best, config.max_range_m)
    for start in range(0, n, chunk):
        rays = slice(start, min(start + chunk, n))
        found, hit = _reference_ground(scene.ground, origin, d[rays], t_end[rays], step_m)
        closer = found & (hit < best[rays])
        best[rays] = np.where(closer, hit, best[rays])
        returns[rays] = returns[rays] | closer
    ok = returns & (best >= config.min_range_m) & (best <= config.max_range_m)
    return np.where(ok, best, np.nan)


def numba_ranges(points: np.ndarray, config: LidarConfig) -> np.ndarray:
    """Per-ray range in firing order from a noise-free :func:`cast_sweep` result (NaN: no return)."""
    lasers = len(config.elevations_deg)
    cycle_s = 1.0 / (config.rate_hz * config.azimuth_steps)
    ring = points["ring"].astype(np.int64)
    cycle = np.floor((points["time"].astype(np.float64) - ring * 2.304e-6) / cycle_s + 0.5).astype(np.int64)
    out = np.full(config.rays_per_sweep, np.nan)
    out[cycle * lasers + ring] = np.sqrt(points["x"].astype(np.float64) ** 2 + points["y"] ** 2 + points["z"] ** 2)
    return out


def main() -> str:
    """Run the benchmark; return a Markdown section."""
    scene, world_from_base = demo_scene()
    occluder = ego_body_box(world_from_base, DEFAULT_RIG)
    poses = {name: world_from_base @ mount for name, mount in DEFAULT_RIG.mounts.items()}
    rng = np.random.default_rng(0)
    cast_sweep(scene, poses["front_left"], VLP16_HIRES, rng, occluder)  # compile / load the cache
    frames = 30
    counts = {name: 0 for name in poses}
    start, start_cpu = time.perf_counter(), time.process_time()
    for _ in range(frames):
        for name, pose in poses.items():
            counts[name] += len(cast_sweep(scene, pose, VLP16_HIRES, rng, occluder))
    numba_wall = (time.perf_counter() - start) / (frames * len(poses))
    numba_s = (time.process_time() - start_cpu) / (frames * len(poses))
    reference_runs = 2
    start, start_cpu = time.perf_counter(), time.process_time()
    for _ in range(reference_runs):
        reference = reference_ranges(scene, poses["front_left"], VLP16_HIRES, occluder)
    reference_wall = (time.perf_counter() - start) / reference_runs
    reference_s = (time.process_time() - start_cpu) / reference_runs

    exact = LidarConfig(range_noise_m=0.0, range_quantum_m=1e-6, dropout=0.0)
    ours = numba_ranges(cast_sweep(scene, poses["front_left"], exact, rng, occluder), exact)
    both = np.isfinite(ours) & np.isfinite(reference)
    agree_hit = float(np.mean(np.isfinite(ours) == np.isfinite(reference)))
    within_1cm = float(np.mean(np.abs(ours[both] - reference[both]) < 0.01))

    rays = VLP16_HIRES.rays_per_sweep
    rows = [
        ("numba caster", numba_s, numba_wall, rays / numba_s, 1.0 / numba_s),
        ("numpy reference", reference_s, reference_wall, rays / reference_s, 1.0 / reference_s),
    ]
    lines = [
        "## LiDAR ray caster (VLP-16 Hi-Res, one core)",
        "",
        f"Scene: 1201 x 1201 heightmap at 0.2 m, {len(scene.boxes)} boxes, {len(scene.cylinders)} cylinders, "
        f"ego body occluder; {rays:,} rays per sweep.",
        "",
        "Times are CPU time of this process (the machine is shared; wall time in brackets); rays/s and",
        "sweeps/s from CPU time.",
        "",
        "| caster | ms per sweep, CPU (wall) | rays/s | sweeps/s |",
        "|---|---:|---:|---:|",
        *[f"| {name} | {s * 1e3:.1f} ({w * 1e3:.1f}) | {r:,.0f} | {f:.1f} |" for name, s, w, r, f in rows],
        "",
        f"- speed-up numba / numpy: **{reference_s / numba_s:.0f}x**",
        f"- full three-sensor frame: **{3 * numba_s * 1e3:.1f} ms** (target <= 35 ms); "
        f"{1.0 / (3 * numba_s):.1f} frames/s of LiDAR alone",
        f"- returns per sweep (mean): " + ", ".join(f"{k} {v / frames:,.0f}" for k, v in counts.items()),
        f"- agreement with the reference (noise-free, front_left): same hit/no-hit on {100 * agree_hit:.2f} % "
        f"of rays; {100 * within_1cm:.2f} % of common returns within 1 cm",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(main())
