"""Nuisance features and the label-leakage classifier (issue 13), on synthetic frames whose answer
is known and on the simulator's FMTC scenarios (dynamics only: ground truth as the objects)."""

import numpy as np
import polars as pl

from r3_ops.learning import nuisance
from r3_ops.sim.behaviours import NUISANCE, encounter_share
from r3_ops.sim.presets import PARITY_KEY, preset_scenarios


def _frames(n_scenarios: int, frames: int, objects_expert: float, objects_abnormal: float, seed: int = 0):
    """Ego states and objects of ``n_scenarios`` per class; Poisson object counts per frame."""
    rng = np.random.default_rng(seed)
    ego, obj, is_expert = [], [], {}
    for kind, rate in (("expert", objects_expert), ("abnormal", objects_abnormal)):
        for i in range(n_scenarios):
            name = f"{kind}_scenario_{i:03d}"
            is_expert[name] = kind == "expert"
            ego.append(pl.DataFrame({"scenario": [name] * frames, "frame": np.arange(1, frames + 1, dtype=np.int32),
                                     "speed_mps": rng.uniform(8, 12, frames)}))
            for f in range(1, frames + 1):
                for k in range(rng.poisson(rate)):
                    obj.append((name, f, k, rng.uniform(-40, 40), rng.uniform(-8, 8), rng.normal(0, 0.2),
                                rng.uniform(8, 12)))
    objects = pl.DataFrame(obj, schema=["scenario", "frame", "id", "x", "y", "theta", "v"], orient="row")
    return pl.concat(ego), objects.with_columns(pl.col("frame").cast(pl.Int32)), is_expert


def test_features_count_objects_and_fill_empty_frames():
    ego, objects, is_expert = _frames(2, 10, 1.0, 0.0)
    table = nuisance.nuisance_features(ego, objects, is_expert)
    assert len(table) == len(ego)
    counts = objects.group_by("scenario", "frame").len()
    joined = table.join(counts, on=["scenario", "frame"], how="left").with_columns(pl.col("len").fill_null(0))
    assert (joined["n_objects"] == joined["len"]).all()
    empty = table.filter(pl.col("n_objects") == 0)
    assert (empty["nearest_m"] == nuisance.NO_OBJECT_DISTANCE_M).all() and (empty["mean_age"] == 0).all()
    assert table["scenario_frames"].unique().to_list() == [10.0]
    # ground truth has no age: frames since the id first appeared
    one = table.filter((pl.col("scenario") == "expert_scenario_000") & (pl.col("n_objects") > 0))
    assert one["mean_age"].max() > 0


def test_leakage_check_fails_on_a_leak_and_passes_without():
    ego, objects, is_expert = _frames(6, 30, 2.0, 0.2)
    leaky = nuisance.leakage_auroc(nuisance.nuisance_features(ego, objects, is_expert))
    ego, objects, is_expert = _frames(6, 30, 0.8, 0.8, seed=1)
    fair = nuisance.leakage_auroc(nuisance.nuisance_features(ego, objects, is_expert))
    assert leaky > 0.8  # far above the 0.6 limit: the check fails on a leak
    assert fair <= 0.6


def test_small_preset_fmtc_expert_clips_take_abnormal_lengths():
    small = preset_scenarios("small")
    expert = [s.n_frames for s in small if s.partition_key == PARITY_KEY]
    abnormal = {s.n_frames for s in small if s.partition_key.startswith("fmtc/") and s.data_type == "abnormal"}
    assert len(expert) > 5
    assert set(expert[:-1]) <= abnormal  # the last clip takes the remainder
    tiny = preset_scenarios("tiny")
    assert {s.n_frames for s in tiny if s.partition_key.startswith("fmtc/")} == {30}


def test_encounter_share_is_the_hazard_actor_frame_share():
    share = encounter_share()
    assert 0.3 < share < 0.8


def test_every_fmtc_behaviour_draws_the_same_background():
    """Expert and every abnormal FMTC situation populate the same routes at the same density
    (before issue 13 the abnormal ones had one direction only, at 2-5 vehicles/km/lane)."""
    from r3_ops.sim.simulate import run_dynamics

    spawn = {}
    starts = []
    for spec in preset_scenarios("small"):
        if not spec.partition_key.startswith("fmtc/"):
            continue
        world, _ = run_dynamics(spec, 3)
        spawn[spec.behaviour] = world.traffic.spawn_routes
        if spec.behaviour in ("rapid_acceleration", "weaving", "two_lanes", "stopped_vehicle"):
            starts.append(world.ego.x)
    wanted = {r: NUISANCE.fmtc_background_per_km_lane for r in NUISANCE.fmtc_routes}
    assert "expert_fmtc" in spawn and len(spawn) >= 10  # small holds 10 of the 13 abnormal behaviours
    assert all(s == wanted for s in spawn.values()), spawn
    assert len(set(np.round(starts, 1))) == len(starts) > 3  # no common start point
    assert all(NUISANCE.start_x_m[0] - 1 <= x <= NUISANCE.start_x_m[1] + 1 for x in starts)
