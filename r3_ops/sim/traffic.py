"""Traffic: IDM car following and MOBIL lane changes on the routes of a road network.

Every vehicle moves along its route in path coordinates (s along, d left of the route's reference
line). Longitudinal motion: the Intelligent Driver Model (Treiber et al. 2000) towards the nearest
vehicle ahead in the vehicle's corridor (found geometrically, so vehicles on different routes
sharing a street, and the ego, are seen) or a red/amber traffic light's stop line. Lateral motion:
MOBIL lane changes (Kesting et al. 2007) evaluated once per ``lane_change_interval_s``, executed as a
quintic lateral profile over ``lane_change_duration_s``. Scripted vehicles (abnormal situations) take
accelerations and lateral manoeuvres from the behaviour instead.

Vehicles far from the ego are recycled: they reappear out of sensor range on a route near the ego,
so traffic density stays constant around the ego on long scenarios.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from r3_ops.sim.roads import RoadNetwork, Route
from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.sim.vehicles import HEAVY_CLASSES, draw_size
from r3_ops.config.sim import TRAFFIC, TrafficConfig


def quintic(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth step 10u^3 - 15u^4 + 6u^5 on [0, 1] and its derivative d/du."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


def idm_acceleration(v: np.ndarray, v_desired: np.ndarray, gap_m: np.ndarray, leader_v: np.ndarray,
                     config: TrafficConfig = TRAFFIC) -> np.ndarray:
    """IDM acceleration (m/s^2) for speeds v, desired speeds, bumper gaps (inf: free road) and
    leader speeds (m/s), clipped to [-max_decel, max_accel]."""
    a, b = config.max_accel_mps2, config.comfortable_decel_mps2
    free = 1.0 - (np.maximum(v, 0.0) / np.maximum(v_desired, 0.1)) ** config.accel_exponent
    dv = v - leader_v
    s_star = config.min_gap_m + np.maximum(0.0, v * config.time_headway_s + v * dv / (2 * math.sqrt(a * b)))
    gap = np.maximum(gap_m, 0.1)
    interact = np.where(np.isfinite(gap_m), (s_star / gap) ** 2, 0.0)
    return np.clip(a * (free - interact), -config.max_decel_mps2, a)


@dataclass
class Actor:
    """Pose and motion of one vehicle outside the traffic arrays (the ego), world frame."""

    x: float
    y: float
    yaw: float
    v: float
    length: float
    width: float
    centre_offset_m: float = 0.0
    """Distance from the reference point (the ego's rear axle) forward to the box centre, m."""


class Traffic:
    """The state of all traffic vehicles (arrays, one entry per vehicle)."""

    def __init__(self, network: RoadNetwork, config: TrafficConfig = TRAFFIC) -> None:
        self.network = network
        self.config = config
        self.route_names = list(network.routes)
        self.routes: list[Route] = [network.routes[n] for n in self.route_names]
        self._stop_s = [np.array([sl[0] for sl in r.stop_lines]) for r in self.routes]
        self._stop_k = [np.array([sl[1] for sl in r.stop_lines], dtype=int) for r in self.routes]
        self._stop_axis = [np.array([sl[2] for sl in r.stop_lines], dtype=int) for r in self.routes]
        n = 0
        self.route = np.zeros(n, int)
        self.s = np.zeros(n)
        self.d_from = np.zeros(n)
        self.d_to = np.zeros(n)
        self.lc_start = np.zeros(n)
        self.lc_duration = np.ones(n)
        self.lane = np.zeros(n, int)
        self.v = np.zeros(n)
        self.a = np.zeros(n)
        self.v_desired = np.zeros(n)
        self.length = np.zeros(n)
        self.width = np.zeros(n)
        self.height = np.zeros(n)
        self.vehicle_class = np.zeros(n, int)
        self.ids = np.zeros(n, np.int64)
        self.scripted = np.zeros(n, bool)
        self.obeys_lights = np.ones(n, bool)
        self.next_mobil = np.zeros(n)
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.yaw = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.d = np.zeros(n)
        self.spawn_routes: dict[str, float] = {}
        self.class_mix = np.asarray(config.class_mix, dtype=np.float64)
        """Probabilities of the VEHICLE_CLASSES for new vehicles (a behaviour may change them)."""
        if self.class_mix.shape != (len(VEHICLE_CLASSES),) or not np.isclose(self.class_mix.sum(), 1.0):
            raise ValueError(f"TrafficConfig.class_mix: {len(VEHICLE_CLASSES)} probabilities summing to 1 "
                             f"({', '.join(VEHICLE_CLASSES)}), got {config.class_mix}")
        self._next_id = 1
        self.time_s = 0.0

    # ---- construction -------------------------------------------------------------------
    def add(self, route: str, s: float, lane: int | None = None, v: float = 0.0, v_desired: float = 10.0,
            vehicle_class: str | None = None, rng: np.random.Generator | None = None, d: float | None = None,
            scripted: bool = False) -> int:
        """Add one vehicle; returns its index. ``d`` overrides the lane centre offset (m)."""
        ri = self.route_names.index(route)
        r = self.routes[ri]
        rng = rng if rng is not None else np.random.default_rng(0)
        if vehicle_class is None:
            vehicle_class = self._draw_class(rng)
        lane = int(rng.integers(len(r.lane_centres))) if lane is None else lane
        dd = float(r.lane_centres[lane]) if d is None else d
        l, w, h = draw_size(vehicle_class, rng)
        if vehicle_class in HEAVY_CLASSES:
            v_desired = min(v_desired, 24.0)
        vals = dict(route=ri, s=s, d_from=dd, d_to=dd, lc_start=-1e9, lc_duration=1.0, lane=lane, v=v, a=0.0,
                    v_desired=v_desired, length=l, width=w, height=h,
                    vehicle_class=VEHICLE_CLASSES.index(vehicle_class), ids=self._next_id, scripted=scripted,
                    obeys_lights=True, next_mobil=self.time_s + rng.uniform(0, self.config.lane_change_interval_s),
                    x=0.0, y=0.0, yaw=0.0, yaw_rate=0.0, d=dd)
        for name, value in vals.items():
            arr = getattr(self, name)
            setattr(self, name, np.append(arr, np.asarray(value, dtype=arr.dtype)))
        self._next_id += 1
        self._update_poses(0.0)
        self.yaw_rate[-1] = 0.0
        return len(self.s) - 1

    def _draw_class(self, rng: np.random.Generator) -> str:
        return VEHICLE_CLASSES[int(rng.choice(len(VEHICLE_CLASSES), p=self.class_mix))]

    def populate(self, densities: dict[str, float], ego: Actor, rng: np.random.Generator,
                 speed_range_mps: tuple[float, float], exclude_m: float = 25.0) -> None:
        """Fill routes with traffic around the ego: ``densities`` = vehicles per km per lane within
        the recycle distance; no vehicle within ``exclude_m`` of the ego."""
        self.spawn_routes = dict(densities)
        self._speed_range = speed_range_mps
        R = self.config.recycle_distance_m
        for name, per_km in densities.items():
            r = self.network.routes[name]
            s_e, _, _ = r.path.project(np.array([ego.x]), np.array([ego.y]))
            for lane in range(len(r.lane_centres)):
                span = 2 * R
                count = rng.poisson(per_km * span / 1000.0)
                for s in np.sort(rng.uniform(s_e[0] - R * 0.9, s_e[0] + R * 0.9, count)):
                    if not r.path.closed and not (5.0 < s < r.path.length - 5.0):
                        continue
                    px, py = r.path.point(s, r.lane_centres[lane])
                    if math.hypot(px - ego.x, py - ego.y) < exclude_m or not self._free(name, s, lane, 18.0):
                        continue
                    vd = rng.uniform(*speed_range_mps)
                    self.add(name, float(s), lane, v=vd * 0.9, v_desired=vd, rng=rng)

    def _free(self, route: str, s: float, lane: int, gap_m: float) -> bool:
        ri = self.route_names.index(route)
        same = (self.route == ri) & (self.lane == lane)
        ds = self.s[same] - s
        if self.routes[ri].path.closed:
            L = self.routes[ri].path.length
            ds = (ds + L / 2) % L - L / 2
        return bool(np.all(np.abs(ds) > gap_m))

    # ---- geometry -----------------------------------------------------------------------
    def _lateral(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        u = (t - self.lc_start) / self.lc_duration
        f, df = quintic(u)
        d = self.d_from + (self.d_to - self.d_from) * f
        d_rate = (self.d_to - self.d_from) * df / self.lc_duration * ((u > 0) & (u < 1))
        return d, d_rate

    def _update_poses(self, dt: float) -> None:
        d, d_rate = self._lateral(self.time_s)
        x = np.empty_like(self.s)
        y = np.empty_like(self.s)
        yaw = np.empty_like(self.s)
        for ri in np.unique(self.route):
            m = self.route == ri
            path = self.routes[ri].path
            px, py, h = path.pose(self.s[m])
            x[m] = px - d[m] * np.sin(h)
            y[m] = py + d[m] * np.cos(h)
            yaw[m] = h + np.arctan2(d_rate[m], np.maximum(self.v[m], 0.5))
        if dt > 0:
            self.yaw_rate = np.angle(np.exp(1j * (yaw - self.yaw))) / dt
        self.x, self.y, self.yaw, self.d = x, y, yaw, d

    def world_boxes(self, centre: tuple[float, float], radius_m: float = 140.0) -> np.ndarray:
        """(N, 7) boxes (cx, cy, z_bottom, l, w, h, yaw); z_bottom is the ground height for
        vehicles within ``radius_m`` of ``centre`` and 0 beyond (never rendered or reported)."""
        x, y, yaw = self.x, self.y, self.yaw
        z = np.zeros(len(x))
        near = np.hypot(x - centre[0], y - centre[1]) < radius_m
        if near.any():
            z[near] = self.network.ground_height(x[near], y[near])
        return np.column_stack([x, y, z, self.length, self.width, self.height, yaw])

    def leaders(self, ego: Actor, lateral_shift: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest vehicle ahead in each vehicle's corridor (the ego last).

        Returns (gap m, leader speed m/s, leader index (-1 none, N = ego), follower index) for
        rows 0..N-1 (traffic) and N (ego). ``lateral_shift`` (N+1,) shifts each row's corridor
        left by that many metres (to look into a neighbouring lane)."""
        n = len(self.s)
        cx = np.append(self.x, ego.x + ego.centre_offset_m * math.cos(ego.yaw))
        cy = np.append(self.y, ego.y + ego.centre_offset_m * math.sin(ego.yaw))
        yaw = np.append(self.yaw, ego.yaw)
        v = np.append(self.v, ego.v)
        length = np.append(self.length, ego.length)
        width = np.append(self.width, ego.width)
        kappa = np.zeros(n + 1)
        for ri in np.unique(self.route):
            m = np.nonzero(self.route == ri)[0]
            kappa[m] = self.routes[ri].path.curvature_at(self.s[m])
        c, s = np.cos(yaw), np.sin(yaw)
        dx = cx[None, :] - cx[:, None]
        dy = cy[None, :] - cy[:, None]
        rel_x = dx * c[:, None] + dy * s[:, None]
        rel_y = -dx * s[:, None] + dy * c[:, None]
        rel_y = rel_y - 0.5 * kappa[:, None] * rel_x ** 2
        if lateral_shift is not None:
            rel_y = rel_y - lateral_shift[:, None]
        rel_yaw = yaw[None, :] - yaw[:, None]
        same_dir = np.cos(rel_yaw) > 0.3
        # the other vehicle's box projected on my axes (a turning vehicle's corner still blocks)
        cr, sr = np.abs(np.cos(rel_yaw)), np.abs(np.sin(rel_yaw))
        half_w = 0.5 * (sr * length[None, :] + cr * width[None, :])
        half_l = 0.5 * (cr * length[None, :] + sr * width[None, :])
        corridor = np.abs(rel_y) < 0.5 * width[:, None] + half_w + self.config.corridor_margin_m
        np.fill_diagonal(corridor, False)
        gap = rel_x - 0.5 * length[:, None] - half_l
        ahead = corridor & same_dir & (rel_x > 0) & (rel_x < 160.0)
        behind = corridor & same_dir & (rel_x < 0) & (rel_x > -120.0)
        g_ahead = np.where(ahead, gap, np.inf)
        lead = np.argmin(g_ahead, axis=1)
        lead_gap = g_ahead[np.arange(n + 1), lead]
        lead_v = v[lead] * np.cos(yaw[lead] - yaw)
        has = np.isfinite(lead_gap)
        lead = np.where(has, lead, -1)
        g_behind = np.where(behind, -rel_x, np.inf)
        follow = np.argmin(g_behind, axis=1)
        follow = np.where(np.isfinite(g_behind[np.arange(n + 1), follow]), follow, -1)
        return lead_gap, np.where(has, lead_v, 0.0), lead, follow

    def stop_line_gaps(self, t: float) -> np.ndarray:
        """Gap (m) from each vehicle's front to the next stop line whose light it must stop at
        (red, or amber when it can still stop comfortably); inf when none."""
        out = np.full(len(self.s), np.inf)
        net = self.network
        cfg = net.config
        green = cfg.light_cycle_s / 2 - cfg.amber_s - cfg.all_red_s
        for ri in np.unique(self.route):
            stops = self._stop_s[ri]
            if not len(stops):
                continue
            idx = np.nonzero((self.route == ri) & self.obeys_lights)[0]
            if not len(idx):
                continue
            route = self.routes[ri]
            front = self.s[idx] + 0.5 * self.length[idx]
            ds = stops[None, :] - front[:, None]
            if route.path.closed:
                ds = np.mod(ds + 2.0, route.path.length) - 2.0
            ds = np.where((ds > -1.0) & (ds < 120.0), ds, np.inf)
            j = np.argmin(ds, axis=1)
            dist = ds[np.arange(len(idx)), j]
            k, axis = self._stop_k[ri][j], self._stop_axis[ri][j]
            local = (t + net.light_phase_s[k] + axis * cfg.light_cycle_s / 2) % cfg.light_cycle_s
            red = local >= green + cfg.amber_s
            amber = (local >= green) & ~red
            stop = np.isfinite(dist) & (red | (amber & (dist > self.v[idx] ** 2 / 6.0)))
            out[idx[stop]] = np.maximum(dist[stop], 0.0)
        return out

    # ---- step ---------------------------------------------------------------------------
    def step(self, dt: float, ego: Actor, rng: np.random.Generator,
             accel_override: np.ndarray | None = None) -> None:
        """Advance all vehicles by ``dt`` s. ``accel_override`` (N,): NaN = IDM, else m/s^2."""
        n = len(self.s)
        t = self.time_s
        if n:
            gap, lead_v, _, _ = self.leaders(ego)
            gap, lead_v = gap[:n], lead_v[:n]
            light_gap = self.stop_line_gaps(t)
            use_light = light_gap < gap
            gap = np.where(use_light, light_gap, gap)
            lead_v = np.where(use_light, 0.0, lead_v)
            acc = idm_acceleration(self.v, self._curve_speed(), gap, lead_v, self.config)
            if accel_override is not None:
                acc = np.where(np.isnan(accel_override), acc, accel_override)
            acc = np.where(self.scripted & (accel_override is None), 0.0, acc)
            self.a = acc
            v_new = np.maximum(self.v + acc * dt, 0.0)
            self.s = self.s + 0.5 * (self.v + v_new) * dt
            self.a = (v_new - self.v) / dt
            self.v = v_new
            if int(round(t * 10)) % 5 == 0:  # MOBIL evaluations twice a second (each vehicle once per interval)
                self._mobil(ego, t)
        self.time_s = t + dt
        if n:
            self._update_poses(dt)
        self._recycle(ego, rng)

    def _curve_speed(self) -> np.ndarray:
        """Desired speeds limited by the curvature ahead (lateral acceleration <= curve_accel)."""
        kappa = np.zeros(len(self.s))
        ahead = np.array([0.0, 10.0, 20.0, 30.0])
        for ri in np.unique(self.route):
            m = np.nonzero(self.route == ri)[0]
            k = self.routes[ri].path.curvature_at(self.s[m, None] + ahead[None, :])
            kappa[m] = np.max(np.abs(k), axis=1)
        return np.minimum(self.v_desired, np.sqrt(self.config.curve_accel_mps2 / np.maximum(kappa, 1e-5)))

    def set_lateral(self, i: int, d_to: float, duration_s: float) -> None:
        """Start a lateral manoeuvre of vehicle ``i`` to offset ``d_to`` (m) over ``duration_s``."""
        d, _ = self._lateral(self.time_s)
        self.d_from[i] = d[i]
        self.d_to[i] = d_to
        self.lc_start[i] = self.time_s
        self.lc_duration[i] = max(duration_s, 0.1)

    def _mobil(self, ego: Actor, t: float) -> None:
        cfg = self.config
        due = np.nonzero((self.next_mobil <= t) & ~self.scripted)[0]
        if not len(due):
            return
        self.next_mobil[due] = t + cfg.lane_change_interval_s
        n = len(self.s)
        changing = (t - self.lc_start) < self.lc_duration
        gap0, lv0, _, _ = self.leaders(ego)
        a_old = idm_acceleration(self.v, self.v_desired, gap0[:n], lv0[:n], cfg)
        for direction in (+1, -1):  # +1 = left (higher lane index), -1 = right
            cand = [i for i in due if not changing[i]
                    and 0 <= self.lane[i] + direction < len(self.routes[self.route[i]].lane_centres)]
            if not cand:
                continue
            shift = np.zeros(n + 1)
            for i in cand:
                lanes = self.routes[self.route[i]].lane_centres
                shift[i] = lanes[self.lane[i] + direction] - self.d[i]
            gap, lv, lead, follow = self.leaders(ego, shift)
            for i in cand:
                a_new = idm_acceleration(self.v[i:i + 1], self.v_desired[i:i + 1], gap[i:i + 1], lv[i:i + 1], cfg)[0]
                f = follow[i]
                gain_f = 0.0
                if f >= 0:
                    fv = self.v[f] if f < n else ego.v
                    fvd = self.v_desired[f] if f < n else ego.v
                    lead_len = self.length[i]
                    fl = self.length[f] if f < n else ego.length
                    fx = self.x[f] if f < n else ego.x
                    fy = self.y[f] if f < n else ego.y
                    gap_f = math.hypot(self.x[i] - fx, self.y[i] - fy) - 0.5 * (lead_len + fl)
                    a_f_new = idm_acceleration(np.array([fv]), np.array([fvd]), np.array([gap_f]),
                                               np.array([self.v[i]]), cfg)[0]
                    if a_f_new < -cfg.safe_decel_mps2 or gap_f < 2.0:
                        continue
                    a_f_old = a_old[f] if f < n else 0.0
                    gain_f = a_f_new - a_f_old
                if gap[i] < 3.0 + 0.5 * self.v[i]:
                    continue
                bias = cfg.keep_right_bias_mps2 * (-direction)
                incentive = a_new - a_old[i] + cfg.politeness * gain_f + bias
                if incentive > cfg.lane_change_threshold_mps2:
                    lanes = self.routes[self.route[i]].lane_centres
                    self.lane[i] += direction
                    self.set_lateral(i, float(lanes[self.lane[i]]), cfg.lane_change_duration_s)
                    changing[i] = True

    def _recycle(self, ego: Actor, rng: np.random.Generator) -> None:
        if not self.spawn_routes:
            return
        cfg = self.config
        far = np.hypot(self.x - ego.x, self.y - ego.y) > cfg.recycle_distance_m
        for ri, route in enumerate(self.routes):  # vehicles at the end of an open route
            if not route.path.closed:
                far |= (self.route == ri) & (self.s > route.path.length - 5.0)
        for i in np.nonzero(far & ~self.scripted)[0]:
            names = list(self.spawn_routes)
            weights = np.array([self.spawn_routes[k] for k in names], dtype=float)
            name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
            r = self.network.routes[name]
            s_e, _, dist = r.path.project(np.array([ego.x]), np.array([ego.y]))
            if dist[0] > cfg.recycle_distance_m:
                continue
            heading = float(r.path.pose(s_e[0])[2])
            same_dir = math.cos(heading - ego.yaw) > 0.3
            vd = rng.uniform(*self._speed_range)
            if same_dir:
                sign = 1.0 if vd < ego.v else -1.0
            elif math.cos(heading - ego.yaw) < -0.3:
                sign = -1.0
            else:
                sign = float(rng.choice([-1.0, 1.0]))
            s = float(s_e[0] + sign * rng.uniform(*cfg.spawn_distance_m))
            if not r.path.closed and not (5.0 < s < r.path.length - 5.0):
                continue
            lane = int(rng.integers(len(r.lane_centres)))
            px, py = r.path.point(s, r.lane_centres[lane])
            if math.hypot(px - ego.x, py - ego.y) < cfg.spawn_distance_m[0] * 0.9 or not self._free(name, s, lane, 25.0):
                continue
            cls = self._draw_class(rng)
            l, w, hh = draw_size(cls, rng)
            self.route[i] = self.route_names.index(name)
            self.s[i] = s
            self.lane[i] = lane
            self.d_from[i] = self.d_to[i] = r.lane_centres[lane]
            self.lc_start[i] = -1e9
            self.v_desired[i] = min(vd, 24.0) if cls in HEAVY_CLASSES else vd
            self.v[i] = self.v_desired[i] * 0.9
            self.a[i] = 0.0
            self.length[i], self.width[i], self.height[i] = l, w, hh
            self.vehicle_class[i] = VEHICLE_CLASSES.index(cls)
            self.ids[i] = self._next_id
            self._next_id += 1
            x, y, yaw = r.path.pose(s)
            d = r.lane_centres[lane]
            self.x[i], self.y[i], self.yaw[i] = x - d * math.sin(yaw), y + d * math.cos(yaw), yaw
            self.yaw_rate[i] = 0.0
