"""The configs of the sources stage: MCAP frame assembly (:mod:`r3_ops.sources.ingest`) and the
release import (:mod:`r3_ops.sources.release`), which re-export them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class IngestConfig:
    """Frame assembly parameters (REFERENCE §3)."""

    version: str = "4"
    """Bumped whenever the ingest's output for the same log changes."""
    max_sensor_offset_s: float = 0.05
    """s; largest |stamp difference| between a frame's front-left sweep and the front-right /
    rear sweep (and ground truth) matched to it."""
    max_ins_gap_s: float = 0.1
    """s; largest gap between the two INS samples that bracket a frame time for it to count as
    covered (interpolated); beyond it the nearest sample is held and the frame is incomplete."""
    max_message_delay_s: float = 0.3
    """s; how far past a frame's time the stream must have moved (in log time) before the frame
    is assembled, i.e. the longest header-stamp-to-log-time delay a message may have and still be
    used. Bounds the buffered frames to about ``10 Hz x (offset + delay)``."""
    motion_compensation: bool = True
    """Move every point from its capture time to the frame time with the INS
    (:mod:`r3_ops.sources.ingest` docs). Off (an ablation): points stay where they were relative to the ego when captured; their
    ``capture_dt_us`` is kept, but the tracker's capture-time model assumes compensated points
    (``bench/bench_motion.py`` shows both)."""
    position_quantum_m: float = 2.0 ** -10
    """m; point coordinates are stored on this grid (about 1 mm; a binary fraction, so float32
    holds it exactly and its low mantissa bytes are zeros that zstd removes: 180 instead of 328 KB
    per 33,000-point frame). Velodyne packets give ranges in 2 mm units (VLP-16 user manual,
    data packet format), so the rounding (at most half the grid, 0.49 mm per axis) is a quarter
    of the sensor's own resolution step and far below its 3 cm accuracy."""
    sweep_duration_s: float = 0.1
    """s; longest capture span of one sweep (a VLP-16 turns once in 100 ms at 10 Hz): with
    compensation the INS must be buffered until ``max_sensor_offset_s + sweep_duration_s`` after
    the frame time."""

    def __post_init__(self) -> None:
        for name in ("max_sensor_offset_s", "max_ins_gap_s", "max_message_delay_s",
                     "sweep_duration_s", "position_quantum_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IngestConfig.{name} must be > 0, got {getattr(self, name)}")
        span = self.max_sensor_offset_s + self.sweep_duration_s
        if self.motion_compensation and self.max_message_delay_s <= span:
            raise ValueError(f"IngestConfig.max_message_delay_s ({self.max_message_delay_s} s) "
                             f"must exceed max_sensor_offset_s + sweep_duration_s ({span} s) for "
                             f"motion compensation (the INS up to the last point's time)")


@dataclass(frozen=True)
class ReleaseConfig:
    """How release frames become table rows."""

    version: str = "1"
    """Code version of the importer (bumped when its output changes)."""
    frame_period_s: float = 0.1
    """Time between consecutive frame files, s (the release is 10 Hz); ``time_s`` is
    ``(frame - 1) * frame_period_s``."""
