"""The simulator's sweeps move with the ego (issue 12): every ray is cast from the sensor pose at
its firing time, so after ingest's motion compensation (INS, to the frame time) the returns of
parked cars lie on their ground-truth boxes; without compensation they are smeared by the
distance driven since the frame time (up to 140 ms: 40 ms phase offset and a 100 ms turn)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import polars as pl
import pytest

from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.simulate import write_scenario
from r3_ops.sources.ingest import IngestConfig, read_log

KEY = "urban/any/expert"
BODY_Z_M = (0.4, 1.0)
"""m above the ground: a parked car's doors and wings (below the glass, above the wheels)."""
SHELL_M = 0.3
"""m: returns this close around a parked car's footprint (and not that close to another labelled
object) are counted as its own."""


def _footprint_m(xy: np.ndarray, box: dict, ends: bool = False) -> np.ndarray:
    """How far each point lies outside ``box``'s footprint (ground-truth row; m, <= 0 inside); with
    ``ends``, only beyond its front and rear faces (inf for points beside the box)."""
    c, s = np.cos(box["theta"]), np.sin(box["theta"])
    dx, dy = xy[:, 0] - box["x"], xy[:, 1] - box["y"]
    along, across = np.abs(c * dx + s * dy) - box["l"] / 2, np.abs(-s * dx + c * dy) - box["w"] / 2
    if ends:
        return np.where(across < -0.1, along, np.inf)
    return np.maximum(along, across)


def _outside_m(points: pl.DataFrame, truth: pl.DataFrame, ends: bool = False) -> np.ndarray:
    """For the car-body-height returns within ``SHELL_M`` of each parked car within 20 m (and not
    that close to any other labelled object), how far each lies outside the car's ground-truth
    footprint (m, <= 0 inside), over all frames."""
    body = points.filter(pl.col("z").is_between(*BODY_Z_M))
    out = []
    for (frame,), objects in truth.group_by(["frame"]):
        xy = body.filter(pl.col("frame") == frame).select("x", "y").to_numpy().astype(np.float64)
        rows = list(objects.iter_rows(named=True))
        outside = np.array([_footprint_m(xy, box) for box in rows]).reshape(len(rows), len(xy))
        for k, car in enumerate(rows):
            if not car["parked"] or car["x"] ** 2 + car["y"] ** 2 > 20.0 ** 2:
                continue
            others = np.delete(outside, k, axis=0)
            alone = others.min(axis=0) > SHELL_M if len(others) else np.ones(len(xy), bool)
            mine = _footprint_m(xy, car, ends) if ends else outside[k]
            out.append(mine[(mine < SHELL_M) & (mine > -1.5) & alone])
    return np.concatenate(out) if out else np.zeros(0)


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_parked_cars_returns_land_on_their_boxes_once_compensated(tmp_path, seed):
    spec = replace(next(s for s in preset_scenarios("tiny") if s.partition_key == KEY), n_frames=12)
    path = write_scenario(spec, seed, tmp_path / KEY / f"{spec.name}.mcap", "tiny")
    found = {}
    for name, config in (("compensated", IngestConfig()), ("raw", IngestConfig(motion_compensation=False))):
        points, ego, truth, _ = read_log(path, config)
        points, truth = pl.from_arrow(points), pl.from_arrow(truth)
        found[name] = _outside_m(points, truth), np.abs(_outside_m(points, truth, ends=True))
    speed = pl.from_arrow(ego)["speed_mps"].to_numpy()
    assert speed.mean() > 4.0, "the ego must drive for the test to mean something"
    (near, ends), (_, raw_ends) = found["compensated"], found["raw"]
    assert len(near) > 5_000 and len(ends) > 1_000
    # on the surface within the range noise (1.5 cm) and the INS noise
    assert np.quantile(near, 0.9) < 0.04
    assert np.median(ends) < 0.04
    # the front and rear faces land where the car was 40-140 ms after the frame time: 0.35-1.3 m
    # along the street at about 9 m/s
    assert np.median(raw_ends) > 0.3
