"""Ego behaviours: the expert driver and every abnormal situation of REFERENCE §4.

Each behaviour places the ego (and, for abnormal situations, the vehicles the situation needs) and
then drives it step by step; the abnormal motion comes out of the simulated dynamics (late
reactions triggered by the time to collision, abrupt unsignalled lane changes, yaw-rate weaving,
hard pedal inputs), not from labels. The timing is set so the critical moment falls inside the
scenario's duration, however short (the release's crossroad clips average under 3 s).

Behaviour -> release flags (road, hazards), and partition key ``fmtc/<road>/<hazards>``:

==========================  ==========  ======================================================
behaviour                   road        hazards
==========================  ==========  ======================================================
``rapid_acceleration``      straight    unstable_driving
``rapid_deceleration``      straight    unstable_driving
``weaving``                 straight    unstable_driving, failing_lane_keeping
``two_lanes``               straight    failing_lane_keeping (occupying two lanes)
``stopped_vehicle``         straight    near_collision
``oncoming_vehicle``        straight    near_collision
``u_turning_vehicle``       straight    near_collision
``lane_change_cut_in``      straight    dangerous_lane_changing, near_collision
``overtaking``              straight    dangerous_lane_changing, dangerous_overtaking, near_collision
``red_light``               crossroad   near_collision (ignores a red light, crossing traffic)
``right_of_way``            crossroad   near_collision (left turn across oncoming traffic)
``unstable_turning``        crossroad   unstable_driving
``turn_lane_departure``     crossroad   failing_lane_keeping
==========================  ==========  ======================================================

Driver decision codes: 1 keep lane, 2 change left, 3 change right, 4 stop. The expert signals a lane
change (code 2/3) ``signal_s`` before moving; abnormal lane changes switch the code as they move.
"""

from __future__ import annotations

import abc
import math

import numpy as np

from r3_ops.sim.roads import AMBER, RED, RoadNetwork, Route, path_from_segments
from r3_ops.sim.traffic import TRAFFIC, idm_acceleration, quintic
from r3_ops.sim.world import (DECISION_CHANGE_LEFT, DECISION_CHANGE_RIGHT, DECISION_KEEP_LANE,
                              DECISION_STOP, Command, EgoState, World)
from r3_ops.config.sim import EXPERT, NUISANCE, ExpertConfig, NuisanceConfig

BEHAVIOUR_FLAGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "rapid_acceleration": ("straight", ("unstable_driving",)),
    "rapid_deceleration": ("straight", ("unstable_driving",)),
    "weaving": ("straight", ("unstable_driving", "failing_lane_keeping")),
    "two_lanes": ("straight", ("failing_lane_keeping",)),
    "stopped_vehicle": ("straight", ("near_collision",)),
    "oncoming_vehicle": ("straight", ("near_collision",)),
    "u_turning_vehicle": ("straight", ("near_collision",)),
    "lane_change_cut_in": ("straight", ("dangerous_lane_changing", "near_collision")),
    "overtaking": ("straight", ("dangerous_lane_changing", "dangerous_overtaking", "near_collision")),
    "red_light": ("crossroad", ("near_collision",)),
    "right_of_way": ("crossroad", ("near_collision",)),
    "unstable_turning": ("crossroad", ("unstable_driving",)),
    "turn_lane_departure": ("crossroad", ("failing_lane_keeping",)),
}
"""Abnormal behaviour -> (road type, hazard flags)."""


HAZARD_ACTOR_BEHAVIOURS: frozenset[str] = frozenset({
    "stopped_vehicle", "oncoming_vehicle", "u_turning_vehicle", "lane_change_cut_in", "overtaking",
    "red_light", "right_of_way"})
"""Abnormal behaviours that add a vehicle for their hazard (the others add none)."""


def encounter_share() -> float:
    """Share of the release's FMTC abnormal frames whose behaviour adds a hazard vehicle (frames of
    each partition split evenly over its behaviours): the probability that an expert clip gets a
    benign encounter."""
    from r3_ops.sim.presets import BEHAVIOURS, PAPER_COUNTS

    total = with_actor = 0.0
    for key, behaviours in BEHAVIOURS.items():
        if key.startswith("fmtc/") and not key.endswith("/expert"):
            frames = PAPER_COUNTS[key][1]
            total += frames
            with_actor += frames * sum(b in HAZARD_ACTOR_BEHAVIOURS for b in behaviours) / len(behaviours)
    return with_actor / total


def _ego_on(route: Route, s: float, d: float, v: float) -> EgoState:
    x, y = route.path.point(s, d)
    _, _, yaw = route.path.pose(s)
    return EgoState(float(x), float(y), float(yaw), v, s=s, d=d)


def _stop_gap(world: World, front_s: float, v: float, t: float) -> float:
    """Gap (m) to the ego route's next stop line it must stop at (inf if none)."""
    route, net = world.route, world.network
    best = math.inf
    for s_line, k, axis in route.stop_lines:
        ds = s_line - front_s
        if route.path.closed:
            ds = (ds + 2.0) % route.path.length - 2.0
        if -1.0 < ds < 120.0 and ds < best:
            state = net.light_state(k, axis, t)
            if state == RED or (state == AMBER and ds > v * v / 5.0):
                best = max(ds, 0.0)
            else:
                best = math.inf if ds < best else best
                break
    return best


class Behaviour(abc.ABC):
    """Base class: places the ego, may add vehicles, then commands the ego each 50 Hz step."""

    name = "behaviour"
    kind = "fmtc"
    route = "main_east"

    def __init__(self, rng: np.random.Generator, duration_s: float) -> None:
        self.rng = rng
        self.T = duration_s

    def prepare(self, network: RoadNetwork) -> None:
        """Adjust the network before traffic exists (extra routes, light phases)."""

    @abc.abstractmethod
    def initial_state(self, network: RoadNetwork) -> EgoState:
        """The ego's state at t = 0."""

    def setup(self, world: World) -> None:
        """Add traffic and scripted vehicles."""

    @abc.abstractmethod
    def command(self, world: World, t: float) -> Command:
        """The ego's longitudinal and steering command at time ``t`` (s)."""

    def traffic_accel(self, world: World, t: float) -> np.ndarray | None:
        """Acceleration overrides for traffic (NaN = IDM), or None."""
        return None

    # shared helpers
    def _idm(self, world: World, v_desired: float, headway_s: float, obey_lights: bool = True,
             t: float = 0.0) -> tuple[float, float]:
        """IDM acceleration of the ego and the gap to its leader (m)."""
        tr = world.traffic
        cache = getattr(self, "_leader_cache", None)
        if cache is None or cache[0] != tr.time_s:
            gap, lv, _, _ = tr.leaders(world.actor())
            cache = (tr.time_s, float(gap[-1]), float(lv[-1]), world.ego.s)
            self._leader_cache = cache
        # the leader moved with the traffic step; the ego moved since: correct the gap
        g, v_lead = cache[1] - (world.ego.s - cache[3]), cache[2]
        if obey_lights:
            front = world.ego.s + world.ego_config.body_x_m[1]
            lg = _stop_gap(world, front, world.ego.v, t)
            if lg < g:
                g, v_lead = lg, 0.0
        cfg = TRAFFIC.__class__(time_headway_s=headway_s)
        return float(idm_acceleration(np.array([world.ego.v]), np.array([v_desired]), np.array([g]),
                                      np.array([v_lead]), cfg)[0]), g

    def _background(self, world: World, densities: dict[str, float] | None = None, speeds=None,
                    exclude_m: float | None = None) -> None:
        """Background traffic; FMTC scenarios (expert and abnormal alike) take :data:`NUISANCE`'s."""
        if self.kind == "fmtc":
            densities = {r: NUISANCE.fmtc_background_per_km_lane for r in NUISANCE.fmtc_routes}
            speeds, exclude_m = NUISANCE.speeds_mps, NUISANCE.exclude_m
        world.traffic.populate(densities, world.actor(), self.rng, speeds, exclude_m)


class Expert(Behaviour):
    """Smooth lane keeping, IDM gaps with a long headway, curve speed, lights, signalled MOBIL lane
    changes."""

    name = "expert"

    def __init__(self, rng, duration_s, kind: str, config: ExpertConfig = EXPERT) -> None:
        super().__init__(rng, duration_s)
        self.kind = kind
        self.config = config
        self.route = {"fmtc": "loop", "urban": "loop", "highway": "east"}[kind]
        self.v_desired = {"fmtc": rng.uniform(11.0, 13.5), "urban": rng.uniform(10.0, 13.0),
                          "highway": rng.uniform(24.0, 27.0)}[kind]
        self.lane_from = self.lane_to = 0.0
        self.lc_start = -1e9
        self.signal_start = -1e9
        self.next_eval = 2.0
        self.direction = 0

    def initial_state(self, network):
        route = network.routes[self.route]
        lane = int(self.rng.integers(len(route.lane_centres)))
        s = 400.0
        if route.path.closed:  # a random start on a straight stretch
            for _ in range(100):
                s = float(self.rng.uniform(0, route.path.length))
                if np.max(np.abs(route.path.curvature_at(s + np.linspace(-30.0, 60.0, 19)))) < 1e-3:
                    break
        d = float(route.lane_centres[lane])
        self.lane_from = self.lane_to = d
        return _ego_on(route, s, d, 0.7 * self.v_desired)

    def setup(self, world):
        densities = {"fmtc": {"loop": 9.0, "cross_north": 5.0, "cross_south": 5.0},
                     "urban": {"loop": 10.0, "x0_north": 5.0, "x0_south": 5.0, "y1_east": 5.0, "y1_west": 5.0,
                               "x1_north": 5.0, "x1_south": 5.0, "y0_east": 5.0, "y0_west": 5.0},
                     "highway": {"east": 9.0, "west": 9.0}}[self.kind]
        speeds = (22.0, 29.0) if self.kind == "highway" else (9.0, 13.9)
        if self.kind == "urban":  # no trucks on the tight urban corners
            world.traffic.class_mix = np.asarray(world.traffic.config.urban_class_mix, dtype=np.float64)
        self._background(world, densities, speeds, 30.0)
        if self.kind == "fmtc" and self.rng.random() < encounter_share():
            self._encounter(world)

    def _encounter(self, world):
        """A benign encounter, the counterpart of a hazard vehicle: a slower (or stopped) vehicle
        ahead in the ego's lane, which the expert follows with its usual gaps, or (as often as a
        hazard vehicle comes the other way) an oncoming vehicle keeping to its own lane."""
        e, n = world.ego, NUISANCE
        gap = self.rng.uniform(*n.encounter_gap_m) + world.ego_config.body_x_m[1]
        cls = "car" if self.rng.random() < 0.7 else "suv"
        if self.rng.random() < n.encounter_oncoming_share:
            east = math.cos(e.yaw) > 0
            other = "main_west" if east else "main_east"
            x = float(np.clip(e.x + (gap if east else -gap) * 2.0, -400.0, 400.0))
            v = self.rng.uniform(*n.speeds_mps)
            world.traffic.add(other, _lane_route_start(world.network, other, x), 1, v=v, v_desired=v,
                              rng=self.rng, vehicle_class=cls)
            return
        v = e.v * self.rng.uniform(*n.encounter_speed_ratio)
        s = e.s + gap
        if world.route.path.closed:
            s %= world.route.path.length
        world.traffic.add(self.route, s, world.route.nearest_lane(e.d), v=v, v_desired=max(v, 0.1),
                          rng=self.rng, vehicle_class=cls)

    def command(self, world, t):
        cfg, e, route = self.config, world.ego, world.route
        ahead = e.s + np.linspace(0.0, 12.0 + 4.0 * e.v, 16)
        kappa = float(np.max(np.abs(route.path.curvature_at(ahead))))
        v_des = min(self.v_desired, math.sqrt(cfg.comfortable_lateral_accel_mps2 / max(kappa, 1e-5)))
        a, gap = self._idm(world, v_des, cfg.time_headway_s, True, t)
        a = float(np.clip(a, -cfg.max_decel_mps2, cfg.max_accel_mps2))
        in_change = t < self.lc_start + cfg.lane_change_s
        signalling = self.signal_start <= t < self.lc_start
        if not in_change and not signalling and t >= self.next_eval:
            self.next_eval = t + 1.0
            self._consider_lane_change(world, t, kappa, a)
        # lateral plan previewed 1 s ahead (the steering needs about that to follow it)
        f, _ = quintic(np.array((t + 1.0 - self.lc_start) / cfg.lane_change_s))
        lateral = self.lane_from + (self.lane_to - self.lane_from) * float(f)
        decision = DECISION_KEEP_LANE
        if self.signal_start <= t < self.lc_start + cfg.lane_change_s:
            decision = DECISION_CHANGE_LEFT if self.direction > 0 else DECISION_CHANGE_RIGHT
        elif e.v < 0.3 and a <= 0.05:
            decision = DECISION_STOP
        return Command(a, lateral, decision, lookahead_s=0.8, steer_lag_s=0.25, accel_lag_s=0.4)

    def _consider_lane_change(self, world, t, kappa, a_now):
        cfg, route, e = self.config, world.route, world.ego
        if kappa > 0.004 or e.v < 5.0 or abs(e.d - self.lane_to) > 0.25:
            return
        front = e.s + world.ego_config.body_x_m[1]
        if any(0 < (sl[0] - front) % route.path.length < 80.0 for sl in route.stop_lines) if route.path.closed \
                else any(0 < sl[0] - front < 80.0 for sl in route.stop_lines):
            return
        lane = route.nearest_lane(self.lane_to)
        actor = world.actor()
        tr = world.traffic
        n = len(tr.s)
        for direction in (-1, 1):  # prefer the right lane
            if not 0 <= lane + direction < len(route.lane_centres):
                continue
            shift = np.zeros(n + 1)
            shift[-1] = route.lane_centres[lane + direction] - e.d
            gap, lv, _, follow = tr.leaders(actor, shift)
            a_new = float(idm_acceleration(np.array([e.v]), np.array([self.v_desired]), gap[-1:], lv[-1:],
                                           TRAFFIC.__class__(time_headway_s=cfg.time_headway_s))[0])
            if gap[-1] < 15.0 + e.v:
                continue
            f = follow[-1]
            if f >= 0:
                gap_f = math.hypot(tr.x[f] - e.x, tr.y[f] - e.y) - 0.5 * (tr.length[f] + world.ego_config.length_m)
                a_f = float(idm_acceleration(tr.v[f:f + 1], tr.v_desired[f:f + 1], np.array([gap_f]),
                                             np.array([e.v]))[0])
                if a_f < -cfg.safe_decel_mps2 or gap_f < 10.0:
                    continue
            bias = 0.3 if direction < 0 else -0.1
            if a_new - a_now + bias > cfg.lane_change_gain_mps2:
                self.direction = direction
                self.lane_from = self.lane_to
                self.lane_to = float(route.lane_centres[lane + direction])
                self.signal_start = t
                self.lc_start = t + cfg.signal_s
                return


# ---- abnormal behaviours -------------------------------------------------------------------

def _overrides(world: World, vehicles, accel: float) -> np.ndarray:
    """Traffic acceleration overrides (see :meth:`Behaviour.traffic_accel`): ``accel`` for the
    traffic vehicles ``vehicles`` (an index or a list of indices), NaN for the others."""
    acc = np.full(len(world.traffic.s), np.nan)
    acc[vehicles] = accel
    return acc


class Abnormal(Behaviour):
    """Shared state of the abnormal situations: a cruise speed, a lateral plan, reactions."""

    kind = "fmtc"
    route = "main_east"

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.x_start = rng.uniform(*NUISANCE.start_x_m)
        """Start of the straight-road situations on main_east (x, m)."""
        self.t_event = duration_s * rng.uniform(0.45, 0.62)
        """When the critical moment (or manoeuvre) happens, s."""
        self.reaction_ttc = rng.uniform(0.8, 1.4)
        """Time to collision at which the inattentive driver finally reacts, s."""
        self.reacted_at = math.inf
        self.lat = [(0.0, 0.0, 0.0, 1.0)]  # (t_start, d_from, d_to, duration)
        self.decision_until = -1.0
        self.decision_code = DECISION_KEEP_LANE

    preview_s = 0.4
    """The lateral plan is commanded this far ahead of time (steering delay), s."""

    def lateral(self, t: float) -> float:
        t0, d0, d1, dur = self.lat[-1]
        f, _ = quintic(np.array((t + self.preview_s - t0) / dur))
        return d0 + (d1 - d0) * float(f)

    def move_to(self, t: float, d_to: float, duration_s: float) -> None:
        self.lat.append((t, self.lateral(t), d_to, duration_s))

    def watch(self, world: World, t: float) -> bool:
        """True once the ego's time to collision with a hazard vehicle drops below the reaction
        threshold (the late reaction)."""
        if math.isfinite(self.reacted_at):
            return True
        if world.hazards and float(np.min(world.ego_ttc(world.hazards))) < self.reaction_ttc:
            self.reacted_at = t
            return True
        return False

    def decision(self, t: float) -> int:
        return self.decision_code if t < self.decision_until else DECISION_KEEP_LANE

    def _start_in_lane(self, network):
        """The ego at its start point on the route (``self.x_start``, m), centred in lane
        ``self.lane``, at ``self.v0``."""
        r = network.routes[self.route]
        return _ego_on(r, _lane_route_start(network, self.route, self.x_start), float(r.lane_centres[self.lane]), self.v0)


def _lane_route_start(network: RoadNetwork, route: str, x: float) -> float:
    path = network.routes[route].path
    s, _, _ = path.project(np.array([x]), np.array([0.0]))
    return float(s[0])


class RapidSpeedChange(Abnormal):
    """Rapid acceleration (or deceleration) bursts with no traffic reason."""

    def __init__(self, rng, duration_s, first: str):
        super().__init__(rng, duration_s)
        self.first = first
        self.lane = int(rng.integers(2))
        self.a_hi = rng.uniform(3.8, 5.5)
        self.a_lo = -rng.uniform(5.5, 8.0)
        self.v0 = rng.uniform(3.0, 6.0) if first == "accel" else rng.uniform(13.0, 17.0)

    def initial_state(self, network):
        return self._start_in_lane(network)

    def setup(self, world):
        self._background(world)

    def command(self, world, t):
        e = world.ego
        t1 = self.t_event - 0.25 * self.T
        phase_a = self.a_hi if self.first == "accel" else self.a_lo
        phase_b = self.a_lo if self.first == "accel" else self.a_hi
        if t < t1:
            a = 0.3
        elif e.v < 17.5 and phase_a > 0 and t < self.t_event or (phase_a < 0 and e.v > 3.0 and t < self.t_event):
            a = phase_a
        elif (phase_b < 0 and e.v > 2.0) or (phase_b > 0 and e.v < 17.5):
            a = phase_b
        else:
            a = 0.0
        r = world.route
        return Command(a, float(r.lane_centres[self.lane]), lookahead_s=1.0, accel_lag_s=0.12)


class Weaving(Abnormal):
    """High yaw rate weaving across the lane lines (yaw-rate oscillation on top of weak lane keeping)."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.amp = rng.uniform(0.5, 0.8)
        self.period = rng.uniform(2.2, 3.4)
        self.v0 = rng.uniform(8.0, 12.0)
        self.phase = rng.uniform(0, 2 * math.pi)
        self.lane = 0  # the outer lane: the weaving spans both lanes of its own carriageway

    def initial_state(self, network):
        return self._start_in_lane(network)

    def setup(self, world):
        self._background(world)

    def command(self, world, t):
        a, _ = self._idm(world, self.v0, 1.2, False)
        ramp = min(1.0, t / 0.6)
        w = 2 * math.pi / self.period
        r = world.route
        return Command(a, float(r.lane_centres[self.lane]), extra_yaw_rate_rps=ramp * self.amp * math.sin(w * t + self.phase),
                       lookahead_s=3.0, steer_lag_s=0.5)


class TwoLanes(Abnormal):
    """Drifts onto the lane line and keeps occupying two lanes."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.lane = int(rng.integers(2))
        self.v0 = rng.uniform(9.0, 14.0)
        self.offset = rng.uniform(-0.3, 0.3)

    def initial_state(self, network):
        r = network.routes[self.route]
        d = float(r.lane_centres[self.lane])
        self.lat = [(0.0, d, d, 1.0)]
        return _ego_on(r, _lane_route_start(network, self.route, self.x_start), d, self.v0)

    def setup(self, world):
        self._background(world)
        line = 0.5 * float(sum(world.route.lane_centres))
        self.move_to(min(0.15 * self.T, 2.0), line + self.offset, min(2.5, 0.35 * self.T))

    def command(self, world, t):
        a, _ = self._idm(world, self.v0, 1.2, False)
        return Command(a, self.lateral(t), lookahead_s=1.3)


class StoppedVehicle(Abnormal):
    """Inattentive approach to a vehicle stopped in the lane; emergency braking (or a swerve) late."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.v0 = rng.uniform(11.0, 15.0)
        self.lane = int(rng.integers(2))
        self.swerve = rng.random() < 0.35

    def initial_state(self, network):
        r = network.routes[self.route]
        self.s0 = _lane_route_start(network, self.route, self.x_start)
        d = float(r.lane_centres[self.lane])
        self.lat = [(0.0, d, d, 1.0)]
        return _ego_on(r, self.s0, d, self.v0)

    def setup(self, world):
        r = world.route
        gap = self.v0 * (self.t_event + self.reaction_ttc)
        s = self.s0 + world.ego_config.body_x_m[1] + gap
        i = world.traffic.add(self.route, s, self.lane, v=0.0, v_desired=0.0, rng=self.rng, scripted=True)
        world.traffic.s[i] += 0.5 * world.traffic.length[i]
        world.traffic._update_poses(0.0)
        world.hazards = [i]
        self._background(world)
        self.other = float(r.lane_centres[1 - self.lane])

    def command(self, world, t):
        if self.watch(world, t):
            if self.swerve and t - self.reacted_at < 0.05:
                self.move_to(t, self.other, 1.3)
                self.decision_code = DECISION_CHANGE_LEFT if self.lane == 0 else DECISION_CHANGE_RIGHT
                self.decision_until = t + 1.5
            a = -3.0 if self.swerve else -8.5
        else:
            a = 0.0
        return Command(a, self.lateral(t), self.decision(t), lookahead_s=0.8, steer_lag_s=0.12, accel_lag_s=0.15)

    def traffic_accel(self, world, t):
        return _overrides(world, world.hazards, 0.0)


class OncomingVehicle(Abnormal):
    """Drifts over the centre line into an oncoming vehicle's lane; swerves back at the last moment."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.v0 = rng.uniform(10.0, 14.0)
        self.v_other = rng.uniform(10.0, 14.0)
        self.intrusion = rng.uniform(0.9, 1.6)

    def initial_state(self, network):
        r = network.routes[self.route]
        self.s0 = _lane_route_start(network, self.route, self.x_start)
        d = float(r.lane_centres[1])
        drift_start = max(0.0, self.t_event - 2.5)
        self.lat = [(drift_start - (0.0 if drift_start > 0 else 1.0), d, self.intrusion, 2.5)]
        self.d0 = d
        return _ego_on(r, self.s0, self.lateral(0.0), self.v0)

    def setup(self, world):
        closing = self.v0 + self.v_other
        sep = closing * (self.t_event + self.reaction_ttc) + world.ego_config.length_m
        x_ego = float(world.ego.x) + world.ego_config.centre_offset_m
        s_other = _lane_route_start(world.network, "main_west", x_ego + sep)
        i = world.traffic.add("main_west", s_other, 1, v=self.v_other, v_desired=self.v_other, rng=self.rng,
                              scripted=True, vehicle_class="car")
        world.hazards = [i]
        self._background(world)

    def command(self, world, t):
        if self.watch(world, t) and t - self.reacted_at < 0.05:
            self.move_to(t, self.d0 - 0.4, 1.1)
        a = -4.0 if math.isfinite(self.reacted_at) else 0.0
        return Command(a, self.lateral(t), lookahead_s=0.7, steer_lag_s=0.1, accel_lag_s=0.2)

    def traffic_accel(self, world, t):
        i = world.hazards[0]
        reacted = math.isfinite(self.reacted_at)
        if reacted and t - self.reacted_at < 0.12:
            world.traffic.set_lateral(i, float(world.network.routes["main_west"].lane_centres[0]) + 0.6, 1.5)
        return _overrides(world, i, -5.0 if reacted else 0.0)


class UTurningVehicle(Abnormal):
    """A vehicle U-turns across the ego's lanes; the inattentive ego brakes hard late."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.v0 = rng.uniform(11.0, 14.0)
        self.v_turn = rng.uniform(3.5, 5.5)
        self.lane = int(rng.integers(2))

    def prepare(self, network):
        w = network.config.lane_width_m
        self.x_turn = -240.0
        radius = 1.5 * w
        path = path_from_segments(self.x_turn + 80.0, 1.5 * w, math.pi, [(80.0, 0.0), (math.pi * radius, 1 / radius),
                                                                           (120.0, 0.0)])
        network.routes["u_turn"] = Route("u_turn", path, (0.0,), w, 10.0)
        self.u_path = path

    def initial_state(self, network):
        r = network.routes[self.route]
        d = float(r.lane_centres[self.lane])
        # conflict: where the U-turn path crosses the ego lane
        px, py = self.u_path.xy[:, 0], self.u_path.xy[:, 1]
        k = int(np.argmin(np.abs(py - d) + 100.0 * (px > self.x_turn + 1.0)))
        self.s_conflict_other = float(self.u_path.s[k])
        x_conflict = float(px[k])
        t_c = self.t_event + self.reaction_ttc
        x0 = x_conflict - self.v0 * t_c - 3.0
        return _ego_on(r, _lane_route_start(network, self.route, x0), d, self.v0)

    def setup(self, world):
        t_c = self.t_event + self.reaction_ttc
        s0 = self.s_conflict_other - self.v_turn * t_c
        i = world.traffic.add("u_turn", s0, 0, v=self.v_turn, v_desired=self.v_turn, rng=self.rng, scripted=True,
                              vehicle_class="car" if self.rng.random() < 0.7 else "suv")
        world.hazards = [i]
        self._background(world)

    def command(self, world, t):
        a = -8.5 if self.watch(world, t) else 0.0
        return Command(a, float(world.route.lane_centres[self.lane]), lookahead_s=1.0, accel_lag_s=0.15)

    def traffic_accel(self, world, t):
        return _overrides(world, world.hazards[0], -4.0 if math.isfinite(self.reacted_at) else 0.0)


class LaneChangeCutIn(Abnormal):
    """Abrupt unsignalled lane change into a too-small gap: behind a slower car (the ego brakes
    hard) or in front of a faster one (which brakes hard)."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.v0 = rng.uniform(11.0, 14.0)
        self.variant = "ahead" if rng.random() < 0.5 else "behind"
        self.lc_duration = rng.uniform(1.2, 1.8)
        self.t_lc = max(0.1, self.t_event - self.lc_duration)

    def initial_state(self, network):
        r = network.routes[self.route]
        self.s0 = _lane_route_start(network, self.route, self.x_start)
        d = float(r.lane_centres[0])
        self.lat = [(0.0, d, d, 1.0)]
        return _ego_on(r, self.s0, d, self.v0)

    def setup(self, world):
        r, tr = world.route, world.traffic
        L = world.ego_config.length_m
        if self.variant == "ahead":
            v_b = self.v0 - self.rng.uniform(4.0, 6.0)
            gap_at_event = self.rng.uniform(4.0, 8.0)
            s_b = self.s0 + world.ego_config.body_x_m[1] + gap_at_event + (self.v0 - v_b) * self.t_event + 2.4
            i = tr.add(self.route, s_b, 1, v=v_b, v_desired=v_b, rng=self.rng, vehicle_class="car", scripted=True)
        else:
            v_c = self.v0 + self.rng.uniform(5.0, 7.0)
            gap_at_event = self.rng.uniform(2.0, 5.0)
            s_c = self.s0 + world.ego_config.body_x_m[0] - gap_at_event - (v_c - self.v0) * self.t_event - 2.4
            i = tr.add(self.route, s_c, 1, v=v_c, v_desired=v_c, rng=self.rng, vehicle_class="car")
        world.hazards = [i]
        self.move_to(self.t_lc, float(r.lane_centres[1]), self.lc_duration)
        self._background(world)

    def command(self, world, t):
        if t >= self.t_lc and self.decision_until < 0:
            self.decision_code, self.decision_until = DECISION_CHANGE_LEFT, self.t_lc + self.lc_duration
        if self.variant == "ahead":
            a = -8.0 if self.watch(world, t) else 0.0
        else:
            self.watch(world, t)
            a = 0.5
        return Command(a, self.lateral(t), self.decision(t), lookahead_s=0.8, steer_lag_s=0.12, accel_lag_s=0.15)

    def traffic_accel(self, world, t):
        return _overrides(world, world.hazards[:1] if self.variant == "ahead" else [], 0.0)


class Overtaking(Abnormal):
    """Overtaking a slow car and cutting back in abruptly in front of it because of a threat in
    the passing lane: an oncoming car (passing over the centre line) or a slower car ahead."""

    def __init__(self, rng, duration_s):
        super().__init__(rng, duration_s)
        self.variant = "oncoming" if rng.random() < 0.5 else "blocker"
        self.v_slow = rng.uniform(6.0, 8.5)
        self.dv = rng.uniform(4.5, 6.5)
        self.lc_duration = rng.uniform(0.9, 1.2)
        self.t_event = duration_s * rng.uniform(0.25, 0.35)  # the cut back completes inside the clip

    def initial_state(self, network):
        r = network.routes[self.route]
        w = r.lane_width_m
        self.s0 = _lane_route_start(network, self.route, self.x_start)
        if self.variant == "oncoming":
            self.home, self.passing = float(r.lane_centres[1]), float(r.lane_centres[1]) + w
        else:
            self.home, self.passing = float(r.lane_centres[0]), float(r.lane_centres[1])
        self.lat = [(0.0, self.passing, self.passing, 1.0)]
        return _ego_on(r, self.s0, self.passing, self.v_slow + self.dv)

    def setup(self, world):
        tr, r = world.traffic, world.route
        c = world.ego_config
        v_e = self.v_slow + self.dv
        lane_home = r.nearest_lane(self.home)
        # the slow car: the ego's rear clears its front by ~1-3 m at the cut back
        clear = self.rng.uniform(1.5, 3.5)
        s_slow_front = self.s0 + c.body_x_m[0] + self.dv * self.t_event - clear
        i_slow = tr.add(self.route, 0.0, lane_home, v=self.v_slow, v_desired=self.v_slow, rng=self.rng,
                        vehicle_class="car", scripted=True)
        tr.s[i_slow] = s_slow_front - 0.5 * tr.length[i_slow]
        if self.variant == "oncoming":
            v_o = self.rng.uniform(10.0, 13.0)
            sep = (v_e + v_o) * (self.t_event + self.reaction_ttc) + c.length_m
            x_front = float(world.ego.x) + c.body_x_m[1]
            i_threat = tr.add("main_west", _lane_route_start(world.network, "main_west", x_front + sep), 1, v=v_o,
                              v_desired=v_o, rng=self.rng, vehicle_class="car", scripted=True)
        else:
            v_q = self.v_slow + self.rng.uniform(0.0, 1.5)
            s_q = self.s0 + c.body_x_m[1] + (v_e - v_q) * (self.t_event + self.reaction_ttc) + 2.4
            i_threat = tr.add(self.route, s_q, r.nearest_lane(self.passing), v=v_q, v_desired=v_q, rng=self.rng,
                              vehicle_class="suv", scripted=True)
        tr._update_poses(0.0)
        world.hazards = [i_threat]
        self.slow = i_slow
        self._background(world)

    def command(self, world, t):
        if self.watch(world, t) and t - self.reacted_at < 0.03:
            self.move_to(t, self.home, self.lc_duration)
            self.decision_code = DECISION_CHANGE_RIGHT
            self.decision_until = t + self.lc_duration
        a = -2.0 if math.isfinite(self.reacted_at) and t - self.reacted_at < 0.8 else 0.2
        return Command(a, self.lateral(t), self.decision(t), lookahead_s=0.7, steer_lag_s=0.1, accel_lag_s=0.15)

    def traffic_accel(self, world, t):
        acc = _overrides(world, self.hazards_all(world), 0.0)
        if math.isfinite(self.reacted_at) and t - self.reacted_at > 0.4:
            acc[self.slow] = -5.0 if world.traffic.v[self.slow] > 1.0 else 0.0
            if self.variant == "oncoming":
                acc[world.hazards[0]] = -4.0
        return acc

    def hazards_all(self, world):
        return [self.slow, *world.hazards]


class CrossroadConflict(Abnormal):
    """Crossroad near collisions: running a red light into crossing traffic, or turning left
    across an oncoming vehicle that has the right of way. Both sides brake hard late."""

    def __init__(self, rng, duration_s, variant: str):
        super().__init__(rng, duration_s)
        self.variant = variant
        self.route = "main_east" if variant == "red_light" else "turn_left"
        self.v0 = rng.uniform(9.0, 13.0) if variant == "red_light" else rng.uniform(6.5, 9.0)
        self.v_other = rng.uniform(9.0, 13.0)
        self.other_route = ("cross_north" if rng.random() < 0.5 else "cross_south") if variant == "red_light" \
            else "main_west"
        self.reaction_ttc = rng.uniform(0.8, 1.3) if variant == "red_light" else rng.uniform(1.2, 1.7)

    def prepare(self, network):
        # red_light: east-west red, north-south green throughout; right_of_way: east-west green
        network.light_phase_s = np.array([31.0 if self.variant == "red_light" else 1.0])

    def initial_state(self, network):
        r = network.routes[self.route]
        other = network.routes[self.other_route]
        d_other = float(other.lane_centres[1])
        ox, oy = other.path.point(other.path.s, d_other)
        d_ego = float(r.lane_centres[-1] if self.variant == "red_light" else r.lane_centres[0])
        ex, ey = r.path.point(r.path.s, d_ego)
        # nearest approach of the two lane centre lines near the junction
        near = np.hypot(ex, ey) < 30
        cand = np.nonzero(near)[0]
        dist = np.hypot(ex[cand, None] - ox[None, :], ey[cand, None] - oy[None, :])
        a, b = np.unravel_index(np.argmin(dist), dist.shape)
        self.s_conflict = float(r.path.s[cand[a]])
        self.s_conflict_other = float(other.path.s[b])
        self.d_ego = d_ego
        self.lane_other = 1
        t_c = self.t_event + self.reaction_ttc
        self.lat = [(0.0, d_ego, d_ego, 1.0)]
        return _ego_on(r, self.s_conflict - self.v0 * t_c - 3.5, d_ego, self.v0)

    def setup(self, world):
        t_c = self.t_event + self.reaction_ttc
        s0 = self.s_conflict_other - self.v_other * t_c - 2.5
        i = world.traffic.add(self.other_route, s0, self.lane_other, v=self.v_other, v_desired=self.v_other,
                              rng=self.rng, vehicle_class="car" if self.rng.random() < 0.7 else "suv", scripted=True)
        world.traffic.obeys_lights[i] = False
        world.hazards = [i]
        self._background(world)

    def command(self, world, t):
        a = -8.0 if self.watch(world, t) else 0.0
        return Command(a, self.d_ego, lookahead_s=0.9, steer_lag_s=0.2, accel_lag_s=0.15)

    def traffic_accel(self, world, t):
        return _overrides(world, world.hazards[0], -7.5 if math.isfinite(self.reacted_at) else 0.0)


class CrossroadTurn(Abnormal):
    """Turning at the crossroad: unstable (late hard braking, jerky steering, hard acceleration
    out) or failing to hold the lane (swinging wide across the lane line through the turn)."""

    def __init__(self, rng, duration_s, variant: str):
        super().__init__(rng, duration_s)
        self.variant = variant
        self.route = "turn_left" if rng.random() < 0.5 else "turn_right"
        if variant == "unstable":
            self.v_turn = rng.uniform(7.5, 9.5) if self.route == "turn_left" else rng.uniform(6.0, 7.5)
            self.v0 = self.v_turn + rng.uniform(3.0, 5.0)
        else:
            self.v_turn = rng.uniform(5.0, 6.5) if self.route == "turn_left" else rng.uniform(4.0, 5.0)
            self.v0 = self.v_turn + rng.uniform(0.5, 1.5)
        self.jerk_amp = rng.uniform(0.3, 0.5)
        self.a_out = rng.uniform(4.5, 6.0)
        self.jerk_hz = rng.uniform(1.0, 1.6)
        self.wide = rng.uniform(1.6, 2.4)

    def prepare(self, network):
        network.light_phase_s = np.array([1.0])

    def initial_state(self, network):
        r = network.routes[self.route]
        kappa = np.abs(r.path.curvature)
        turning = np.nonzero(kappa > 0.02)[0]
        self.s_turn_in = float(r.path.s[turning[0]])
        self.s_turn_out = float(r.path.s[turning[-1]])
        s_mid = 0.5 * (self.s_turn_in + self.s_turn_out)
        # reach mid-turn at t_event: approach at v0, slow to v_turn before the turn
        s0 = s_mid - self.v_turn * self.t_event - 0.5 * (self.v0 - self.v_turn) * min(self.t_event, 1.5)
        self.lat = [(0.0, 0.0, 0.0, 1.0)]
        self.sign = 1.0 if self.route == "turn_right" else -1.0  # swing wide = to the outside
        return _ego_on(r, s0, 0.0, self.v0)

    def setup(self, world):
        self._background(world)
        if self.variant == "lane":
            dur = max(0.8, self.t_event - 0.2 * self.T)
            self.move_to(0.2 * self.T, self.sign * self.wide, dur)

    def command(self, world, t):
        e = world.ego
        front = e.s + 2.0
        if self.variant == "unstable":
            if front < self.s_turn_in - 1.0:
                need = (e.v ** 2 - self.v_turn ** 2) / max(2 * (self.s_turn_in - front), 0.5)
                a = -min(9.0, need * 1.3) if need > 2.5 else 0.0
            elif e.s < self.s_turn_out:
                a = 0.5
            else:
                a = self.a_out
            extra = self.jerk_amp * math.sin(2 * math.pi * self.jerk_hz * t) if e.s > self.s_turn_in - 6 else 0.0
            return Command(a, 0.0, extra_yaw_rate_rps=extra, lookahead_s=0.6, steer_lag_s=0.08, accel_lag_s=0.1)
        if front < self.s_turn_in - 1.0:
            need = (e.v ** 2 - self.v_turn ** 2) / max(2 * (self.s_turn_in - front), 0.5)
            a = -min(3.0, need * 1.2) if need > 0.3 else 0.0
        else:
            a = 0.3
        return Command(a, self.lateral(t), lookahead_s=1.4, steer_lag_s=0.35, accel_lag_s=0.3)


def make_behaviour(name: str, rng: np.random.Generator, duration_s: float) -> Behaviour:
    """The behaviour called ``name`` (``expert_<kind>`` or a key of :data:`BEHAVIOUR_FLAGS`)."""
    if name.startswith("expert_"):
        return Expert(rng, duration_s, name.split("_", 1)[1])
    factories = {
        "rapid_acceleration": lambda: RapidSpeedChange(rng, duration_s, "accel"),
        "rapid_deceleration": lambda: RapidSpeedChange(rng, duration_s, "decel"),
        "weaving": lambda: Weaving(rng, duration_s),
        "two_lanes": lambda: TwoLanes(rng, duration_s),
        "stopped_vehicle": lambda: StoppedVehicle(rng, duration_s),
        "oncoming_vehicle": lambda: OncomingVehicle(rng, duration_s),
        "u_turning_vehicle": lambda: UTurningVehicle(rng, duration_s),
        "lane_change_cut_in": lambda: LaneChangeCutIn(rng, duration_s),
        "overtaking": lambda: Overtaking(rng, duration_s),
        "red_light": lambda: CrossroadConflict(rng, duration_s, "red_light"),
        "right_of_way": lambda: CrossroadConflict(rng, duration_s, "right_of_way"),
        "unstable_turning": lambda: CrossroadTurn(rng, duration_s, "unstable"),
        "turn_lane_departure": lambda: CrossroadTurn(rng, duration_s, "lane"),
    }
    if name not in factories:
        raise ValueError(f"behaviour {name!r}: expected expert_<fmtc|urban|highway> or one of {sorted(factories)}")
    b = factories[name]()
    b.name = name
    return b
