"""Synthetic scenes with exact truth, for tracker tests and benchmarks: world-frame paths
integrated from acceleration and yaw rate, a multi-lane road with platoons, and their EGO_STATES +
GROUND_TRUTH tables (no point clouds; the full simulator is :mod:`r3_ops.sim.simulate`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pyarrow as pa

from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH, LANE_COLUMNS
from r3_ops.sim.simulate import world_to_geodetic


def integrate_motion(n_frames: int, x0: float, y0: float, heading0: float, speed0: float,
                     acceleration: np.ndarray | float, yaw_rate: np.ndarray | float,
                     dt_s: float = 0.1, substeps: int = 100) -> dict[str, np.ndarray]:
    """A world-frame path sampled at ``n_frames`` frames, integrated numerically (``substeps`` Euler
    steps per frame) from per-frame acceleration (m/s^2) and yaw rate (rad/s, counter-clockwise).

    Returns arrays ``x``, ``y``, ``heading`` (rad, counter-clockwise from world x), ``v``, ``a``,
    ``omega``, one value per frame.
    """
    accel = np.broadcast_to(np.asarray(acceleration, float), (n_frames,))
    rate = np.broadcast_to(np.asarray(yaw_rate, float), (n_frames,))
    out = {k: np.empty(n_frames) for k in ("x", "y", "heading", "v", "a", "omega")}
    x, y, heading, v = float(x0), float(y0), float(heading0), float(speed0)
    h = dt_s / substeps
    for k in range(n_frames):
        out["x"][k], out["y"][k], out["heading"][k], out["v"][k] = x, y, heading, v
        out["a"][k], out["omega"][k] = accel[k], rate[k]
        for _ in range(substeps):   # midpoint rule
            hm = heading + 0.5 * h * rate[k]
            vm = v + 0.5 * h * accel[k]
            x += h * vm * np.cos(hm)
            y += h * vm * np.sin(hm)
            heading += h * rate[k]
            v += h * accel[k]
    return out


def scene_from_world(scenario: str, ego: Mapping[str, np.ndarray],
                     objects: Sequence[Mapping[str, np.ndarray | float | str]],
                     dt_s: float = 0.1) -> tuple[pa.Table, pa.Table]:
    """EGO_STATES and GROUND_TRUTH tables of a synthetic scene given world-frame paths.

    ``ego``: arrays ``x``, ``y``, ``heading``, ``v``, ``a``, ``omega`` per frame (as from
    :func:`integrate_motion`); ``objects``: one mapping per vehicle with the same arrays plus
    ``id`` and optionally ``frames`` (bool mask of the frames it exists in), ``l``, ``w``, ``h``
    (m), ``vehicle_class``, ``parked``. The ego has no lane sensor here (lanes NaN, has_lanes
    False); latitude/longitude as the simulator's (:func:`~r3_ops.sim.simulate.world_to_geodetic`).
    """
    n = len(ego["x"])
    frames = np.arange(1, n + 1, dtype=np.int32)
    geodetic = np.array([world_to_geodetic(float(x), float(y)) for x, y in zip(ego["x"], ego["y"])]
                        ).reshape(n, 2)
    ego_cols: dict[str, pa.Array | np.ndarray] = {
        "scenario": pa.array([scenario] * n, pa.string()),
        "frame": pa.array(frames, pa.int32()),
        "time_s": (frames - 1) * dt_s,
        "latitude_deg": geodetic[:, 0],
        "longitude_deg": geodetic[:, 1],
        "heading_rad": (np.pi / 2 - np.asarray(ego["heading"])) % (2 * np.pi),
        "speed_mps": np.asarray(ego["v"], float),
        "accel_lon_mps2": np.asarray(ego["a"], float),
        "accel_lat_mps2": np.asarray(ego["v"], float) * np.asarray(ego["omega"], float),
        "yaw_rate_rps": np.asarray(ego["omega"], float),
        **{c: np.full(n, np.nan) for c in LANE_COLUMNS},
        "lane_deviation_m": np.full(n, np.nan),
        "decision": pa.array(np.ones(n, np.int8), pa.int8()),
        "has_front_right": np.ones(n, bool), "has_rear": np.ones(n, bool),
        "has_lanes": np.zeros(n, bool), "complete": np.zeros(n, bool),
    }
    ego_states = pa.table(ego_cols, schema=EGO_STATES)
    parts = []
    cos_e, sin_e = np.cos(ego["heading"]), np.sin(ego["heading"])
    for obj in objects:
        mask = np.asarray(obj.get("frames", np.ones(n, bool)), bool)
        dx, dy = np.asarray(obj["x"]) - ego["x"], np.asarray(obj["y"]) - ego["y"]
        rel_x = cos_e * dx + sin_e * dy
        rel_y = -sin_e * dx + cos_e * dy
        theta = (np.asarray(obj["heading"]) - ego["heading"] + np.pi) % (2 * np.pi) - np.pi
        k = int(mask.sum())
        height = float(obj.get("h", 1.5))
        parts.append(pa.table({
            "scenario": pa.array([scenario] * k, pa.string()),
            "frame": pa.array(frames[mask], pa.int32()),
            "id": pa.array(np.full(k, int(obj["id"])), pa.int64()),
            "vehicle_class": pa.array([str(obj.get("vehicle_class", "car"))] * k, pa.string()),
            "parked": pa.array(np.full(k, bool(obj.get("parked", False)))),
            "x": rel_x[mask], "y": rel_y[mask], "z": np.full(k, height / 2), "theta": theta[mask],
            "v": np.asarray(obj["v"], float)[mask], "ax": np.asarray(obj["a"], float)[mask],
            "omega": np.asarray(obj["omega"], float)[mask],
            "l": np.full(k, float(obj.get("l", 4.5))), "w": np.full(k, float(obj.get("w", 1.8))),
            "h": np.full(k, height),
        }, schema=GROUND_TRUTH))
    truth = pa.concat_tables(parts).sort_by([("frame", "ascending"), ("id", "ascending")]) \
        if parts else GROUND_TRUTH.empty_table()
    return ego_states, truth


def synthetic_traffic(scenario: str, n_frames: int = 600, seed: int = 0, dt_s: float = 0.1,
                      mean_gap_m: float = 30.0) -> tuple[pa.Table, pa.Table]:
    """EGO_STATES and GROUND_TRUTH of a synthetic multi-lane road with known truth.

    A gently curving road (curvature 0.004 sin(s / 150 m) 1/m): the ego in lane 0 at about
    12 m/s; platoons in the lanes at -3.5 and +3.5 m and oncoming platoons at +7 and +10.5 m, each
    lane with its own smoothly varying speed (vehicles of a lane share it, so they never overlap,
    gaps ``mean_gap_m`` +- 40 %); vehicles ahead of and behind the ego in its lane; parked cars on
    the right shoulder (-6.5 m). Speeds, accelerations and yaw rates over ground are exact (from
    the curvature and the speed profiles), not differentiated from positions.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) * dt_s
    step = 0.05
    grid = np.arange(-3000.0, 6000.0, step)
    curvature = 0.004 * np.sin(grid / 150.0)
    curvature_rate = 0.004 / 150.0 * np.cos(grid / 150.0)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * step)])
    heading -= np.interp(0.0, grid, heading)
    cx = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1]))
                                          * step)])
    cy = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1]))
                                          * step)])
    cx -= np.interp(0.0, grid, cx)
    cy -= np.interp(0.0, grid, cy)

    def profile(v0: float, amplitude: float, period: float, phase: float, s0: float, sign: float):
        w = 2 * np.pi / period
        s = s0 + sign * (v0 * t - amplitude / w * (np.cos(w * t + phase) - np.cos(phase)))
        s_dot = sign * (v0 + amplitude * np.sin(w * t + phase))
        s_ddot = sign * amplitude * w * np.cos(w * t + phase)
        return s, s_dot, s_ddot

    def vehicle(s, s_dot, s_ddot, offset: float, sign: float) -> dict[str, np.ndarray]:
        k = np.interp(s, grid, curvature)
        k_rate = np.interp(s, grid, curvature_rate)
        psi = np.interp(s, grid, heading)
        normal = psi + np.pi / 2
        return {"x": np.interp(s, grid, cx) + offset * np.cos(normal),
                "y": np.interp(s, grid, cy) + offset * np.sin(normal),
                "heading": psi + (np.pi if sign < 0 else 0.0),
                "v": sign * s_dot * (1 - k * offset),
                "a": sign * (s_ddot * (1 - k * offset) - s_dot ** 2 * k_rate * offset),
                "omega": k * s_dot}

    ego_profile = (12.0, 1.5, rng.uniform(15, 30), rng.uniform(0, 2 * np.pi))
    ego = vehicle(*profile(*ego_profile, 0.0, 1.0), 0.0, 1.0)
    objects: list[dict] = []

    def platoon(offset: float, sign: float, speed: tuple, span: tuple[float, float],
                parked: bool = False) -> None:
        position = span[0] + rng.uniform(0, mean_gap_m)
        while position < span[1]:
            if not (offset == 0.0 and abs(position) < 15.0):       # keep clear of the ego
                length = rng.uniform(4.2, 5.2)
                size = {"l": length, "w": rng.uniform(1.7, 2.0), "h": rng.uniform(1.4, 1.9)}
                motion = vehicle(*profile(*speed, position, sign), offset, sign)
                objects.append({**motion, **size, "id": len(objects), "parked": parked,
                                "vehicle_class": "truck" if length > 5.1 else "car"})
            position += mean_gap_m * rng.uniform(0.6, 1.4)

    platoon(0.0, 1.0, ego_profile, (-80.0, 150.0))
    for offset in (-3.5, 3.5):
        speed = (rng.uniform(9, 16), rng.uniform(0.5, 2.0), rng.uniform(10, 30),
                 rng.uniform(0, 2 * np.pi))
        platoon(offset, 1.0, speed, (-300.0, 600.0))
    for offset in (7.0, 10.5):
        speed = (rng.uniform(9, 15), rng.uniform(0.5, 2.0), rng.uniform(10, 30),
                 rng.uniform(0, 2 * np.pi))
        platoon(offset, -1.0, speed, (0.0, 12.0 * n_frames * dt_s + 900.0))
    platoon(-6.5, 1.0, (0.0, 0.0, 10.0, 0.0), (0.0, 12.0 * n_frames * dt_s + 60.0), parked=True)
    return scene_from_world(scenario, ego, objects, dt_s)
