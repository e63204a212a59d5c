"""Features: per-frame 33-d state and 2-d action, splits for both protocols, multi-frame samples.

REFERENCE §6 and §8. :func:`build_features` turns ``ego_states`` and ``tracks`` into the
``features`` table, one row per frame; :func:`sample_arrays` cuts it into model inputs.

State (columns ``s00 .. s32`` for the default five vehicles, float32):

- ``s00`` ego speed (m/s), ``s01`` lane deviation (m), ``s02`` decision code (as a number);
- per vehicle ``k = 0..4`` the six values ``s(3+6k) .. s(8+6k)``: longitudinal ``x`` and
  lateral ``y`` position in the ego frame (m), heading relative to the ego (rad), linear velocity
  (m/s), linear acceleration (m/s^2), angular velocity (rad/s).

Vehicle order and dummies (``FeatureConfig.dummies``):

- ``"paper"`` (default, the paper's text): vehicles nearest first by Euclidean distance
  ``sqrt(x^2 + y^2)`` in the ego frame (ties keep the frame's list order); missing vehicles are
  dummies with position, relative heading and angular velocity 0 and linear velocity and
  acceleration equal to the ego's speed and longitudinal acceleration.
- ``"baseline"`` (the public baseline code): the first vehicles in the frame's list order (the
  row order of ``tracks`` within a frame), dummies all zero.

With more vehicles than ``n_vehicles`` in a frame, the first ``n_vehicles`` in that order are kept.
In the R3 release every frame's object list is already sorted nearest first (all 62,755 frames),
so the two orders agree there; they differ for tracks from the tracking stage.
The release's object headings are not wrapped (they span about -8.8 .. 9.1 rad); with
``wrap_heading`` (default) the relative heading is wrapped to [-pi, pi), so a vehicle driving
alongside has a heading near 0 whatever its raw value.

Action (``a0``, ``a1``): the ego's longitudinal acceleration (m/s^2) and yaw rate (rad/s).

Splits (REFERENCE §8; abnormal frames are always ``"test"`` and have ``block`` -1). Each expert
scenario is split on its own (stratified by scenario), with ``numpy.random.default_rng([seed,
protocol, crc32(scenario name)])`` (protocol 0 paper, 1 blocked), so a scenario's split does not
depend on the other scenarios in the table: features built per partition equal the whole
release's.

- ``split_paper``: in each expert scenario of ``n`` frames, the ``round(test_fraction * n)`` first
  frames of a seeded permutation are ``"test"``.
- ``block``: each expert scenario is cut into ``max(1, round(n / (block_s / frame_period_s)),
  min(min_blocks, n // 5))`` contiguous blocks of (as nearly as possible) equal frame counts, so
  about ``block_s`` each (short simulated scenarios: at least ``min_blocks`` blocks of >= 5 frames);
  ``block`` is the block's index within its scenario (a block is identified by scenario and
  block). ``split_blocked``: the ``round(test_fraction * n_blocks)`` first blocks of a seeded
  permutation of the scenario's blocks are ``"test"``; every frame takes its block's split.

Samples (:func:`sample_arrays`): an ``n_frames`` window ending at frame ``t`` holds the frames
``t - n_frames + 1 .. t`` of one scenario, consecutive frame numbers, and in the ``blocked``
protocol one block and no guard frame (``blocked`` training leaves out the expert frames within
:data:`BLOCKED_GUARD_FRAMES` frames of a test frame of the same scenario). Inputs: the
``n_frames`` states in time order (oldest first), then the first ``n_frames - 1`` actions in time order: ``[s(t-4), s(t-3), s(t-2), s(t-1), s(t), a(t-4), a(t-3),
a(t-2), a(t-1)]``, 5 * 33 + 4 * 2 = 173 values for five frames; target: the action at ``t``. A
window's split is its **last frame's** split; in the ``paper`` protocol a window's earlier frames
may therefore carry the other split (the paper protocol is optimistic anyway); in the ``blocked``
protocol every frame of a window has the same split. One-frame samples are the state and action
of every frame.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import polars as pl

from r3_ops.core.categories import CATEGORY_NAMES, category_membership, is_expert
from r3_ops.config.learning import FeatureConfig

__all__ = ["FeatureConfig", "Samples", "build_features", "sample_arrays", "state_columns",
           "tracker_warmup", "feature_schema", "ACTION_COLUMNS", "INDEX_COLUMNS"]

VEHICLE_FIELDS: tuple[str, ...] = ("x", "y", "theta", "v", "ax", "omega")
"""Per-vehicle state values, in state order (``theta`` becomes the relative heading)."""

EGO_FIELDS: tuple[str, ...] = ("speed_mps", "lane_deviation_m", "decision")
"""``ego_states`` columns of the first three state values."""

ACTION_FIELDS: tuple[str, ...] = ("accel_lon_mps2", "yaw_rate_rps")
"""``ego_states`` columns of the action."""

ACTION_COLUMNS: tuple[str, ...] = ("a0", "a1")
"""Action columns of the features table."""

INDEX_COLUMNS: tuple[str, ...] = ("scenario", "frame", "partition_key", "is_expert",
                                  *CATEGORY_NAMES)
"""Columns of ``Samples.index`` (and the leading columns of the features table)."""

BLOCKED_GUARD_FRAMES = 5
"""Blocked protocol: expert training frames within this many frames of a test frame of the same
scenario are left out of training (issue 14: a guard gap of at least five frames between train and
test blocks; five frames = 0.5 s = one five-frame window, so no training window touches the
frames next to a test block)."""

SPLITS: tuple[str, ...] = ("train", "test")
PROTOCOLS: tuple[str, ...] = ("blocked", "paper")


@dataclass(frozen=True)
class Samples:
    """Model inputs for one protocol and split.

    ``inputs``: (n, 33) for one frame or (n, 5 * 33 + 4 * 2 = 173) for five frames, float32;
    ``targets``: (n, 2) float32, the action of the window's last frame; ``index``: one row per
    sample with :data:`INDEX_COLUMNS`, ``frame`` being the window's last frame.
    """

    inputs: np.ndarray
    targets: np.ndarray
    index: pl.DataFrame


def tracker_warmup(min_hits_to_report: int) -> int:
    """Frames at the start of a log before a tracker that reports a track after
    ``min_hits_to_report`` matches (birth included) can report anything: the
    :attr:`FeatureConfig.warmup_frames` of features built from its tracks."""
    if min_hits_to_report < 1:
        raise ValueError(f"min_hits_to_report {min_hits_to_report}; expected >= 1")
    return min_hits_to_report - 1


def state_columns(n_vehicles: int = 5) -> tuple[str, ...]:
    """State column names ``s00 ..`` for ``n_vehicles`` other vehicles (33 for five)."""
    return tuple(f"s{i:02d}" for i in range(len(EGO_FIELDS) + len(VEHICLE_FIELDS) * n_vehicles))


def feature_schema(config: FeatureConfig = FeatureConfig()) -> dict[str, pl.DataType]:
    """The features table's columns and types (declared once, here)."""
    return {
        "scenario": pl.String(), "frame": pl.Int32(), "partition_key": pl.String(),
        "is_expert": pl.Boolean(),
        **{name: pl.Boolean() for name in CATEGORY_NAMES},
        **{name: pl.Float32() for name in state_columns(config.n_vehicles)},
        **{name: pl.Float32() for name in ACTION_COLUMNS},
        "block": pl.Int32(), "split_paper": pl.String(), "split_blocked": pl.String(),
    }


def build_features(ego_states: pl.DataFrame, tracks: pl.DataFrame,
                   partition_key_by_scenario: Mapping[str, str],
                   config: FeatureConfig = FeatureConfig()) -> pl.DataFrame:
    """The features table: one row per ``ego_states`` frame, ordered by scenario and frame.

    ``tracks`` rows are matched to frames by (scenario, frame); their row order within a frame is
    the list order. ``partition_key_by_scenario`` gives every scenario's partition key (the source
    of ``is_expert`` and the eight multi-label category columns).
    """
    _require(ego_states, ("scenario", "frame", *EGO_FIELDS, *ACTION_FIELDS), "ego_states")
    _require(tracks, ("scenario", "frame", *VEHICLE_FIELDS), "tracks")
    ego = ego_states.select("scenario", "frame", *EGO_FIELDS, *ACTION_FIELDS).sort(
        "scenario", "frame", maintain_order=True)
    if config.warmup_frames:
        warming = pl.int_range(pl.len()).over("scenario") < config.warmup_frames
        tracks = tracks.join(ego.filter(warming).select("scenario", "frame"),
                             on=["scenario", "frame"], how="anti")
        ego = ego.filter(~warming)
    n = len(ego)
    scenario_names = ego["scenario"].unique(maintain_order=True).to_list()
    missing = [s for s in scenario_names if s not in partition_key_by_scenario]
    if missing:
        raise ValueError(f"build_features: scenarios {missing[:5]} have no partition key")
    scenario_code = {name: i for i, name in enumerate(scenario_names)}
    ego_scenario = ego["scenario"].replace_strict(scenario_code, return_dtype=pl.Int64).to_numpy()
    ego_frame = ego["frame"].cast(pl.Int64).to_numpy()
    duplicate = np.flatnonzero((np.diff(ego_scenario) == 0) & (np.diff(ego_frame) == 0))
    if duplicate.size:
        row = ego.row(int(duplicate[0]))
        raise ValueError(f"ego_states: scenario {row[0]!r} frame {row[1]} appears twice")

    ego_values = ego.select(*EGO_FIELDS, *ACTION_FIELDS).cast(pl.Float64).to_numpy()
    _check_finite(ego_values, ego, "ego_states", (*EGO_FIELDS, *ACTION_FIELDS))
    speed, acceleration = ego_values[:, 0], ego_values[:, 3]

    vehicles = np.zeros((n, config.n_vehicles, len(VEHICLE_FIELDS)), dtype=np.float64)
    if config.dummies == "paper":
        vehicles[:, :, 3] = speed[:, None]
        vehicles[:, :, 4] = acceleration[:, None]
    if len(tracks):
        rows, values = _assign_vehicles(tracks, scenario_code, ego_scenario, ego_frame, config)
        if config.wrap_heading:
            values[:, 2] = (values[:, 2] + np.pi) % (2 * np.pi) - np.pi
        vehicles[rows[:, 0], rows[:, 1]] = values

    state = np.concatenate([ego_values[:, :3], vehicles.reshape(n, -1)], axis=1).astype(np.float32)
    action = ego_values[:, 3:].astype(np.float32)

    keys = [partition_key_by_scenario[name] for name in scenario_names]
    expert_of_scenario = np.array([is_expert(k) for k in keys], dtype=bool)
    expert = expert_of_scenario[ego_scenario]
    block, split_paper, split_blocked = _splits(scenario_names, ego_scenario, expert, config)

    membership = [category_membership(k) for k in keys]
    schema = feature_schema(config)
    columns: dict[str, object] = {
        "scenario": ego["scenario"],
        "frame": ego["frame"],
        "partition_key": np.array(keys, dtype=object)[ego_scenario],
        "is_expert": expert,
        **{name: np.array([m[name] for m in membership], dtype=bool)[ego_scenario]
           for name in CATEGORY_NAMES},
        **{name: state[:, i] for i, name in enumerate(state_columns(config.n_vehicles))},
        **{name: action[:, i] for i, name in enumerate(ACTION_COLUMNS)},
        "block": block,
        "split_paper": np.where(split_paper, "test", "train").astype(object),
        "split_blocked": np.where(split_blocked, "test", "train").astype(object),
    }
    return pl.DataFrame([pl.Series(name, columns[name], dtype=dtype)
                         for name, dtype in schema.items()])


def sample_arrays(features: pl.DataFrame, n_frames: int, protocol: Literal["paper", "blocked"],
                  split: Literal["train", "test"], expert_only: bool = False) -> Samples:
    """The ``n_frames``-frame samples of one protocol and split (see the module doc for the window
    layout and how a window's split is chosen). ``split="test"`` holds the expert test frames and
    every abnormal frame (only the expert ones with ``expert_only``); ``"train"`` is expert only.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"sample_arrays: protocol {protocol!r}; expected one of {PROTOCOLS}")
    if split not in SPLITS:
        raise ValueError(f"sample_arrays: split {split!r}; expected one of {SPLITS}")
    if n_frames < 1:
        raise ValueError(f"sample_arrays: n_frames {n_frames}; expected >= 1")
    states = tuple(c for c in features.columns if len(c) == 3 and c[0] == "s" and c[1:].isdigit())
    _require(features, (*INDEX_COLUMNS, *ACTION_COLUMNS, "block", f"split_{protocol}"), "features")
    if not states:
        raise ValueError("features: no state columns s00 ..")
    table = features.sort("scenario", "frame", maintain_order=True)
    scenario = table["scenario"].to_numpy()
    frame = table["frame"].cast(pl.Int64).to_numpy()
    new_run = np.ones(len(table), dtype=bool)
    new_run[1:] = (scenario[1:] != scenario[:-1]) | (frame[1:] != frame[:-1] + 1)
    guard = np.zeros(len(table), dtype=bool)
    if protocol == "blocked":
        block = table["block"].to_numpy()
        new_run[1:] |= block[1:] != block[:-1]
        guard = _guard_frames(table, BLOCKED_GUARD_FRAMES)
        new_run[1:] |= guard[1:] != guard[:-1]
    run = np.cumsum(new_run)
    ends = np.arange(n_frames - 1, len(table))
    ends = ends[run[ends] == run[ends - (n_frames - 1)]]
    selected = (table[f"split_{protocol}"].to_numpy()[ends] == split) & ~guard[ends]
    if expert_only or split == "train":
        selected &= table["is_expert"].to_numpy()[ends]
    ends = ends[selected]

    state = table.select(states).to_numpy().astype(np.float32, copy=False)
    action = table.select(ACTION_COLUMNS).to_numpy().astype(np.float32, copy=False)
    window = ends[:, None] + np.arange(1 - n_frames, 1)
    inputs = np.concatenate(
        [state[window].reshape(len(ends), n_frames * state.shape[1]),
         action[window[:, :-1]].reshape(len(ends), (n_frames - 1) * action.shape[1])], axis=1)
    return Samples(inputs=np.ascontiguousarray(inputs, dtype=np.float32),
                   targets=np.ascontiguousarray(action[ends]),
                   index=table[ends].select(INDEX_COLUMNS))


def _guard_frames(table: pl.DataFrame, gap: int) -> np.ndarray:
    """Expert ``blocked``-protocol training frames at most ``gap`` frames from an expert test
    frame of the same scenario (``table`` sorted by scenario and frame)."""
    test_frame = pl.when(pl.col("is_expert") & (pl.col("split_blocked") == "test")) \
        .then(pl.col("frame").cast(pl.Int64))
    distance = table.select(
        before=(pl.col("frame").cast(pl.Int64)
                - test_frame.forward_fill().over("scenario", order_by="frame")),
        after=(test_frame.backward_fill().over("scenario", order_by="frame")
               - pl.col("frame").cast(pl.Int64)),
        train=pl.col("is_expert") & (pl.col("split_blocked") == "train"))
    near = ((distance["before"].fill_null(gap + 1) <= gap)
            | (distance["after"].fill_null(gap + 1) <= gap))
    return (near & distance["train"]).to_numpy()


def _require(table: pl.DataFrame, columns: tuple[str, ...], name: str) -> None:
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{name}: missing columns {missing}")


def _check_finite(values: np.ndarray, rows: pl.DataFrame, name: str,
                  fields: tuple[str, ...]) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row, column = (int(i[0]) for i in np.nonzero(bad))
        scenario, frame = rows["scenario"][row], rows["frame"][row]
        raise ValueError(f"{name}: scenario {scenario!r} frame {frame}: {fields[column]!r} is "
                         f"{float(values[row, column])} (features need finite values)")


def _assign_vehicles(tracks: pl.DataFrame, scenario_code: Mapping[str, int],
                     ego_scenario: np.ndarray, ego_frame: np.ndarray, config: FeatureConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, values)``: for every kept object its (frame row, vehicle slot) and its six
    values."""
    unknown = tracks.filter(~pl.col("scenario").is_in(list(scenario_code)))
    if len(unknown):
        raise ValueError(f"tracks: scenario {unknown['scenario'][0]!r} frame "
                         f"{unknown['frame'][0]} has no ego_states")
    values = tracks.select(VEHICLE_FIELDS).cast(pl.Float64).to_numpy()
    _check_finite(values, tracks, "tracks", VEHICLE_FIELDS)
    code = tracks["scenario"].replace_strict(scenario_code, return_dtype=pl.Int64).to_numpy()
    frame = tracks["frame"].cast(pl.Int64).to_numpy()
    stride = int(max(ego_frame.max(), frame.max())) + 1
    ego_key = ego_scenario * stride + ego_frame
    key = code * stride + frame
    row = np.searchsorted(ego_key, key)
    found = (row < len(ego_key)) & (ego_key[np.minimum(row, len(ego_key) - 1)] == key)
    if not found.all():
        first = int(np.flatnonzero(~found)[0])
        raise ValueError(f"tracks: scenario {tracks['scenario'][first]!r} frame "
                         f"{tracks['frame'][first]} has no ego_states")
    list_position = np.arange(len(row))
    if config.dummies == "paper":
        distance = np.hypot(values[:, 0], values[:, 1])
        order = np.lexsort((list_position, distance, row))
    else:
        order = np.lexsort((list_position, row))
    sorted_row = row[order]
    slot = np.arange(len(order)) - np.searchsorted(sorted_row, sorted_row, side="left")
    keep = slot < config.n_vehicles
    return (np.stack([sorted_row[keep], slot[keep]], axis=1), values[order[keep]])


def _splits(names: list[str], scenario: np.ndarray, expert: np.ndarray, config: FeatureConfig
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(block, paper_test, blocked_test)`` per frame row (rows ordered by scenario, frame).

    Every expert scenario is handled on its own, with generators seeded by ``(seed, protocol,
    crc32(scenario name))``, so a scenario's blocks and splits do not depend on which other
    scenarios are in the table (a partition's features equal its rows of the whole release's).
    """
    block = np.full(len(scenario), -1, dtype=np.int32)
    paper_test = ~expert
    blocked_test = ~expert
    block_frames = config.block_s / config.frame_period_s
    starts = np.flatnonzero(np.r_[True, scenario[1:] != scenario[:-1]])
    stops = np.r_[starts[1:], len(scenario)]
    for start, stop in zip(starts, stops):
        if not expert[start]:
            continue
        n = int(stop - start)
        name_seed = zlib.crc32(names[scenario[start]].encode("utf-8"))
        permutation = np.random.default_rng([config.seed, 0, name_seed]).permutation(n)
        paper_test[start + permutation[:round(config.test_fraction * n)]] = True
        n_blocks = max(1, round(n / block_frames), min(config.min_blocks, n // 5))
        block[start:stop] = (np.arange(n) * n_blocks) // n
        permutation = np.random.default_rng([config.seed, 1, name_seed]).permutation(n_blocks)
        test_blocks = np.zeros(n_blocks, dtype=bool)
        test_blocks[permutation[:round(config.test_fraction * n_blocks)]] = True
        blocked_test[start:stop] = test_blocks[block[start:stop]]
    return block, paper_test, blocked_test
