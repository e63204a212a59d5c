"""Box centres of vehicles at 90 km/h ego speed, with and without motion compensation (issue 12).

Each case is a drive-by log (:mod:`r3_ops.sim.drive_by`: the ego at 25 m/s, one vehicle on the
next lane, every ray cast from where the sensor and the vehicle are at its firing time, sweeps
starting 0, 20 and 40 ms after the frame time), run through the production chain: ingest
(``IngestConfig.motion_compensation`` on or off), the detector, the tracker. Reported per case:

- detection centre error against the truth at the detection's ``capture_dt_s`` (where the vehicle
  was when its points were seen: what a single sweep can show), and against the truth at the frame
  time;
- track centre error against the truth at the frame time, over the frames after the track's
  first :data:`SETTLED_FRAMES` (its speed has settled), with the tracker's capture-time
  measurement model and, for comparison, with every ``capture_dt_s`` set to 0 (a tracker that takes a box to be at the frame
  time).

Nothing here is timed; the seeds and cases are fixed, so the table is the same on every machine.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import polars as pl

from r3_ops.perception.detect import detect
from r3_ops.sim.drive_by import DriveBy, vehicle_in_base_link, write_drive_by
from r3_ops.sources.ingest import IngestConfig, read_log
from r3_ops.tracking.track import run

CASES: dict[str, DriveBy] = {
    "alongside at 90 km/h, right lane": DriveBy(other_speed_mps=25.0, gap_m=8.0, lateral_m=-3.5),
    "alongside at 90 km/h, left lane": DriveBy(other_speed_mps=25.0, gap_m=10.0, lateral_m=3.5),
    "overtaken, 60 km/h": DriveBy(other_speed_mps=16.7, gap_m=15.0, lateral_m=-3.5),
    "oncoming, 90 km/h": DriveBy(other_speed_mps=-25.0, gap_m=40.0, lateral_m=3.5),
    "parked": DriveBy(other_speed_mps=0.0, gap_m=30.0, lateral_m=-3.5),
}
SEEDS = (0, 1, 2)
SETTLED_FRAMES = 10
"""A track's first frames, left out of its error: its speed starts at 0 (the tracker's prior) and
takes about 1 s to settle within 1 m/s of the truth."""


class CentreErrors(NamedTuple):
    """Per-box centre errors of one drive-by, m."""

    detections: int
    frames: int
    at_capture: np.ndarray
    at_frame: np.ndarray
    track: np.ndarray
    track_without_capture_time: np.ndarray


def _track_errors(drive: DriveBy, detections: pl.DataFrame, ego: pl.DataFrame) -> np.ndarray:
    tracks = pl.from_arrow(run(detections, ego))
    settled = tracks.filter(pl.col("age") > SETTLED_FRAMES)
    x, y, _ = vehicle_in_base_link(drive, (settled["frame"].to_numpy() - 1) * 0.1)
    return np.hypot(settled["x"].to_numpy() - x, settled["y"].to_numpy() - y)


def centre_errors(drive: DriveBy, compensate: bool, seed: int, directory: Path) -> CentreErrors:
    """Write ``drive`` with ``seed`` into ``directory``, ingest, detect, track; the errors."""
    path = write_drive_by(directory / f"drive_by_{seed}_{abs(hash(drive))}.mcap", drive, seed)
    points, ego, _, _ = read_log(path, IngestConfig(motion_compensation=compensate))
    det, ego = pl.from_arrow(detect(points)), pl.from_arrow(ego)
    t = (det["frame"].to_numpy() - 1) * 0.1
    cx, cy = det["cx"].to_numpy(), det["cy"].to_numpy()
    x, y, _ = vehicle_in_base_link(drive, t, det["capture_dt_s"].to_numpy())
    x0, y0, _ = vehicle_in_base_link(drive, t)
    return CentreErrors(det.height, drive.n_frames, np.hypot(cx - x, cy - y), np.hypot(cx - x0, cy - y0),
                        _track_errors(drive, det, ego),
                        _track_errors(drive, det.with_columns(capture_dt_s=pl.lit(0.0)), ego))


def _cell(values: np.ndarray) -> str:
    return f"{np.median(values):.2f} / {values.max():.2f}" if values.size else "-"


def main() -> str:
    lines = ["## Box centres of vehicles at 90 km/h ego speed (issue 12)", "",
             f"Drive-by logs (`r3_ops/sim/drive_by.py`), seeds {', '.join(map(str, SEEDS))} pooled; "
             "centre errors in m as median / max. \"capture\": detection against the truth at its "
             "`capture_dt_s`; \"frame\": against the truth at the frame time; \"track\": the "
             f"tracker's output at the frame time after a track's first {SETTLED_FRAMES} frames; "
             "\"track, tau = 0\": the same with every `capture_dt_s` set to 0.", "",
             "| case | compensation | found | capture | frame | track | track, tau = 0 |",
             "|---|---|---:|---:|---:|---:|---:|"]
    with tempfile.TemporaryDirectory() as tmp:
        for name, drive in CASES.items():
            for compensate in (True, False):
                runs = [centre_errors(drive, compensate, seed, Path(tmp)) for seed in SEEDS]
                pooled = {field: np.concatenate([getattr(r, field) for r in runs])
                          for field in ("at_capture", "at_frame", "track", "track_without_capture_time")}
                found = f"{sum(r.detections for r in runs)}/{sum(r.frames for r in runs)}"
                lines.append(f"| {name} | {'on' if compensate else 'off'} | {found} | "
                             + " | ".join(_cell(pooled[f]) for f in pooled) + " |")
    lines += ["", "Compensation brings every return to the frame time for the ego's motion; a moving "
              "vehicle's returns stay where it was when they were captured (up to 140 ms later), "
              "which its box's `capture_dt_s` says and the tracker's measurement model uses."]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
