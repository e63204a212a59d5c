"""Tracking (REFERENCE §5): detected boxes per frame -> tracked vehicles with motion over ground.

One extended Kalman filter per object, batched over all tracks of a frame (numba kernels). The
state has the nine quantities of REFERENCE §5::

    0 x      m      object box centre, current ego frame (base_link, x forward, y left)
    1 y      m
    2 theta  rad    object heading, counter-clockwise from the ego's x axis
    3 v      m/s    object speed over ground along its heading
    4 a      m/s^2  object acceleration along its heading
    5 omega  rad/s  object yaw rate over ground
    6 v_ego  m/s    ego speed (measured by the INS each frame)
    7 a_ego  m/s^2  ego longitudinal acceleration
    8 omega_ego rad/s ego yaw rate

Motion model: constant turn rate and acceleration (CTRA) for both the object and the ego over one
step ``T``. In the previous ego frame the object moves by ``R(theta) d(v, a, omega)`` and the ego by
``d(v_ego, a_ego, omega_ego)``, with ``d = [v T C0 + a T^2 C1, v T S0 + a T^2 S1]`` and
``C_n(phi) = int_0^1 u^n cos(phi u) du``, ``S_n(phi) = int_0^1 u^n sin(phi u) du``, ``phi = omega T``;
the new position is that difference rotated by ``-omega_ego T`` (ego-motion compensation), the new
heading ``theta + omega T - omega_ego T``. The integrals use their Taylor series for ``|phi| < 0.5``, so
the model and its analytic Jacobian stay exact as the yaw rate goes to zero (no division by omega).

Each frame: predict every track; update the ego quantities with the frame's ``ego_states`` row
(an EKF measurement, so a change of ego speed also corrects the predicted object positions through
the covariance); compute the matching cost (below); match greedily from the lowest cost up until
the cost exceeds ``max_cost``; update matched tracks with the box centre and heading; carry the
others on their prediction; delete a track after ``max_missed_frames`` consecutive misses; start a
track for each unmatched detection.

A detection is the box where the object was when its points were captured, ``tau`` =
``capture_dt_s`` after the frame time (ingest moves every point to the frame time for the ego's
motion only; a moving object's returns stay where it was then). Its measurement model is therefore
``h(x) = (x + tau v cos theta, y + tau v sin theta, theta + tau omega)`` (first order in ``tau``:
``tau`` is at most about 0.14 s, so the dropped ``a tau^2 / 2`` is below 3 cm at 3 m/s^2), with its
Jacobian in the innovation covariance; tracks are reported at the frame time. Without a
``capture_dt_s`` column ``tau`` is 0 and ``h`` selects the box centre and heading.

Matching cost between predicted track ``i`` and detection ``j``::

    cost = nu_xy^T S_xy^-1 nu_xy                            position, squared Mahalanobis distance
         + min((d_theta / s_theta)^2, heading_cost_cap)      heading, d_theta wrapped to [-pi/2, pi/2)
         + size_weight ((dl / size_std_m)^2 + (dw / size_std_m)^2)    box size vs the track's size

with ``S`` the EKF innovation covariance (predicted covariance plus measurement noise); a pair is
admissible only when the centre distance is at most ``max_distance_m`` as well. Wrapping the heading
difference modulo pi handles the 180-degree ambiguity of detected boxes; a detection whose heading
is further than ``heading_gate_rad`` from the track's updates the position only. A track whose speed
becomes clearly negative (``< -reverse_flip_speed_mps``) while it is young (at most
``reverse_flip_max_hits`` detections: it was started facing backwards) is turned round (theta + pi,
v and a negated), so reported speeds are forward speeds over ground; an established track keeps its
direction (a vehicle that really reverses reports a negative v, as the release allows).

Box length and width are not in the EKF: they are running averages of the matched detections (gain
``max(1 / hits, size_gain)``). ``age`` is the number of frames since the track's birth, counting the
birth frame as 1 (the release's first sighting has age 1).
"""

from __future__ import annotations

import numba
import numpy as np
import polars as pl
import pyarrow as pa

from r3_ops.core.schemas import EGO_STATES, OBJECT_LISTS, TRACKS
from r3_ops.config.tracking import PARAMETER_NAMES as _PARAMETER_NAMES
from r3_ops.config.tracking import TrackingConfig

STATE_SIZE = 9
STATE_NAMES: tuple[str, ...] = ("x", "y", "theta", "v", "a", "omega", "v_ego", "a_ego",
                                "omega_ego")


def _index(name: str) -> int:
    """The position of field ``name`` in the kernels' parameter vector (a renamed or removed
    field fails here, at import, instead of silently shifting every later index)."""
    return _PARAMETER_NAMES.index(name)


# positions in TrackingConfig._parameters() of the fields the kernels read, by name
_MAX_COST, _MAX_DIST = _index("max_cost"), _index("max_distance_m")
_HEAD_CAP, _HEAD_GATE = _index("heading_cost_cap"), _index("heading_gate_rad")
_SIZE_W, _SIZE_STD, _SIZE_GAIN = _index("size_weight"), _index("size_std_m"), _index("size_gain")
_POS_STD, _HEAD_STD = _index("position_std_m"), _index("heading_std_rad")
_JERK, _YAW_ACC = _index("jerk_std_mps3"), _index("yaw_acceleration_std_rps2")
_POS_PROC, _HEAD_PROC = _index("position_process_std_m"), _index("heading_process_std_rad")
_EGO_JERK, _EGO_YAW_ACC = _index("ego_jerk_std_mps3"), _index("ego_yaw_acceleration_std_rps2")
_EGO_V_STD, _EGO_A_STD = _index("ego_speed_std_mps"), _index("ego_acceleration_std_mps2")
_EGO_W_STD = _index("ego_yaw_rate_std_rps")
_FLIP_V, _FLIP_HITS = _index("reverse_flip_speed_mps"), _index("reverse_flip_max_hits")

DEFAULT = TrackingConfig()

_SERIES_LIMIT = 0.5
_SERIES_TERMS = 9


@numba.njit(cache=True)
def _turn_integrals(phi: float) -> tuple[float, float, float, float, float, float]:
    """C0, S0, C1, S1, C2, S2 with C_n = int_0^1 u^n cos(phi u) du, S_n likewise with sin."""
    if abs(phi) < _SERIES_LIMIT:
        c0 = s0 = c1 = s1 = c2 = s2 = 0.0
        phi2 = phi * phi
        even = 1.0        # (-1)^k phi^(2k) / (2k)!
        for k in range(_SERIES_TERMS):
            odd = even * phi / (2 * k + 1)   # (-1)^k phi^(2k+1) / (2k+1)!
            c0 += even / (2 * k + 1)
            c1 += even / (2 * k + 2)
            c2 += even / (2 * k + 3)
            s0 += odd / (2 * k + 2)
            s1 += odd / (2 * k + 3)
            s2 += odd / (2 * k + 4)
            even = -even * phi2 / ((2 * k + 1) * (2 * k + 2))
        return c0, s0, c1, s1, c2, s2
    sn, cs = np.sin(phi), np.cos(phi)
    phi2 = phi * phi
    phi3 = phi2 * phi
    return (sn / phi, (1.0 - cs) / phi, (phi * sn + cs - 1.0) / phi2, (sn - phi * cs) / phi2,
            (phi2 * sn + 2.0 * phi * cs - 2.0 * sn) / phi3,
            (-phi2 * cs + 2.0 * phi * sn + 2.0 * cs - 2.0) / phi3)


@numba.njit(cache=True)
def _ctra_step(s: np.ndarray, t: float, out: np.ndarray, f: np.ndarray) -> None:
    """One CTRA step of a 9-state ``s`` over ``t`` seconds: next state into ``out``, Jacobian into
    ``f`` (both fully overwritten)."""
    x, y, th, v, a, w, ve, ae, we = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    t2 = t * t
    c0, s0, c1, s1, c2, s2 = _turn_integrals(w * t)
    e0c, e0s, e1c, e1s, e2c, e2s = _turn_integrals(we * t)
    do0 = v * t * c0 + a * t2 * c1           # object displacement in its own heading frame
    do1 = v * t * s0 + a * t2 * s1
    ct, st = np.cos(th), np.sin(th)
    de0 = ve * t * e0c + ae * t2 * e1c       # ego displacement in the previous ego frame
    de1 = ve * t * e0s + ae * t2 * e1s
    q0 = x + ct * do0 - st * do1 - de0
    q1 = y + st * do0 + ct * do1 - de1
    phe = we * t
    ce, se = np.cos(phe), np.sin(phe)
    out[0] = ce * q0 + se * q1
    out[1] = -se * q0 + ce * q1
    out[2] = th + w * t - phe
    out[3] = v + a * t
    out[4] = a
    out[5] = w
    out[6] = ve + ae * t
    out[7] = ae
    out[8] = we

    f[:, :] = 0.0
    for k in range(STATE_SIZE):
        f[k, k] = 1.0
    # position rows: d(out01) = Rm d(q), Rm = [[ce, se], [-se, ce]]
    f[0, 0], f[0, 1], f[1, 0], f[1, 1] = ce, se, -se, ce
    # d q / d columns (before the ego rotation), then rotate
    dq = np.empty((2, STATE_SIZE))
    dq[:, :] = 0.0
    dq[0, 2] = -st * do0 - ct * do1
    dq[1, 2] = ct * do0 - st * do1
    g0, g1 = t * c0, t * s0                                  # d do / d v
    dq[0, 3], dq[1, 3] = ct * g0 - st * g1, st * g0 + ct * g1
    g0, g1 = t2 * c1, t2 * s1                                # d do / d a
    dq[0, 4], dq[1, 4] = ct * g0 - st * g1, st * g0 + ct * g1
    g0 = t * (-v * t * s1 - a * t2 * s2)                     # d do / d omega
    g1 = t * (v * t * c1 + a * t2 * c2)
    dq[0, 5], dq[1, 5] = ct * g0 - st * g1, st * g0 + ct * g1
    dq[0, 6], dq[1, 6] = -t * e0c, -t * e0s                  # - d de / d v_ego
    dq[0, 7], dq[1, 7] = -t2 * e1c, -t2 * e1s                # - d de / d a_ego
    dq[0, 8] = -t * (-ve * t * e1s - ae * t2 * e2s)          # - d de / d omega_ego
    dq[1, 8] = -t * (ve * t * e1c + ae * t2 * e2c)
    for k in range(2, STATE_SIZE):
        f[0, k] = ce * dq[0, k] + se * dq[1, k]
        f[1, k] = -se * dq[0, k] + ce * dq[1, k]
    # the ego rotation itself depends on omega_ego: d Rm / d omega_ego = t [[-se, ce], [-ce, -se]]
    f[0, 8] += t * (-se * q0 + ce * q1)
    f[1, 8] += t * (-ce * q0 - se * q1)
    f[2, 5] = t
    f[2, 8] = -t
    f[3, 4] = t
    f[6, 7] = t


def motion_model(states: np.ndarray, dt_s: float) -> np.ndarray:
    """The CTRA motion model with ego-motion compensation (module doc), vectorised over rows.

    ``states``: (N, 9) array in the order of :data:`STATE_NAMES`; returns the (N, 9) states one step
    of ``dt_s`` seconds later, expressed in the new ego frame.
    """
    states = _as_states(states)
    out = np.empty_like(states)
    jac = np.empty((STATE_SIZE, STATE_SIZE))
    for i in range(len(states)):
        _ctra_step(states[i], float(dt_s), out[i], jac)
    return out


def motion_jacobian(states: np.ndarray, dt_s: float) -> np.ndarray:
    """The analytic Jacobian d motion_model / d state, (N, 9, 9), at each row of ``states``."""
    states = _as_states(states)
    out = np.empty(STATE_SIZE)
    jac = np.empty((len(states), STATE_SIZE, STATE_SIZE))
    for i in range(len(states)):
        _ctra_step(states[i], float(dt_s), out, jac[i])
    return jac


def _as_states(states: np.ndarray) -> np.ndarray:
    states = np.ascontiguousarray(states, dtype=np.float64)
    if states.ndim == 1:
        states = states[None, :]
    if states.ndim != 2 or states.shape[1] != STATE_SIZE:
        raise ValueError(f"states: expected shape (N, {STATE_SIZE}), got {states.shape}")
    return states


@numba.njit(cache=True)
def _wrap_half(angle: float) -> float:
    """Angle modulo pi into [-pi/2, pi/2) (box headings are 180-degree ambiguous)."""
    return (angle + 0.5 * np.pi) % np.pi - 0.5 * np.pi


@numba.njit(cache=True)
def _wrap(angle: float) -> float:
    """Angle into [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


@numba.njit(cache=True)
def _capture_jacobian(x: np.ndarray, tau: float, h: np.ndarray) -> None:
    """Into ``h`` (3, 9): the Jacobian of the box measured ``tau`` s after the frame time,
    ``(x + tau v cos theta, y + tau v sin theta, theta + tau omega)`` (module docs)."""
    h[:, :] = 0.0
    ct, st, v = np.cos(x[2]), np.sin(x[2]), x[3]
    h[0, 0], h[0, 2], h[0, 3] = 1.0, -tau * v * st, tau * ct
    h[1, 1], h[1, 2], h[1, 3] = 1.0, tau * v * ct, tau * st
    h[2, 2], h[2, 5] = 1.0, tau


@numba.njit(cache=True)
def _innovation_covariance(p: np.ndarray, h: np.ndarray, r: np.ndarray, s: np.ndarray,
                           ph: np.ndarray) -> None:
    """``ph`` = H P (3, 9) and ``s`` = H P H^T + diag(r) (3, 3), H's zeros skipped."""
    _sparse_left_product(h, p, ph)
    _sparse_left_product(h, ph.T, s.T)
    for k in range(3):
        s[k, k] += r[k]


@numba.njit(cache=True)
def _update_h(x: np.ndarray, p: np.ndarray, h: np.ndarray, nu: np.ndarray, r: np.ndarray) -> None:
    """EKF update in place with a three-quantity measurement of Jacobian ``h`` (3, 9), innovation
    ``nu`` and diagonal noise variances ``r`` (Joseph-free form, P kept symmetric)."""
    s = np.empty((3, 3))
    ph = np.empty((3, STATE_SIZE))
    _innovation_covariance(p, h, r, s, ph)
    a, b, c, d, e, g = s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2]
    i00, i01, i02 = d * g - e * e, c * e - b * g, b * e - c * d
    i11, i12, i22 = a * g - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * i00 + b * i01 + c * i02)
    s_inv = np.empty((3, 3))
    s_inv[0, 0], s_inv[0, 1], s_inv[0, 2] = i00 * inv_det, i01 * inv_det, i02 * inv_det
    s_inv[1, 0], s_inv[1, 1], s_inv[1, 2] = s_inv[0, 1], i11 * inv_det, i12 * inv_det
    s_inv[2, 0], s_inv[2, 1], s_inv[2, 2] = s_inv[0, 2], s_inv[1, 2], i22 * inv_det
    gain = np.empty((STATE_SIZE, 3))                  # K = (H P)^T S^-1
    for i in range(STATE_SIZE):
        for j in range(3):
            gain[i, j] = ph[0, i] * s_inv[0, j] + ph[1, i] * s_inv[1, j] + ph[2, i] * s_inv[2, j]
    for i in range(STATE_SIZE):
        x[i] += gain[i, 0] * nu[0] + gain[i, 1] * nu[1] + gain[i, 2] * nu[2]
        for j in range(STATE_SIZE):
            p[i, j] -= gain[i, 0] * ph[0, j] + gain[i, 1] * ph[1, j] + gain[i, 2] * ph[2, j]
    for i in range(STATE_SIZE):                       # keep P symmetric
        for j in range(i + 1, STATE_SIZE):
            m = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = m
            p[j, i] = m


@numba.njit(cache=True)
def _sparse_left_product(f: np.ndarray, m: np.ndarray, out: np.ndarray) -> None:
    """out = F M, skipping the zeros of F (the motion and measurement Jacobians are sparse)."""
    for i in range(f.shape[0]):
        for j in range(m.shape[1]):
            acc = 0.0
            for k in range(f.shape[1]):
                if f[i, k] != 0.0:
                    acc += f[i, k] * m[k, j]
            out[i, j] = acc


@numba.njit(cache=True)
def _propagate(f: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """out = F P F^T for 9 x 9 matrices: F P, then (F (F P)^T)^T written through transposed views
    (the same products summed in the same order as F P F^T directly)."""
    fp = np.empty((STATE_SIZE, STATE_SIZE))
    _sparse_left_product(f, p, fp)
    _sparse_left_product(f, fp.T, out.T)


@numba.njit(cache=True)
def _frame_step(x: np.ndarray, p: np.ndarray, size: np.ndarray, hits: np.ndarray,
                misses: np.ndarray, n: int, det: np.ndarray, ego: np.ndarray, t: float,
                prm: np.ndarray, matched: np.ndarray) -> None:
    """Predict, ego update, cost, greedy matching and update for the first ``n`` tracks.

    ``det``: (M, 6) detections cx, cy, yaw, length, width, capture time (s after the frame
    time); ``ego``: v, a, omega of this frame;
    ``t``: seconds since the previous frame (0 for none). ``matched[i]`` receives the detection
    index of track i or -1.
    """
    m = det.shape[0]
    out = np.empty(STATE_SIZE)
    f = np.empty((STATE_SIZE, STATE_SIZE))
    r_ego = np.array([prm[_EGO_V_STD] ** 2, prm[_EGO_A_STD] ** 2, prm[_EGO_W_STD] ** 2])
    h_ego = np.zeros((3, STATE_SIZE))                 # the INS measures v_ego, a_ego, omega_ego
    h_ego[0, 6], h_ego[1, 7], h_ego[2, 8] = 1.0, 1.0, 1.0
    nu = np.empty(3)
    t2, t3 = t * t, t * t * t
    q_jerk, q_yaw = prm[_JERK] ** 2, prm[_YAW_ACC] ** 2
    q_ejerk, q_eyaw = prm[_EGO_JERK] ** 2, prm[_EGO_YAW_ACC] ** 2
    gam = np.empty((4, STATE_SIZE))
    pi = np.empty((STATE_SIZE, STATE_SIZE))
    qd = np.array([q_jerk, q_yaw, q_ejerk, q_eyaw])
    for i in range(n):
        if t > 0.0:
            _ctra_step(x[i], t, out, f)
            x[i, :] = out
            x[i, 2] = _wrap(x[i, 2])
            _propagate(f, p[i], pi)
            # process noise: object jerk, object yaw acceleration, ego jerk, ego yaw acceleration
            gam[:, :] = 0.0
            ct, st, vv = np.cos(out[2]), np.sin(out[2]), out[3]
            gam[0, 0], gam[0, 1], gam[0, 3], gam[0, 4] = ct * t3 / 6, st * t3 / 6, t2 / 2, t
            gam[1, 0], gam[1, 1] = -st * vv * t3 / 6, ct * vv * t3 / 6
            gam[1, 2], gam[1, 5] = t2 / 2, t
            gam[2, 0], gam[2, 6], gam[2, 7] = -t3 / 6, t2 / 2, t
            gam[3, 0], gam[3, 1] = out[1] * t2 / 2, -out[0] * t2 / 2
            gam[3, 2], gam[3, 8] = -t2 / 2, t
            for a in range(STATE_SIZE):
                for b in range(STATE_SIZE):
                    acc = 0.0
                    for k in range(4):
                        acc += gam[k, a] * qd[k] * gam[k, b]
                    pi[a, b] += acc
            pi[0, 0] += prm[_POS_PROC] ** 2
            pi[1, 1] += prm[_POS_PROC] ** 2
            pi[2, 2] += prm[_HEAD_PROC] ** 2
            p[i, :, :] = pi
        for k in range(3):
            nu[k] = ego[k] - x[i, 6 + k]
        _update_h(x[i], p[i], h_ego, nu, r_ego)

    # cost matrix: each track's box predicted to each detection's capture time
    inf = np.inf
    cost = np.full((n, m), inf)
    r_pos = prm[_POS_STD] ** 2
    r_head = prm[_HEAD_STD] ** 2
    r_meas = np.array([r_pos, r_pos, r_head])
    h = np.empty((3, STATE_SIZE))
    s = np.empty((3, 3))
    ph = np.empty((3, STATE_SIZE))
    for i in range(n):
        ct, st = np.cos(x[i, 2]), np.sin(x[i, 2])
        for j in range(m):
            tau = det[j, 5]
            dx = det[j, 0] - (x[i, 0] + tau * x[i, 3] * ct)
            dy = det[j, 1] - (x[i, 1] + tau * x[i, 3] * st)
            if dx * dx + dy * dy > prm[_MAX_DIST] ** 2:
                continue
            _capture_jacobian(x[i], tau, h)
            _innovation_covariance(p[i], h, r_meas, s, ph)
            det_s = s[0, 0] * s[1, 1] - s[0, 1] * s[0, 1]
            c = (s[1, 1] * dx * dx - 2.0 * s[0, 1] * dx * dy + s[0, 0] * dy * dy) / det_s
            dth = _wrap_half(det[j, 2] - (x[i, 2] + tau * x[i, 5]))
            c += min(dth * dth / s[2, 2], prm[_HEAD_CAP])
            dl = (det[j, 3] - size[i, 0]) / prm[_SIZE_STD]
            dw = (det[j, 4] - size[i, 1]) / prm[_SIZE_STD]
            c += prm[_SIZE_W] * (dl * dl + dw * dw)
            if c <= prm[_MAX_COST]:
                cost[i, j] = c

    # greedy matching, lowest cost first (ties: lower track index, then lower detection index)
    matched[:n] = -1
    if n > 0 and m > 0:
        order = np.argsort(cost.ravel(), kind="mergesort")
        det_used = np.zeros(m, dtype=np.bool_)
        for flat in order:
            i, j = flat // m, flat % m
            if cost[i, j] == inf:
                break
            if matched[i] >= 0 or det_used[j]:
                continue
            matched[i] = j
            det_used[j] = True

    # update matched tracks, count misses
    for i in range(n):
        j = matched[i]
        if j < 0:
            misses[i] += 1
            continue
        tau = det[j, 5]
        ct, st = np.cos(x[i, 2]), np.sin(x[i, 2])
        nu[0] = det[j, 0] - (x[i, 0] + tau * x[i, 3] * ct)
        nu[1] = det[j, 1] - (x[i, 1] + tau * x[i, 3] * st)
        nu[2] = _wrap_half(det[j, 2] - (x[i, 2] + tau * x[i, 5]))
        if abs(nu[2]) > prm[_HEAD_GATE]:
            nu[2] = 0.0
            r_meas[2] = 1e12
        else:
            r_meas[2] = r_head
        _capture_jacobian(x[i], tau, h)
        _update_h(x[i], p[i], h, nu, r_meas)
        x[i, 2] = _wrap(x[i, 2])
        hits[i] += 1
        misses[i] = 0
        gain = max(1.0 / hits[i], prm[_SIZE_GAIN])
        size[i, 0] += gain * (det[j, 3] - size[i, 0])
        size[i, 1] += gain * (det[j, 4] - size[i, 1])
        if x[i, 3] < -prm[_FLIP_V] and hits[i] <= prm[_FLIP_HITS]:   # started facing backwards
            x[i, 2] = _wrap(x[i, 2] + np.pi)
            x[i, 3] = -x[i, 3]
            x[i, 4] = -x[i, 4]
            for k in (3, 4):
                for l in range(STATE_SIZE):
                    p[i, k, l] = -p[i, k, l]
                    p[i, l, k] = -p[i, l, k]


class _TrackSet:
    """The live tracks of one scenario (arrays with spare capacity, first ``n`` rows in use)."""

    def __init__(self, capacity: int = 32) -> None:
        self.n = 0
        self.next_id = 0
        self.x = np.zeros((capacity, STATE_SIZE))
        self.p = np.zeros((capacity, STATE_SIZE, STATE_SIZE))
        self.size = np.zeros((capacity, 2))
        self.hits = np.zeros(capacity, dtype=np.int64)
        self.misses = np.zeros(capacity, dtype=np.int64)
        self.birth = np.zeros(capacity, dtype=np.int64)
        self.ids = np.zeros(capacity, dtype=np.int64)
        self.matched = np.zeros(capacity, dtype=np.int64)

    def reserve(self, capacity: int) -> None:
        if capacity <= len(self.x):
            return
        capacity = max(capacity, 2 * len(self.x))
        for name in ("x", "p", "size", "hits", "misses", "birth", "ids", "matched"):
            old = getattr(self, name)
            new = np.zeros((capacity, *old.shape[1:]), dtype=old.dtype)
            new[:self.n] = old[:self.n]
            setattr(self, name, new)

    def keep(self, mask: np.ndarray) -> None:
        index = np.flatnonzero(mask)
        k = len(index)
        for name in ("x", "p", "size", "hits", "misses", "birth", "ids"):
            array = getattr(self, name)
            array[:k] = array[index]
        self.n = k

    def add(self, det: np.ndarray, ego: np.ndarray, frame: int, prior_std: np.ndarray) -> None:
        k = len(det)
        if k == 0:
            return
        self.reserve(self.n + k)
        rows = slice(self.n, self.n + k)
        self.x[rows, 0:3] = det[:, 0:3]
        self.x[rows, 3:6] = 0.0
        self.x[rows, 6:9] = ego
        self.p[rows] = np.diag(prior_std ** 2)
        self.size[rows] = det[:, 3:5]
        self.hits[rows] = 1
        self.misses[rows] = 0
        self.birth[rows] = frame
        self.ids[rows] = np.arange(self.next_id, self.next_id + k)
        self.next_id += k
        self.n += k


def _to_polars(table: pa.Table | pl.DataFrame, name: str, schema: pa.Schema,
               needed: tuple[str, ...]) -> pl.DataFrame:
    frame = table if isinstance(table, pl.DataFrame) else pl.from_arrow(table)
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        raise ValueError(f"{name}: missing columns {missing}; expected the schema {schema.names}")
    return frame


def _normalise_boxes(det: np.ndarray) -> np.ndarray:
    """Boxes with length >= width (a box reported the other way round is turned by 90 degrees)."""
    swap = det[:, 3] < det[:, 4]
    if swap.any():
        det = det.copy()
        det[swap, 2] += 0.5 * np.pi
        det[swap, 3], det[swap, 4] = det[swap, 4].copy(), det[swap, 3].copy()
    return det


def _fill_ego_gaps(values: np.ndarray, frames: np.ndarray, scenario: str) -> np.ndarray:
    """Documented repair: a non-finite ego speed, acceleration or yaw rate (e.g. frames before
    the first INS sample) takes the nearest earlier finite value, or the first later one at the
    start; a scenario with no finite value in a column is an error."""
    finite = np.isfinite(values)
    if finite.all():
        return values
    values = values.copy()
    for k, name in enumerate(("speed_mps", "accel_lon_mps2", "yaw_rate_rps")):
        ok = finite[:, k]
        if not ok.any():
            raise ValueError(f"scenario {scenario!r}: ego_states {name} is not finite in any "
                             f"of its {len(frames)} frames")
        index = np.where(ok, np.arange(len(ok)), -1)
        np.maximum.accumulate(index, out=index)
        index[index < 0] = np.flatnonzero(ok)[0]
        values[:, k] = values[index, k]
    return values


def _scenario_inputs(detections: pl.DataFrame, ego_states: pl.DataFrame, scenario: str
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Checked arrays of one scenario: frames, ego (v, a, omega) per frame, normalised boxes and
    each frame's slice ``starts[k]:ends[k]`` of them."""
    ego = ego_states.sort("frame")
    frames = ego["frame"].to_numpy().astype(np.int64)
    ego_values = ego.select("speed_mps", "accel_lon_mps2", "yaw_rate_rps").to_numpy()
    ego_values = np.ascontiguousarray(ego_values, dtype=np.float64)
    if len(frames) and (np.diff(frames) <= 0).any():
        bad = int(frames[1:][np.diff(frames) <= 0][0])
        raise ValueError(f"scenario {scenario!r}: ego_states frame {bad} is duplicated")
    ego_values = _fill_ego_gaps(ego_values, frames, scenario)
    det = detections.sort("frame", "object_index")
    det_frames = det["frame"].to_numpy().astype(np.int64)
    when = [pl.col("capture_dt_s")] if "capture_dt_s" in det.columns else [pl.lit(0.0)]
    boxes = np.ascontiguousarray(
        det.select("cx", "cy", "yaw", "length", "width", *when).to_numpy(), dtype=np.float64)
    if not np.isfinite(boxes).all():
        bad = int(det_frames[~np.isfinite(boxes).all(axis=1)][0])
        raise ValueError(f"scenario {scenario!r}: object_lists frame {bad} has a non-finite box")
    orphans = np.setdiff1d(det_frames, frames)
    if len(orphans):
        raise ValueError(f"scenario {scenario!r}: object_lists frame {int(orphans[0])} has no "
                         "ego_states row")
    starts = np.searchsorted(det_frames, frames, side="left")
    ends = np.searchsorted(det_frames, frames, side="right")
    return frames, ego_values, _normalise_boxes(boxes), starts, ends


def _tracks_columns(reported: list[tuple]) -> dict[str, np.ndarray]:
    """TRACKS columns (without scenario) of per-frame reports ``(frame, ids, states, sizes,
    births)``, sorted by frame and id."""
    if reported:
        state = np.concatenate([r[2] for r in reported])
        size = np.concatenate([r[3] for r in reported])
        frame_column = np.repeat(np.array([r[0] for r in reported], dtype=np.int64),
                                 [len(r[1]) for r in reported])
        age = frame_column - np.concatenate([r[4] for r in reported]) + 1
        columns = {"frame": frame_column.astype(np.int32),
                   "id": np.concatenate([r[1] for r in reported]),
                   "x": state[:, 0], "y": state[:, 1], "theta": state[:, 2], "v": state[:, 3],
                   "ax": state[:, 4], "omega": state[:, 5], "l": size[:, 0], "w": size[:, 1],
                   "age": age.astype(np.int32)}
    else:
        columns = {name: np.zeros(0, dtype=TRACKS.field(name).type.to_pandas_dtype())
                   for name in TRACKS.names if name != "scenario"}
    order = np.lexsort((columns["id"], columns["frame"]))
    return {name: values[order] for name, values in columns.items()}


def track_scenario(detections: pl.DataFrame, ego_states: pl.DataFrame,
                   config: TrackingConfig = DEFAULT, scenario: str = "",
                   stats: dict[str, int] | None = None) -> dict[str, np.ndarray]:
    """Track one scenario; returns the TRACKS columns (without ``scenario``) as numpy arrays.

    Non-finite ego values are repaired (:func:`_fill_ego_gaps`). ``stats``, when given, is
    incremented with ``track_updates`` (live tracks summed over frames:
    the EKF predict/update cycles run) and ``frames``.

    ``detections``: OBJECT_LISTS rows of this scenario; ``ego_states``: its EGO_STATES rows (every
    frame to track, 10 Hz). Frames come from ``ego_states``; a frame without detections is a frame
    in which every track misses.
    """
    frames, ego_values, boxes, starts, ends = _scenario_inputs(detections, ego_states, scenario)
    prm = config._parameters()
    prior_std = np.array([config.position_std_m, config.position_std_m, config.heading_std_rad,
                          config.initial_speed_std_mps, config.initial_acceleration_std_mps2,
                          config.initial_yaw_rate_std_rps, config.ego_speed_std_mps,
                          config.ego_acceleration_std_mps2, config.ego_yaw_rate_std_rps])
    tracks = _TrackSet()
    reported: list[tuple] = []
    updates = 0
    previous = None
    for k, frame in enumerate(frames):
        frame_det = boxes[starts[k]:ends[k]]
        t = 0.0 if previous is None else config.dt_s * (frame - previous)
        previous = frame
        tracks.reserve(tracks.n + len(frame_det))
        _frame_step(tracks.x, tracks.p, tracks.size, tracks.hits, tracks.misses, tracks.n,
                    frame_det, ego_values[k], t, prm, tracks.matched)
        n = tracks.n
        matched = tracks.matched[:n]
        births = np.ones(len(frame_det), dtype=bool)
        births[matched[matched >= 0]] = False
        alive = tracks.misses[:n] < config.max_missed_frames
        if not alive.all():
            tracks.keep(alive)
        tracks.add(frame_det[births], ego_values[k], frame, prior_std)
        n = tracks.n
        updates += n
        report = np.flatnonzero((tracks.hits[:n] >= config.min_hits_to_report)
                                & (tracks.misses[:n] <= config.report_max_missed))
        if len(report):
            reported.append((frame, tracks.ids[report], tracks.x[report, :6],
                             tracks.size[report], tracks.birth[report]))
    if stats is not None:
        stats["track_updates"] = stats.get("track_updates", 0) + updates
        stats["frames"] = stats.get("frames", 0) + len(frames)
    return _tracks_columns(reported)


def run(object_lists: pa.Table | pl.DataFrame, ego_states: pa.Table | pl.DataFrame,
        config: TrackingConfig = DEFAULT) -> pa.Table:
    """Track every scenario of the input independently; a TRACKS table sorted by scenario, frame,
    id (ids start at 0 in each scenario).

    ``object_lists``: OBJECT_LISTS rows (cx, cy, yaw, length, width used, and capture_dt_s where
    present); ``ego_states``: EGO_STATES
    rows (speed_mps, accel_lon_mps2, yaw_rate_rps used); a scenario present in ``ego_states`` but
    without detections yields no tracks; detections of a scenario without ego states are an error.
    """
    detections = _to_polars(object_lists, "object_lists", OBJECT_LISTS,
                            ("scenario", "frame", "object_index", "cx", "cy", "yaw", "length",
                             "width"))
    ego = _to_polars(ego_states, "ego_states", EGO_STATES,
                     ("scenario", "frame", "speed_mps", "accel_lon_mps2", "yaw_rate_rps"))
    det_scenarios = set(detections["scenario"].unique().to_list())
    ego_scenarios = set(ego["scenario"].unique().to_list())
    if det_scenarios - ego_scenarios:
        raise ValueError(f"object_lists: scenario {sorted(det_scenarios - ego_scenarios)[0]!r} "
                         "has no ego_states")
    parts = []
    for scenario in sorted(ego_scenarios):
        columns = track_scenario(detections.filter(pl.col("scenario") == scenario),
                                 ego.filter(pl.col("scenario") == scenario), config, scenario)
        columns["scenario"] = np.full(len(columns["frame"]), scenario, dtype=object)
        parts.append(pa.table({name: pa.array(columns[name], type=TRACKS.field(name).type)
                               for name in TRACKS.names}, schema=TRACKS))
    if not parts:
        return TRACKS.empty_table()
    return pa.concat_tables(parts)


def track_count(tracks: pa.Table | pl.DataFrame) -> int:
    """The number of distinct tracks (scenario, id) in a TRACKS table."""
    frame = pl.from_arrow(tracks) if isinstance(tracks, pa.Table) else tracks
    return frame.select(pl.struct("scenario", "id").n_unique()).item() if frame.height else 0
