"""The simulated world's dynamics: the ego vehicle (kinematic bicycle), traffic, a behaviour.

The ego is integrated at the INS rate (50 Hz) as a kinematic bicycle: path-following steering
(route curvature feed-forward, heading and lateral-offset feedback towards the behaviour's lateral
target, first-order steering lag), plus an optional yaw-rate perturbation; longitudinal acceleration follows the behaviour's command with a
first-order lag. Traffic advances at the frame rate (10 Hz). :class:`World` couples them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from r3_ops.sim.roads import RoadNetwork, Route
from r3_ops.sim.traffic import Actor, Traffic
from r3_ops.config.sim import EGO, EgoConfig

DECISION_KEEP_LANE, DECISION_CHANGE_LEFT, DECISION_CHANGE_RIGHT, DECISION_STOP = 1, 2, 3, 4
"""Driver decision codes (the release's opaque 1..4; this simulator's meaning)."""


@dataclass
class Command:
    """What a behaviour asks of the ego for one control step."""

    accel_mps2: float
    """Longitudinal acceleration command, m/s^2."""
    lateral_m: float
    """Lateral target offset on the route (d, m, positive left)."""
    decision: int = DECISION_KEEP_LANE
    extra_yaw_rate_rps: float = 0.0
    """Yaw-rate perturbation added to the steering (weaving), rad/s."""
    lookahead_s: float = 1.0
    """Steering look-ahead time, s: the length scale of the lateral feedback (the distance is
    clipped to 4..35 m); shorter = more aggressive."""
    steer_lag_s: float = 0.25
    accel_lag_s: float = 0.3


@dataclass
class EgoState:
    """Ego state in the world frame (rear-axle reference point)."""

    x: float
    y: float
    yaw: float
    v: float
    a: float = 0.0
    yaw_rate: float = 0.0
    curvature: float = 0.0
    s: float = 0.0
    d: float = 0.0
    decision: int = DECISION_KEEP_LANE


def time_to_collision(rel_x: np.ndarray, rel_y: np.ndarray, rel_vx: np.ndarray, rel_vy: np.ndarray,
                      rel_yaw: np.ndarray, object_length: np.ndarray, object_width: np.ndarray,
                      ego_length: float, ego_width: float) -> np.ndarray:
    """Time (s) until object boxes moving at constant relative velocity touch the ego's box.

    ``rel_*``: object box centre position (m) and velocity (m/s) relative to the ego's body
    centre, in the ego frame, and its heading relative to the ego (rad). Both boxes translate
    without rotating; exact separating-axis test on the four box axes. 0 when already
    overlapping, inf when never (or only in the past).
    """
    rel_x, rel_y, rel_vx, rel_vy, rel_yaw = (np.asarray(a, dtype=np.float64) for a in
                                             (rel_x, rel_y, rel_vx, rel_vy, rel_yaw))
    hl_o, hw_o = 0.5 * np.asarray(object_length), 0.5 * np.asarray(object_width)
    c, s = np.abs(np.cos(rel_yaw)), np.abs(np.sin(rel_yaw))
    t_in = np.full(rel_x.shape, -np.inf)
    t_out = np.full(rel_x.shape, np.inf)
    axes = [(np.ones_like(rel_x), np.zeros_like(rel_x), 0.5 * ego_length + hl_o * c + hw_o * s),
            (np.zeros_like(rel_x), np.ones_like(rel_x), 0.5 * ego_width + hl_o * s + hw_o * c),
            (np.cos(rel_yaw), np.sin(rel_yaw), hl_o + 0.5 * ego_length * c + 0.5 * ego_width * s),
            (-np.sin(rel_yaw), np.cos(rel_yaw), hw_o + 0.5 * ego_length * s + 0.5 * ego_width * c)]
    for nx, ny, reach in axes:
        p = rel_x * nx + rel_y * ny
        v = rel_vx * nx + rel_vy * ny
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-reach - p) / v
            t2 = (reach - p) / v
        still = np.abs(v) < 1e-9
        inside = np.abs(p) < reach
        lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        t_in = np.maximum(t_in, lo)
        t_out = np.minimum(t_out, hi)
    hit = (t_in <= t_out) & (t_out > 0)
    return np.where(hit, np.maximum(t_in, 0.0), np.inf)


def _ctrv(x, y, heading, v, yaw_rate, tau):
    """Constant turn rate and velocity prediction of positions and headings at times ``tau``."""
    h1 = heading + yaw_rate * tau
    small = np.abs(yaw_rate) < 1e-4
    w = np.where(small, 1.0, yaw_rate)
    x1 = np.where(small, x + v * tau * np.cos(heading), x + v / w * (np.sin(h1) - np.sin(heading)))
    y1 = np.where(small, y + v * tau * np.sin(heading), y - v / w * (np.cos(h1) - np.cos(heading)))
    return x1, y1, h1


def predicted_time_to_collision(x: np.ndarray, y: np.ndarray, theta: np.ndarray, v: np.ndarray,
                                yaw_rate: np.ndarray, length: np.ndarray, width: np.ndarray,
                                ego_speed: np.ndarray, ego_yaw_rate: np.ndarray,
                                ego_config: EgoConfig = EGO, horizon_s: float = 5.0,
                                step_s: float = 0.05) -> np.ndarray:
    """Time (s) until an object's box first overlaps the ego's, both predicted with constant turn
    rate and velocity (CTRV), so vehicles following a curve (roundabouts, turns) are not mistaken
    for conflicts. Inputs per object row, in base_link at the current instant: box centre (m),
    heading relative to the ego (rad), speed over ground (m/s), yaw rate (rad/s), box size (m);
    the ego's speed and yaw rate per row. inf when no overlap within ``horizon_s``.
    """
    x, y, theta, v, yaw_rate, length, width, ego_speed, ego_yaw_rate = (
        np.asarray(a, dtype=np.float64)[:, None] for a in
        (x, y, theta, v, yaw_rate, length, width, ego_speed, ego_yaw_rate))
    tau = np.arange(0.0, horizon_s + 1e-9, step_s)[None, :]
    ox, oy, oh = _ctrv(x, y, theta, v, yaw_rate, tau)
    ex, ey, eh = _ctrv(np.zeros_like(x), np.zeros_like(x), np.zeros_like(x), ego_speed, ego_yaw_rate, tau)
    c_off = ego_config.centre_offset_m
    ex, ey = ex + c_off * np.cos(eh), ey + c_off * np.sin(eh)
    # separating axis test between the ego box (eh) and the object box (oh) at every tau
    dx, dy = ox - ex, oy - ey
    rel = oh - eh
    c, s = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    hl_e, hw_e = 0.5 * ego_config.length_m, 0.5 * ego_config.width_m
    hl_o, hw_o = 0.5 * length, 0.5 * width
    ce, se = np.cos(eh), np.sin(eh)
    co, so = np.cos(oh), np.sin(oh)
    overlap = (np.abs(dx * ce + dy * se) < hl_e + hl_o * c + hw_o * s)
    overlap &= np.abs(-dx * se + dy * ce) < hw_e + hl_o * s + hw_o * c
    overlap &= np.abs(dx * co + dy * so) < hl_o + hl_e * c + hw_e * s
    overlap &= np.abs(-dx * so + dy * co) < hw_o + hl_e * s + hw_e * c
    first = np.argmax(overlap, axis=1)
    return np.where(overlap.any(axis=1), tau[0, first], np.inf)


class World:
    """Road network + traffic + ego + behaviour, stepped frame by frame."""

    def __init__(self, network: RoadNetwork, route: str, ego: EgoState, rng: np.random.Generator,
                 duration_s: float, ego_config: EgoConfig = EGO) -> None:
        self.network = network
        self.route: Route = network.routes[route]
        self.ego = ego
        self.ego_config = ego_config
        self.rng = rng
        self.duration_s = duration_s
        self.traffic = Traffic(network)
        self.time_s = 0.0
        self.behaviour = None
        self.ego.s, self.ego.d = self.route.path.project_near(ego.x, ego.y, ego.s, 60.0)
        self._steer_curvature = 0.0
        self.hazards: list[int] = []
        """Traffic indices the behaviour watches (for its time-to-collision reactions)."""

    def set_route(self, route: str) -> None:
        """Switch the ego's route (re-projects the ego)."""
        self.route = self.network.routes[route]
        self.ego.s, self.ego.d = self.route.path.project(np.array([self.ego.x]), np.array([self.ego.y]))[:2]
        self.ego.s, self.ego.d = float(self.ego.s[0]), float(self.ego.d[0])

    def actor(self) -> Actor:
        """The ego as a traffic participant."""
        c = self.ego_config
        return Actor(self.ego.x, self.ego.y, self.ego.yaw, self.ego.v, c.length_m, c.width_m, c.centre_offset_m)

    def ego_ttc(self, indices: list[int] | np.ndarray) -> np.ndarray:
        """Time to collision (s) between the ego and the given traffic vehicles (now)."""
        idx = np.asarray(indices, dtype=int)
        if not len(idx):
            return np.zeros(0)
        e, c, tr = self.ego, self.ego_config, self.traffic
        cx = e.x + c.centre_offset_m * math.cos(e.yaw)
        cy = e.y + c.centre_offset_m * math.sin(e.yaw)
        dx, dy = tr.x[idx] - cx, tr.y[idx] - cy
        cs, sn = math.cos(e.yaw), math.sin(e.yaw)
        rx, ry = dx * cs + dy * sn, -dx * sn + dy * cs
        vx_w, vy_w = tr.v[idx] * np.cos(tr.yaw[idx]), tr.v[idx] * np.sin(tr.yaw[idx])
        rvx = vx_w * cs + vy_w * sn - e.v
        rvy = -vx_w * sn + vy_w * cs
        rel_yaw = tr.yaw[idx] - e.yaw
        return time_to_collision(rx, ry, rvx, rvy, rel_yaw, tr.length[idx], tr.width[idx], c.length_m, c.width_m)

    def ego_substep(self, dt: float, cmd: Command) -> None:
        """Advance the ego by ``dt`` s under ``cmd``."""
        e, c = self.ego, self.ego_config
        path = self.route.path
        look = float(np.clip(max(e.v, 3.0) * cmd.lookahead_s, 4.0, 35.0))
        # path-following law: curvature feed-forward plus heading and lateral feedback, critically
        # damped with the look-ahead distance as length scale
        _, _, ref_heading = path.pose(e.s)
        kappa_path = float(path.curvature_at(e.s + 0.3 * e.v))
        kappa_ref = kappa_path / max(1.0 - kappa_path * cmd.lateral_m, 0.2)  # curvature of the offset path
        heading_error = math.remainder(float(ref_heading) - e.yaw, 2 * math.pi)
        lateral_error = cmd.lateral_m - e.d
        target_curvature = kappa_ref + 2.0 * heading_error / look + lateral_error / look ** 2
        k = min(1.0, dt / max(cmd.steer_lag_s, dt))
        self._steer_curvature += k * (target_curvature - self._steer_curvature)
        yaw_rate = e.v * self._steer_curvature + cmd.extra_yaw_rate_rps
        limit = c.max_lateral_accel_mps2 / max(e.v, 0.5)
        yaw_rate = float(np.clip(yaw_rate, -limit, limit))
        a_cmd = float(np.clip(cmd.accel_mps2, -c.max_decel_mps2, c.max_accel_mps2))
        ka = min(1.0, dt / max(cmd.accel_lag_s, dt))
        a = e.a + ka * (a_cmd - e.a)
        v_new = e.v + a * dt
        if v_new < 0.0:
            v_new, a = 0.0, -e.v / dt
        dist = 0.5 * (e.v + v_new) * dt
        heading_mid = e.yaw + 0.5 * yaw_rate * dt
        e.x += dist * math.cos(heading_mid)
        e.y += dist * math.sin(heading_mid)
        e.yaw = math.remainder(e.yaw + yaw_rate * dt, 2 * math.pi)
        e.v, e.a, e.yaw_rate = v_new, a, yaw_rate
        e.curvature = self._steer_curvature
        e.decision = cmd.decision
        e.s, e.d = path.project_near(e.x, e.y, e.s + dist, 15.0)
        self.time_s += dt

    def ego_box_world(self) -> tuple[float, float]:
        """World position of the ego body centre."""
        c = self.ego_config.centre_offset_m
        return self.ego.x + c * math.cos(self.ego.yaw), self.ego.y + c * math.sin(self.ego.yaw)
