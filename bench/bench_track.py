"""Benchmark of the tracker (issue 5): tracks updated per second and frames per second on one core,
side by side with a reference built from off-the-shelf parts in the same run: a ``filterpy``
``ExtendedKalmanFilter`` per track (same 9-state CTRA model, Jacobian and noise) with
``scipy.optimize.linear_sum_assignment`` on the same cost matrix.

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


def _process_noise(x: np.ndarray, t: float, c: track.TrackingConfig) -> np.ndarray:
    """The tracker's process noise (same Gamma diag Gamma^T + diagonal as the numba kernel)."""
    t2, t3 = t * t, t ** 3
    gam = np.zeros((4, 9))
    ct, st, v = np.cos(x[2]), np.sin(x[2]), x[3]
    gam[0, [0, 1, 3, 4]] = ct * t3 / 6, st * t3 / 6, t2 / 2, t
    gam[1, [0, 1, 2, 5]] = -st * v * t3 / 6, ct * v * t3 / 6, t2 / 2, t
    gam[2, [0, 6, 7]] = -t3 / 6, t2 / 2, t
    gam[3, [0, 1, 2, 8]] = x[1] * t2 / 2, -x[0] * t2 / 2, -t2 / 2, t
    q = gam.T @ np.diag([c.jerk_std_mps3 ** 2, c.yaw_acceleration_std_rps2 ** 2,
                         c.ego_jerk_std_mps3 ** 2, c.ego_yaw_acceleration_std_rps2 ** 2]) @ gam
    q[[0, 1], [0, 1]] += c.position_process_std_m ** 2
    q[2, 2] += c.heading_process_std_rad ** 2
    return q


def _wrap_half(angle):
    return (angle + 0.5 * np.pi) % np.pi - 0.5 * np.pi


H_OBJECT = np.eye(9)[0:3]
H_EGO = np.eye(9)[6:9]


def _residual(z, hx):
    r = z - hx
    r[2] = _wrap_half(r[2])
    return r


def reference_track(detections: pl.DataFrame, ego_states: pl.DataFrame,
                    config: track.TrackingConfig, stats: dict[str, int]) -> pa.Table:
    """The reference tracker: filterpy EKF per track + Hungarian assignment, same life cycle."""
    c = config
    ego = ego_states.sort("frame")
    frames = ego["frame"].to_numpy()
    ego_values = ego.select("speed_mps", "accel_lon_mps2", "yaw_rate_rps").to_numpy()
    det = detections.sort("frame", "object_index")
    det_frames = det["frame"].to_numpy()
    boxes = track._normalise_boxes(det.select("cx", "cy", "yaw", "length", "width").to_numpy())
    r_object = np.diag([c.position_std_m ** 2, c.position_std_m ** 2, c.heading_std_rad ** 2])
    r_ego = np.diag([c.ego_speed_std_mps ** 2, c.ego_acceleration_std_mps2 ** 2,
                     c.ego_yaw_rate_std_rps ** 2])
    prior = np.array([c.position_std_m, c.position_std_m, c.heading_std_rad,
                      c.initial_speed_std_mps, c.initial_acceleration_std_mps2,
                      c.initial_yaw_rate_std_rps, c.ego_speed_std_mps,
                      c.ego_acceleration_std_mps2, c.ego_yaw_rate_std_rps]) ** 2
    live: list[dict] = []
    next_id = 0
    rows = []
    scenario = ego["scenario"][0]
    for k, frame in enumerate(frames):
        frame_det = boxes[np.searchsorted(det_frames, frame):
                          np.searchsorted(det_frames, frame, side="right")]
        for tr in live:
            if k > 0:
                f = track.motion_jacobian(tr["ekf"].x[:, 0], c.dt_s)[0]
                tr["ekf"].F = f
                tr["ekf"].Q = _process_noise(track.motion_model(tr["ekf"].x[:, 0], c.dt_s)[0],
                                             c.dt_s, c)
                tr["ekf"].predict()
                tr["ekf"].x[2, 0] = (tr["ekf"].x[2, 0] + np.pi) % (2 * np.pi) - np.pi
            tr["ekf"].update(ego_values[k][:, None], lambda x: H_EGO, lambda x: H_EGO @ x,
                             R=r_ego)
        cost = np.full((len(live), len(frame_det)), np.inf)
        if live and len(frame_det):
            x = np.array([tr["ekf"].x[:3, 0] for tr in live])
            p = np.array([tr["ekf"].P[:3, :3] for tr in live])
            size = np.array([tr["size"] for tr in live])
            dx = frame_det[None, :, 0] - x[:, None, 0]
            dy = frame_det[None, :, 1] - x[:, None, 1]
            s00 = p[:, 0, 0, None] + c.position_std_m ** 2
            s11 = p[:, 1, 1, None] + c.position_std_m ** 2
            s01 = p[:, 0, 1, None]
            m2 = (s11 * dx ** 2 - 2 * s01 * dx * dy + s00 * dy ** 2) / (s00 * s11 - s01 ** 2)
            dth = _wrap_half(frame_det[None, :, 2] - x[:, None, 2])
            m2 += np.minimum(dth ** 2 / (p[:, 2, 2, None] + c.heading_std_rad ** 2),
                             c.heading_cost_cap)
            m2 += c.size_weight * (((frame_det[None, :, 3] - size[:, None, 0]) / c.size_std_m) ** 2
                                   + ((frame_det[None, :, 4] - size[:, None, 1])
                                      / c.size_std_m) ** 2)
            ok = (dx ** 2 + dy ** 2 <= c.max_distance_m ** 2) & (m2 <= c.max_cost)
            cost = np.where(ok, m2, np.inf)
        matched = np.full(len(live), -1)
        if np.isfinite(cost).any():
            rows_i, cols_j = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
            good = np.isfinite(cost[rows_i, cols_j])
            matched[rows_i[good]] = cols_j[good]
        used = np.zeros(len(frame_det), bool)
        for tr, j in zip(live, matched):
            if j < 0:
                tr["misses"] += 1
                continue
            used[j] = True
            z = frame_det[j, :3].copy()
            r = r_object.copy()
            if abs(_wrap_half(z[2] - tr["ekf"].x[2, 0])) > c.heading_gate_rad:
                z[2], r[2, 2] = tr["ekf"].x[2, 0], 1e12
            tr["ekf"].update(z[:, None], lambda x: H_OBJECT, lambda x: H_OBJECT @ x, R=r,
                             residual=lambda a, b: _residual(a[:, 0], b[:, 0])[:, None])
            tr["ekf"].x[2, 0] = (tr["ekf"].x[2, 0] + np.pi) % (2 * np.pi) - np.pi
            tr["hits"] += 1
            tr["misses"] = 0
            gain = max(1.0 / tr["hits"], c.size_gain)
            tr["size"] = tr["size"] + gain * (frame_det[j, 3:5] - tr["size"])
            if (tr["ekf"].x[3, 0] < -c.reverse_flip_speed_mps
                    and tr["hits"] <= c.reverse_flip_max_hits):
                flip = np.diag([1, 1, 1, -1, -1, 1, 1, 1, 1.0])
                tr["ekf"].x = flip @ tr["ekf"].x
                tr["ekf"].x[2, 0] = (tr["ekf"].x[2, 0] + 2 * np.pi) % (2 * np.pi) - np.pi
                tr["ekf"].P = flip @ tr["ekf"].P @ flip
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
        for tr in live:
            if tr["hits"] >= c.min_hits_to_report and tr["misses"] <= c.report_max_missed:
                x = tr["ekf"].x[:, 0]
                rows.append((scenario, int(frame), tr["id"], *x[:6], *tr["size"],
                             int(frame - tr["birth"] + 1)))
    stats["frames"] = stats.get("frames", 0) + len(frames)
    columns = list(zip(*rows)) if rows else [[] for _ in TRACKS.names]
    return pa.table({name: pa.array(col, type=TRACKS.field(name).type)
                     for name, col in zip(TRACKS.names, columns)}, schema=TRACKS)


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


def _time(function, scenes) -> tuple[float, dict[str, int], list[pa.Table]]:
    stats: dict[str, int] = {}
    outputs = []
    start = time.perf_counter()
    for detections, ego, _ in scenes:
        outputs.append(function(detections, ego, stats))
    return time.perf_counter() - start, stats, outputs


def main() -> str:
    config = track.DEFAULT

    def ours(detections, ego, stats):
        columns = track.track_scenario(detections, ego, config, ego["scenario"][0], stats)
        columns["scenario"] = np.full(len(columns["frame"]), ego["scenario"][0], dtype=object)
        return pa.table({n: pa.array(columns[n], type=TRACKS.field(n).type)
                         for n in TRACKS.names}, schema=TRACKS)

    def reference(detections, ego, stats):
        return reference_track(detections, ego, config, stats)

    lines = ["## Tracking speed (issue 5)", "",
             "One core (NUMBA_NUM_THREADS=1, OMP_NUM_THREADS=1), both implementations in the same "
             "run on the same detections; quality columns: vehicles within 30 m "
             "(`tracking_quality`).", ""]
    for label, scenes in _workloads():
        ours(*scenes[0][:2], {})                      # compile / warm the numba kernels
        results = {}
        for name, function in (("r3_ops.tracking.track (batched numba EKF, greedy)", ours),
                               ("reference (filterpy EKF per track + linear_sum_assignment)",
                                reference)):
            seconds, stats, outputs = _time(function, scenes)
            truth = pa.concat_tables([s[2] for s in scenes])
            quality = summarize_quality(tracking_quality(pa.concat_tables(outputs), truth))
            results[name] = (seconds, stats, quality.row(0, named=True))
        n_frames = sum(s[1].height for s in scenes)
        per_frame = sum(s[0].height for s in scenes) / n_frames
        lines += [f"Workload: {label}; {len(scenes)} scenarios, {n_frames:,} frames, "
                  f"{per_frame:.1f} detections per frame.", "",
                  "| implementation | frames/s | tracks updated/s | live tracks/frame | MOTA "
                  "| IDF1 | speed RMSE (m/s) |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for name, (seconds, stats, q) in results.items():
            lines.append(f"| {name} | {stats['frames'] / seconds:,.0f} | "
                         f"{stats['track_updates'] / seconds:,.0f} | "
                         f"{stats['track_updates'] / stats['frames']:.1f} | {q['mota']:.3f} | "
                         f"{q['idf1']:.3f} | {q['speed_rmse_mps']:.3f} |")
        (ours_s, ours_stats, _), (ref_s, ref_stats, _) = results.values()
        fps = ours_stats["frames"] / ours_s
        ratio = fps / (ref_stats["frames"] / ref_s)
        lines += ["", f"Speed-up (frames/s, ours / reference): **{ratio:.1f}x**; "
                  f"target >= 1,000 frames/s {'met' if fps >= 1000 else 'NOT met'}.", ""]
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    print(main())
