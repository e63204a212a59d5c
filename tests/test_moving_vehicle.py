"""Issue 12: a moving vehicle's box centre at 90 km/h ego speed, through the production chain.

Drive-by logs (:mod:`r3_ops.sim.drive_by`: every ray cast from where the sensor and the vehicle
are at its firing time, the three sweeps 0, 20 and 40 ms after the frame time) are ingested with
motion compensation, detected and tracked. A detection is the box where the vehicle was when its
points were captured (``capture_dt_s``); the tracker brings it to the frame time.
"""

from __future__ import annotations

import numpy as np
import pytest

from r3_ops.sim.drive_by import DriveBy
from support.bench import bench_module

BENCH = bench_module("motion")
MOVING = {"alongside, right lane": DriveBy(other_speed_mps=25.0, gap_m=8.0, lateral_m=-3.5),
          "alongside, left lane": DriveBy(other_speed_mps=25.0, gap_m=10.0, lateral_m=3.5),
          "overtaken at 60 km/h": DriveBy(other_speed_mps=16.7, gap_m=15.0, lateral_m=-3.5)}


@pytest.mark.parametrize("seed", [0, 5])
@pytest.mark.parametrize("case", sorted(MOVING))
def test_moving_vehicle_box_centre_within_0_2_m_at_90_km_h(tmp_path, case, seed):
    drive = MOVING[case]
    errors = BENCH.centre_errors(drive, True, seed, tmp_path)
    assert errors.detections == drive.n_frames  # found in every frame
    # the box is where the vehicle was at its capture time ...
    assert np.median(errors.at_capture) < 0.2 and np.quantile(errors.at_capture, 0.9) < 0.35
    # ... which is metres from where it is at the frame time (0.05-0.12 s at 17-25 m/s over ground)
    assert np.median(errors.at_frame) > 0.8
    # the track, once its speed has settled, is where the vehicle is at the frame time
    assert errors.track.size >= drive.n_frames - BENCH.SETTLED_FRAMES - 3
    assert np.median(errors.track) < 0.2
    # a tracker that took the box to be at the frame time would be off by the capture delay
    assert np.median(errors.track_without_capture_time) > 0.8


def test_without_compensation_a_parked_car_is_off_by_the_distance_driven(tmp_path):
    drive = DriveBy(other_speed_mps=0.0, gap_m=15.0, lateral_m=-3.5, n_frames=8)
    on = BENCH.centre_errors(drive, True, 3, tmp_path)
    off = BENCH.centre_errors(drive, False, 3, tmp_path)
    assert np.median(on.at_frame) < 0.15
    # 25 m/s for the 50-90 ms between the frame time and the returns: 1.2-2.3 m
    assert np.median(off.at_frame) > 1.0


def test_a_drive_by_refuses_an_unknown_vehicle_class():
    with pytest.raises(ValueError, match="unknown vehicle class 'tank'"):
        DriveBy(vehicle_class="tank")
