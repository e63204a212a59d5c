"""Benchmark of the tracker (issue 5): tracks updated per second and frames per second on one core,
side by side with two references in the same run, on the same detections:

1. off-the-shelf parts: a ``filterpy`` ``ExtendedKalmanFilter`` per track (same 9-state CTRA
   model, Jacobian and noise) with ``scipy.optimize.linear_sum_assignment`` on the same cost;
2. the strongest reference (the fastest in every run so far): the tracker's EKF as vectorised
   numpy, every track's predict and update batched (``ctra_batch``: the CTRA model and its
   Jacobian for all tracks at once; einsum / batched matmul and solve), the same cost and the
   same greedy matching as :mod:`r3_ops.tracking.track`; its tracks equal ours to rounding.

Ratios are reported against each reference and against the strongest of the run.

Workloads: noisy ground truth (``noisy_detections``, default noise) of every scenario of the
simulator's ``small`` preset (its dynamics: ego and traffic, no LiDAR), and ``synthetic_traffic``
scenes with about ten detections per frame (the issue's "typical 10 objects per frame").
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
import pyarrow as pa  # noqa: E402
from filterpy.kalman import ExtendedKalmanFilter  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from r3_ops.tracking import track  # noqa: E402
from r3_ops.core.schemas import GROUND_TRUTH, TRACKS  # noqa: E402
from r3_ops.sim.synthetic import synthetic_traffic  # noqa: E402
from r3_ops.tracking.tracking_quality import (NoiseConfig, noisy_detections,  # noqa: E402
                                              summarize_quality, tracking_quality)

N_SCENES = 2
N_FRAMES = 600


class _CtraEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the tracker's non-linear CTRA prediction."""

    def predict_x(self, u=0):
        self.x = track.motion_model(self.x[:, 0], self.dt)[0][:, None]


def _process_noise_batch(states: np.ndarray, t: float, c: track.TrackingConfig) -> np.ndarray:
    """(N, 9, 9) process noise of the tracker at predicted ``states`` (N, 9): Gamma^T diag
    Gamma plus the diagonal terms, as the numba kernel."""
    n, t2, t3 = len(states), t * t, t ** 3
    ct, st, v = np.cos(states[:, 2]), np.sin(states[:, 2]), states[:, 3]
    gam = np.zeros((n, 4, 9))
    gam[:, 0, 0], gam[:, 0, 1], gam[:, 0, 3], gam[:, 0, 4] = ct * t3 / 6, st * t3 / 6, t2 / 2, t
    gam[:, 1, 0], gam[:, 1, 1] = -st * v * t3 / 6, ct * v * t3 / 6
    gam[:, 1, 2], gam[:, 1, 5] = t2 / 2, t
    gam[:, 2, 0], gam[:, 2, 6], gam[:, 2, 7] = -t3 / 6, t2 / 2, t
    gam[:, 3, 0], gam[:, 3, 1] = states[:, 1] * t2 / 2, -states[:, 0] * t2 / 2
    gam[:, 3, 2], gam[:, 3, 8] = -t2 / 2, t
    spectral = np.array([c.jerk_std_mps3, c.yaw_acceleration_std_rps2, c.ego_jerk_std_mps3,
                         c.ego_yaw_acceleration_std_rps2]) ** 2
    q = np.einsum("nki,k,nkj->nij", gam, spectral, gam)
    q[:, [0, 1], [0, 1]] += c.position_process_std_m ** 2
    q[:, 2, 2] += c.heading_process_std_rad ** 2
    return q


def _process_noise(x: np.ndarray, t: float, c: track.TrackingConfig) -> np.ndarray:
    """The tracker's process noise at one predicted state ``x`` (9,)."""
    return _process_noise_batch(x[None, :], t, c)[0]


def _wrap_half(angle):
    return (angle + 0.5 * np.pi) % np.pi - 0.5 * np.pi


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


H_OBJECT = np.eye(9)[0:3]
H_EGO = np.eye(9)[6:9]


def _residual(z, hx):
    r = z - hx
    r[2] = _wrap_half(r[2])
    return r


def _noise(c: track.TrackingConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Variances of the box measurement (x, y, heading), of the INS measurement and of a new
    track's prior, from the tracker's configuration."""
    r_object = np.array([c.position_std_m, c.position_std_m, c.heading_std_rad]) ** 2
    r_ego = np.array([c.ego_speed_std_mps, c.ego_acceleration_std_mps2,
                      c.ego_yaw_rate_std_rps]) ** 2
    prior = np.array([c.position_std_m, c.position_std_m, c.heading_std_rad,
                      c.initial_speed_std_mps, c.initial_acceleration_std_mps2,
                      c.initial_yaw_rate_std_rps, c.ego_speed_std_mps,
                      c.ego_acceleration_std_mps2, c.ego_yaw_rate_std_rps]) ** 2
    return r_object, r_ego, prior


def _cost_matrix(x: np.ndarray, p: np.ndarray, size: np.ndarray, det: np.ndarray,
                 c: track.TrackingConfig) -> np.ndarray:
    """The tracker's matching cost (module doc of :mod:`r3_ops.tracking.track`) of tracks with
    states ``x`` (N, >= 3), covariances ``p`` (N, >= 3, >= 3) and sizes (N, 2) against boxes
    ``det`` (M, 5); inf where a pair is not admissible."""
    if not len(x) or not len(det):
        return np.full((len(x), len(det)), np.inf)
    dx = det[None, :, 0] - x[:, None, 0]
    dy = det[None, :, 1] - x[:, None, 1]
    s00 = p[:, 0, 0, None] + c.position_std_m ** 2
    s11 = p[:, 1, 1, None] + c.position_std_m ** 2
    s01 = p[:, 0, 1, None]
    m2 = (s11 * dx ** 2 - 2 * s01 * dx * dy + s00 * dy ** 2) / (s00 * s11 - s01 ** 2)
    dth = _wrap_half(det[None, :, 2] - x[:, None, 2])
    m2 += np.minimum(dth ** 2 / (p[:, 2, 2, None] + c.heading_std_rad ** 2), c.heading_cost_cap)
    m2 += c.size_weight * (((det[None, :, 3] - size[:, None, 0]) / c.size_std_m) ** 2
                           + ((det[None, :, 4] - size[:, None, 1]) / c.size_std_m) ** 2)
    ok = (dx ** 2 + dy ** 2 <= c.max_distance_m ** 2) & (m2 <= c.max_cost)
    return np.where(ok, m2, np.inf)


def _hungarian(cost: np.ndarray) -> np.ndarray:
    """Per track the detection assigned by linear_sum_assignment on the admissible pairs, or -1."""
    matched = np.full(len(cost), -1)
    if np.isfinite(cost).any():
        rows_i, cols_j = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
        good = np.isfinite(cost[rows_i, cols_j])
        matched[rows_i[good]] = cols_j[good]
    return matched


def _greedy(cost: np.ndarray) -> np.ndarray:
    """The tracker's greedy matching: admissible pairs from the lowest cost up (ties: lower track,
    then lower detection index), each track and detection used once; -1 for unmatched tracks."""
    n, m = cost.shape
    matched = np.full(n, -1)
    if n == 0 or m == 0:
        return matched
    flat = cost.ravel()
    order = np.argsort(flat, kind="mergesort")
    used = np.zeros(m, dtype=bool)
    for pair in order[np.isfinite(flat[order])].tolist():
        i, j = divmod(pair, m)
        if matched[i] < 0 and not used[j]:
            matched[i] = j
            used[j] = True
    return matched


def _filterpy_predict(live: list[dict], ego: np.ndarray, predict: bool,
                      c: track.TrackingConfig, r_ego: np.ndarray) -> None:
    """Predict every filterpy track (unless the first frame) and update it with the INS row."""
    for tr in live:
        if predict:
            tr["ekf"].F = track.motion_jacobian(tr["ekf"].x[:, 0], c.dt_s)[0]
            tr["ekf"].Q = _process_noise(track.motion_model(tr["ekf"].x[:, 0], c.dt_s)[0],
                                         c.dt_s, c)
            tr["ekf"].predict()
            tr["ekf"].x[2, 0] = _wrap(tr["ekf"].x[2, 0])
        tr["ekf"].update(ego[:, None], lambda x: H_EGO, lambda x: H_EGO @ x, R=np.diag(r_ego))


def _filterpy_correct(tr: dict, box: np.ndarray, c: track.TrackingConfig,
                      r_object: np.ndarray) -> None:
    """Update a matched filterpy track with ``box`` (cx, cy, yaw, length, width): heading gate,
    size average, turning a young track that runs backwards."""
    z = box[:3].copy()
    r = np.diag(r_object)
    if abs(_wrap_half(z[2] - tr["ekf"].x[2, 0])) > c.heading_gate_rad:
        z[2], r[2, 2] = tr["ekf"].x[2, 0], 1e12
    tr["ekf"].update(z[:, None], lambda x: H_OBJECT, lambda x: H_OBJECT @ x, R=r,
                     residual=lambda a, b: _residual(a[:, 0], b[:, 0])[:, None])
    tr["ekf"].x[2, 0] = _wrap(tr["ekf"].x[2, 0])
    tr["hits"] += 1
    tr["misses"] = 0
    gain = max(1.0 / tr["hits"], c.size_gain)
    tr["size"] = tr["size"] + gain * (box[3:5] - tr["size"])
    if tr["ekf"].x[3, 0] < -c.reverse_flip_speed_mps and tr["hits"] <= c.reverse_flip_max_hits:
        flip = np.diag([1, 1, 1, -1, -1, 1, 1, 1, 1.0])
        tr["ekf"].x = flip @ tr["ekf"].x
        tr["ekf"].x[2, 0] = (tr["ekf"].x[2, 0] + 2 * np.pi) % (2 * np.pi) - np.pi
        tr["ekf"].P = flip @ tr["ekf"].P @ flip


def _tracks_table(scenario: str, columns: dict[str, np.ndarray]) -> pa.Table:
    columns["scenario"] = np.full(len(columns["frame"]), scenario, dtype=object)
    return pa.table({n: pa.array(columns[n], type=TRACKS.field(n).type) for n in TRACKS.names},
                    schema=TRACKS)


def reference_track(detections: pl.DataFrame, ego_states: pl.DataFrame,
                    config: track.TrackingConfig, stats: dict[str, int]) -> pa.Table:
    """Reference 1: a filterpy EKF per track + Hungarian assignment, same life cycle."""
    c = config
    scenario = ego_states["scenario"][0]
    frames, ego_values, boxes, starts, ends = track._scenario_inputs(detections, ego_states,
                                                                     scenario)
    r_object, r_ego, prior = _noise(c)
    live: list[dict] = []
    next_id = 0
    reported = []
    for k, frame in enumerate(frames):
        frame_det = boxes[starts[k]:ends[k]]
        _filterpy_predict(live, ego_values[k], k > 0, c, r_ego)
        x = np.array([tr["ekf"].x[:3, 0] for tr in live]).reshape(-1, 3)
        p = np.array([tr["ekf"].P[:3, :3] for tr in live]).reshape(-1, 3, 3)
        size = np.array([tr["size"] for tr in live]).reshape(-1, 2)
        matched = _hungarian(_cost_matrix(x, p, size, frame_det, c))
        used = np.zeros(len(frame_det), bool)
        for tr, j in zip(live, matched):
            if j < 0:
                tr["misses"] += 1
            else:
                used[j] = True
                _filterpy_correct(tr, frame_det[j], c, r_object)
        live = [tr for tr in live if tr["misses"] < c.max_missed_frames]
        for j in np.flatnonzero(~used):
            ekf = _CtraEKF(dim_x=9, dim_z=3)
            ekf.dt = c.dt_s
            ekf.x = np.concatenate([frame_det[j, :3], np.zeros(3), ego_values[k]])[:, None]
            ekf.P = np.diag(prior)
            live.append({"ekf": ekf, "size": frame_det[j, 3:5].copy(), "hits": 1, "misses": 0,
                         "birth": frame, "id": next_id})
            next_id += 1
        stats["track_updates"] = stats.get("track_updates", 0) + len(live)
        shown = [tr for tr in live
                 if tr["hits"] >= c.min_hits_to_report and tr["misses"] <= c.report_max_missed]
        if shown:
            reported.append((frame, np.array([tr["id"] for tr in shown], dtype=np.int64),
                             np.array([tr["ekf"].x[:6, 0] for tr in shown]),
                             np.array([tr["size"] for tr in shown]),
                             np.array([tr["birth"] for tr in shown], dtype=np.int64)))
    stats["frames"] = stats.get("frames", 0) + len(frames)
    return _tracks_table(scenario, track._tracks_columns(reported))


# Taylor coefficients of the turn integrals (module doc of r3_ops.tracking.track), the same
# number of terms as the kernel: C_n = sum_k E_k / (2k + n + 1), S_n = sum_k O_k / (2k + n + 2)
# with E_k = (-phi^2)^k / (2k)!, O_k = phi (-phi^2)^k / (2k + 1)!.
_K = np.arange(track._SERIES_TERMS)
_EVEN = np.array([(-1.0) ** k / math.factorial(2 * k) for k in _K])
_ODD = np.array([(-1.0) ** k / math.factorial(2 * k + 1) for k in _K])
_C_DIV = 1.0 / (2 * _K[None, :] + np.arange(1, 4)[:, None])     # (3, K): n = 0, 1, 2
_S_DIV = 1.0 / (2 * _K[None, :] + np.arange(2, 5)[:, None])


def _turn_integrals_np(phi: np.ndarray) -> np.ndarray:
    """(..., 6) C0, S0, C1, S1, C2, S2 elementwise: the series below |phi| = 0.5 (as the kernel),
    the closed form above."""
    power = phi[..., None] ** (2 * _K)
    series_c = (power * _EVEN) @ _C_DIV.T
    series_s = (power * phi[..., None] * _ODD) @ _S_DIV.T
    series = np.stack([series_c, series_s], axis=-1).reshape(*phi.shape, 6)
    f = np.where(np.abs(phi) < track._SERIES_LIMIT, 1.0, phi)
    sn, cs = np.sin(f), np.cos(f)
    closed = np.stack([sn / f, (1.0 - cs) / f, (f * sn + cs - 1.0) / f ** 2,
                       (sn - f * cs) / f ** 2, (f ** 2 * sn + 2.0 * f * cs - 2.0 * sn) / f ** 3,
                       (-f ** 2 * cs + 2.0 * f * sn + 2.0 * cs - 2.0) / f ** 3], axis=-1)
    return np.where((np.abs(phi) < track._SERIES_LIMIT)[..., None], series, closed)


def _rotation(angle: np.ndarray) -> np.ndarray:
    """(N, 2, 2) counter-clockwise rotations by ``angle`` (N,)."""
    rot = np.empty((len(angle), 2, 2))
    rot[:, 0, 0] = rot[:, 1, 1] = np.cos(angle)
    rot[:, 1, 0] = np.sin(angle)
    rot[:, 0, 1] = -rot[:, 1, 0]
    return rot


_TURN = np.array([-1.0, 1.0])


def _turned(v: np.ndarray) -> np.ndarray:
    """(N, 2) vectors turned by +90 degrees."""
    return v[:, ::-1] * _TURN


def ctra_batch(x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's CTRA step with ego-motion compensation for all rows of ``x`` (N, 9) at once,
    numpy only: (next states, Jacobians (N, 9, 9))."""
    th, v, a, w, ve, ae, we = x[:, 2:9].T
    turns = _turn_integrals_np(np.stack([w * t, we * t], axis=1))       # (N, 2, 6)
    obj, ego = turns[:, 0], turns[:, 1]
    rot, back = _rotation(th), _rotation(-we * t)
    mv = np.einsum                                   # batched matrix @ vector: "nij,nj->ni"
    d_obj = (v * t)[:, None] * obj[:, 0:2] + (a * t * t)[:, None] * obj[:, 2:4]
    d_ego = (ve * t)[:, None] * ego[:, 0:2] + (ae * t * t)[:, None] * ego[:, 2:4]
    q = x[:, 0:2] + mv("nij,nj->ni", rot, d_obj) - d_ego
    out = np.empty_like(x)
    out[:, 0:2] = mv("nij,nj->ni", back, q)
    out[:, 2] = th + w * t - we * t
    out[:, 3], out[:, 4], out[:, 5] = v + a * t, a, w
    out[:, 6], out[:, 7], out[:, 8] = ve + ae * t, ae, we
    dq = np.zeros((len(x), 2, 9))                    # d q / d state, q before the ego rotation
    dq[:, 0, 0] = dq[:, 1, 1] = 1.0
    dq[:, :, 2] = mv("nij,nj->ni", rot, _turned(d_obj))
    dq[:, :, 3] = mv("nij,nj->ni", rot, t * obj[:, 0:2])
    dq[:, :, 4] = mv("nij,nj->ni", rot, t * t * obj[:, 2:4])
    dq[:, :, 5] = mv("nij,nj->ni", rot, t * ((v * t)[:, None] * _turned(obj[:, 2:4])
                                             + (a * t * t)[:, None] * _turned(obj[:, 4:6])))
    dq[:, :, 6] = -t * ego[:, 0:2]
    dq[:, :, 7] = -t * t * ego[:, 2:4]
    dq[:, :, 8] = -t * ((ve * t)[:, None] * _turned(ego[:, 2:4])
                        + (ae * t * t)[:, None] * _turned(ego[:, 4:6]))
    f = np.tile(np.eye(9), (len(x), 1, 1))
    f[:, 0:2, :] = np.einsum("nij,njk->nik", back, dq)
    f[:, 0:2, 8] += t * mv("nij,nj->ni", back, -_turned(q))
    f[:, 2, 5], f[:, 2, 8], f[:, 3, 4], f[:, 6, 7] = t, -t, t, t
    return out, f


def _update_batch(x: np.ndarray, p: np.ndarray, first: int, nu: np.ndarray,
                  r: np.ndarray) -> None:
    """EKF update in place of every row with a measurement of state entries ``first`` ..
    ``first + 2`` (selection H): innovations ``nu`` (N, 3), noise variances ``r`` (N, 3) or (3,)."""
    sel = slice(first, first + 3)
    s = p[:, sel, sel] + r[..., None] * np.eye(3)
    hp = p[:, sel, :]
    gain = np.linalg.solve(s, hp).transpose(0, 2, 1)             # P H^T S^-1 (S, P symmetric)
    x += np.einsum("nij,nj->ni", gain, nu)
    p -= np.einsum("nij,njk->nik", gain, hp)
    p += p.transpose(0, 2, 1).copy()
    p *= 0.5


class _NumpyTracks:
    """The live tracks of the numpy reference: one array per quantity, a row per track."""

    def __init__(self) -> None:
        self.x, self.p, self.size = np.zeros((0, 9)), np.zeros((0, 9, 9)), np.zeros((0, 2))
        self.hits, self.misses, self.birth, self.ids = (np.zeros(0, np.int64) for _ in range(4))
        self.next_id = 0

    def select(self, rows: np.ndarray) -> None:
        for name in ("x", "p", "size", "hits", "misses", "birth", "ids"):
            setattr(self, name, getattr(self, name)[rows])

    def add(self, det: np.ndarray, ego: np.ndarray, frame: int, prior: np.ndarray) -> None:
        k = len(det)
        new = np.concatenate([det[:, :3], np.zeros((k, 3)), np.tile(ego, (k, 1))], axis=1)
        self.x = np.concatenate([self.x, new])
        self.p = np.concatenate([self.p, np.tile(np.diag(prior), (k, 1, 1))])
        self.size = np.concatenate([self.size, det[:, 3:5]])
        self.hits = np.concatenate([self.hits, np.ones(k, np.int64)])
        self.misses = np.concatenate([self.misses, np.zeros(k, np.int64)])
        self.birth = np.concatenate([self.birth, np.full(k, frame, np.int64)])
        self.ids = np.concatenate([self.ids, np.arange(self.next_id, self.next_id + k)])
        self.next_id += k

    def correct(self, matched: np.ndarray, det: np.ndarray, c: track.TrackingConfig,
                r_object: np.ndarray) -> None:
        """Box update of the matched tracks at once (heading gate, size average, turning young
        tracks that run backwards); misses of the others."""
        rows = np.flatnonzero(matched >= 0)
        self.misses[matched < 0] += 1
        if not len(rows):
            return
        box = det[matched[rows]]
        x, p = self.x[rows], self.p[rows]
        nu = box[:, :3] - x[:, :3]
        nu[:, 2] = _wrap_half(nu[:, 2])
        r = np.tile(r_object, (len(rows), 1))
        gated = np.abs(nu[:, 2]) > c.heading_gate_rad
        nu[gated, 2], r[gated, 2] = 0.0, 1e12
        _update_batch(x, p, 0, nu, r)
        x[:, 2] = _wrap(x[:, 2])
        self.hits[rows] += 1
        self.misses[rows] = 0
        gain = np.maximum(1.0 / self.hits[rows], c.size_gain)[:, None]
        self.size[rows] += gain * (box[:, 3:5] - self.size[rows])
        flip = (x[:, 3] < -c.reverse_flip_speed_mps) & (self.hits[rows] <= c.reverse_flip_max_hits)
        if flip.any():
            sign = np.array([1, 1, 1, -1, -1, 1, 1, 1, 1.0])
            x[flip, 2] = _wrap(x[flip, 2] + np.pi)
            x[flip] *= sign
            p[flip] *= sign[:, None] * sign[None, :]
        self.x[rows], self.p[rows] = x, p


def numpy_ekf_track(detections: pl.DataFrame, ego_states: pl.DataFrame,
                    config: track.TrackingConfig, stats: dict[str, int]) -> pa.Table:
    """Reference 2: the tracker's EKF written as batched numpy (every track's predict and update
    at once, einsum / batched solve), same CTRA model and noise, same cost, same greedy matching,
    same life cycle."""
    c = config
    scenario = ego_states["scenario"][0]
    frames, ego_values, boxes, starts, ends = track._scenario_inputs(detections, ego_states,
                                                                     scenario)
    r_object, r_ego, prior = _noise(c)
    tracks = _NumpyTracks()
    reported = []
    previous = None
    for k, frame in enumerate(frames):
        det = boxes[starts[k]:ends[k]]
        t = 0.0 if previous is None else c.dt_s * (frame - previous)
        previous = frame
        if t > 0.0 and len(tracks.x):
            x, f = ctra_batch(tracks.x, t)
            tracks.p = f @ tracks.p @ f.transpose(0, 2, 1) + _process_noise_batch(x, t, c)
            x[:, 2] = _wrap(x[:, 2])
            tracks.x = x
        _update_batch(tracks.x, tracks.p, 6, ego_values[k] - tracks.x[:, 6:9], r_ego)
        matched = _greedy(_cost_matrix(tracks.x, tracks.p, tracks.size, det, c))
        tracks.correct(matched, det, c, r_object)
        born = np.ones(len(det), dtype=bool)
        born[matched[matched >= 0]] = False
        tracks.select(tracks.misses < c.max_missed_frames)
        tracks.add(det[born], ego_values[k], frame, prior)
        stats["track_updates"] = stats.get("track_updates", 0) + len(tracks.x)
        shown = np.flatnonzero((tracks.hits >= c.min_hits_to_report)
                               & (tracks.misses <= c.report_max_missed))
        if len(shown):
            reported.append((frame, tracks.ids[shown], tracks.x[shown, :6], tracks.size[shown],
                             tracks.birth[shown]))
    stats["frames"] = stats.get("frames", 0) + len(frames)
    return _tracks_table(scenario, track._tracks_columns(reported))


def _small_preset() -> list[tuple[pl.DataFrame, pl.DataFrame, pa.Table]]:
    """Noisy ground truth of every scenario of the simulator's ``small`` preset (seed 0), from the
    simulated dynamics (ego and traffic; no LiDAR needed for this workload)."""
    from r3_ops.sim.presets import preset_scenarios
    from r3_ops.sim.simulate import simulate_dynamics

    scenes = []
    for spec in preset_scenarios("small"):
        dynamics = simulate_dynamics(spec, 0)
        n = len(dynamics.ego["time_s"])
        ego = pl.DataFrame({"scenario": [spec.name] * n,
                            "frame": np.arange(1, n + 1, dtype=np.int32),
                            **{c: dynamics.ego[c] for c in ("speed_mps", "accel_lon_mps2",
                                                            "yaw_rate_rps")}})
        gt = dynamics.ground_truth
        truth = pa.table({f.name: pa.array(np.full(len(gt["id"]), spec.name, dtype=object)
                                           if f.name == "scenario" else gt[f.name], type=f.type)
                          for f in GROUND_TRUTH}, schema=GROUND_TRUTH)
        detections = noisy_detections(truth, NoiseConfig(), seed=0)
        scenes.append((pl.from_arrow(detections), ego, truth))
    return scenes


def _synthetic() -> list[tuple[pl.DataFrame, pl.DataFrame, pa.Table]]:
    scenes = []
    for seed in range(N_SCENES):
        ego, truth = synthetic_traffic(f"bench_{seed}", N_FRAMES, seed=seed, mean_gap_m=45.0)
        detections = noisy_detections(truth, NoiseConfig(max_range_m=50.0), seed=seed)
        scenes.append((pl.from_arrow(detections), pl.from_arrow(ego), truth))
    return scenes


def _workloads() -> list[tuple[str, list[tuple[pl.DataFrame, pl.DataFrame, pa.Table]]]]:
    workloads = []
    try:
        workloads.append(("simulator `small` preset (seed 0), noisy ground truth "
                          "(default NoiseConfig)", _small_preset()))
    except ImportError as error:       # the simulator is not part of this checkout
        workloads.append((f"simulator `small` preset unavailable ({error})", []))
    workloads.append((f"{N_SCENES} synthetic_traffic scenes x {N_FRAMES} frames, noisy ground "
                      "truth (default NoiseConfig, 50 m detection range)", _synthetic()))
    return [w for w in workloads if w[1]]


def _time(function, scenes) -> tuple[float, float, dict[str, int], list[pa.Table]]:
    """Process CPU seconds and wall seconds of ``function`` over ``scenes``, its counts and
    outputs."""
    stats: dict[str, int] = {}
    outputs = []
    cpu, wall = time.process_time(), time.perf_counter()
    for detections, ego, _ in scenes:
        outputs.append(function(detections, ego, stats))
    return time.process_time() - cpu, time.perf_counter() - wall, stats, outputs


def _check_ctra() -> float:
    """Largest difference between :func:`ctra_batch` and the kernel's model and Jacobian at states
    spread over the ranges the workloads reach (relative to 1 + |value|)."""
    rng = np.random.default_rng(0)
    states = rng.normal(0.0, [20.0, 10.0, 3.0, 10.0, 2.0, 0.4, 10.0, 1.0, 0.3], size=(500, 9))
    states[:50, 5] = states[:50, 8] = 0.0                  # straight driving: the series branch
    out, jac = ctra_batch(states, track.DEFAULT.dt_s)
    ref_out = track.motion_model(states, track.DEFAULT.dt_s)
    ref_jac = track.motion_jacobian(states, track.DEFAULT.dt_s)
    return max(float(np.max(np.abs(out - ref_out) / (1 + np.abs(ref_out)))),
               float(np.max(np.abs(jac - ref_jac) / (1 + np.abs(ref_jac)))))


OURS = "r3_ops.tracking.track (batched numba EKF, greedy)"
FILTERPY = "reference 1: filterpy EKF per track + linear_sum_assignment"
NUMPY_EKF = "reference 2: vectorised numpy EKF (all tracks batched, einsum), greedy"


def _workload_lines(label: str, scenes, implementations) -> list[str]:
    """Markdown lines of one workload: every implementation's speed and quality, and the speed-up
    of ours over each reference and over the strongest (fastest) one."""
    results = {}
    for name, function in implementations:
        seconds, wall, stats, outputs = _time(function, scenes)
        truth = pa.concat_tables([s[2] for s in scenes])
        quality = summarize_quality(tracking_quality(pa.concat_tables(outputs), truth))
        results[name] = (stats["frames"] / seconds, stats, quality.row(0, named=True), seconds,
                         stats["frames"] / wall)
    n_frames = sum(s[1].height for s in scenes)
    per_frame = sum(s[0].height for s in scenes) / n_frames
    lines = [f"Workload: {label}; {len(scenes)} scenarios, {n_frames:,} frames, "
             f"{per_frame:.1f} detections per frame.", "",
             "| implementation | frames/s (CPU) | frames/s (wall) | tracks updated/s (CPU) "
             "| live tracks/frame | MOTA | IDF1 | speed RMSE (m/s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, (fps, stats, q, seconds, wall_fps) in results.items():
        lines.append(f"| {name} | {fps:,.0f} | {wall_fps:,.0f} | "
                     f"{stats['track_updates'] / seconds:,.0f} | "
                     f"{stats['track_updates'] / stats['frames']:.1f} | {q['mota']:.3f} | "
                     f"{q['idf1']:.3f} | {q['speed_rmse_mps']:.3f} |")
    ours = results[OURS][0]
    references = {name: r[0] for name, r in results.items() if name != OURS}
    strongest = max(references, key=references.get)
    each = "; ".join(f"{ours / fps:.1f}x over {name.split(':')[0]}"
                     for name, fps in references.items())
    return lines + ["", f"Speed-up (frames/s per CPU second) over the strongest reference ({strongest.split(':')[0]}, "
                        f"the {strongest.split(': ')[1]}): **{ours / references[strongest]:.1f}x** "
                        f"({each}); target >= 1,000 frames/s "
                        f"{'met' if ours >= 1000 else 'NOT met'}.", ""]


def main() -> str:
    config = track.DEFAULT

    def ours(detections, ego, stats):
        scenario = ego["scenario"][0]
        return _tracks_table(scenario, track.track_scenario(detections, ego, config, scenario,
                                                            stats))

    implementations = ((OURS, ours),
                       (FILTERPY, lambda d, e, stats: reference_track(d, e, config, stats)),
                       (NUMPY_EKF, lambda d, e, stats: numpy_ekf_track(d, e, config, stats)))
    lines = ["## Tracking speed (issue 5)", "",
             "One core (NUMBA_NUM_THREADS=1, OMP_NUM_THREADS=1, OPENBLAS_NUM_THREADS=1), all "
             "implementations in the same run on the same detections; quality columns: vehicles "
             "within 30 m (`tracking_quality`). Rates per CPU second of this process (the rate "
             "on a dedicated core; the machine is shared, wall rates alongside). The numpy EKF's CTRA model and Jacobian agree with "
             f"the kernel's to {_check_ctra():.1e} (relative).", ""]
    for label, scenes in _workloads():
        ours(*scenes[0][:2], {})                      # compile / warm the numba kernels
        lines += _workload_lines(label, scenes, implementations)
    lines.append(f"Machine load during the run (1-min load average): {os.getloadavg()[0]:.1f} on "
                 f"{os.cpu_count()} cores; figures are slower under load.")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    print(main())
