"""Scale presets: which scenarios the simulator writes, with how many frames (REFERENCE §2, §4).

``paper`` reproduces the R3 light release's per-partition scenario and frame counts exactly;
``small`` keeps the proportions at about 1/20 of the frames (at least one scenario per partition);
``tiny`` has one short scenario per partition (tests). Scenario lengths within a partition vary
(+-25 %) with a fixed pattern per preset, independent of the simulation seed, and sum exactly to
the partition's frame count. Scenarios are numbered over the whole preset in partition order
(``expert_scenario_001 ...``, ``abnormal_scenario_001 ...``).

Nuisance parity (issue 13): in ``small`` and ``tiny`` the FMTC expert drive is recorded as clips
whose lengths are drawn from the preset's own FMTC abnormal scenario lengths (:func:`_parity_split`),
so scenario length does not tell the classes apart (``paper`` keeps the release's five long FMTC
expert drives: the release's own length difference is measured, not hidden, by
``r3_ops.learning.nuisance``).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from r3_ops.core.categories import HAZARDS, PARTITION_KEYS, key_parts

PAPER_COUNTS: Mapping[str, tuple[int, int]] = MappingProxyType({
    "fmtc/any/expert": (5, 19_200),
    "highway/any/expert": (3, 9_000),
    "urban/any/expert": (4, 12_000),
    "unknown/any/expert": (1, 2_200),
    "fmtc/straight/unstable_driving": (8, 1_030),
    "fmtc/straight/unstable_driving+failing_lane_keeping": (37, 5_330),
    "fmtc/straight/failing_lane_keeping": (12, 1_320),
    "fmtc/straight/near_collision": (46, 3_835),
    "fmtc/straight/dangerous_lane_changing+near_collision": (20, 860),
    "fmtc/straight/dangerous_lane_changing+dangerous_overtaking+near_collision": (30, 925),
    "fmtc/crossroad/unstable_driving": (28, 1_380),
    "fmtc/crossroad/failing_lane_keeping": (8, 530),
    "fmtc/crossroad/near_collision": (180, 5_145),
})
"""Partition key -> (scenarios, frames) of the R3 light release."""

FMTC_HIGHWAY_FRAMES = 3_000
"""The release's one expert scenario flagged both FMTC and highway (in ``fmtc/any/expert``)."""

BEHAVIOURS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "fmtc/any/expert": ("expert_fmtc",),
    "highway/any/expert": ("expert_highway",),
    "urban/any/expert": ("expert_urban",),
    "unknown/any/expert": ("expert_urban",),
    "fmtc/straight/unstable_driving": ("rapid_acceleration", "rapid_deceleration"),
    "fmtc/straight/unstable_driving+failing_lane_keeping": ("weaving",),
    "fmtc/straight/failing_lane_keeping": ("two_lanes",),
    "fmtc/straight/near_collision": ("stopped_vehicle", "oncoming_vehicle", "u_turning_vehicle"),
    "fmtc/straight/dangerous_lane_changing+near_collision": ("lane_change_cut_in",),
    "fmtc/straight/dangerous_lane_changing+dangerous_overtaking+near_collision": ("overtaking",),
    "fmtc/crossroad/unstable_driving": ("unstable_turning",),
    "fmtc/crossroad/failing_lane_keeping": ("turn_lane_departure",),
    "fmtc/crossroad/near_collision": ("red_light", "right_of_way"),
})
"""Partition key -> behaviours, assigned in turn to the partition's scenarios. The expert scenario
without a location flag (``unknown``) drives the urban roads."""

PRESETS: tuple[str, ...] = ("tiny", "small", "paper")
TINY_FRAMES = {"expert": 40, "abnormal": 30}
"""Frames per scenario in ``tiny``."""
MIN_FRAMES = 20
"""Shortest scenario of any preset (2 s)."""


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario to simulate."""

    name: str
    """``data_name``, e.g. ``abnormal_scenario_007``."""
    partition_key: str
    behaviour: str
    n_frames: int
    location: Mapping[str, bool] = field(default_factory=dict)
    """Expert only: release-style ``{highway, urban, FMTC}`` flags."""
    road: Mapping[str, bool] = field(default_factory=dict)
    """Abnormal only: ``{straight, cross}``."""
    hazard: Mapping[str, bool] = field(default_factory=dict)
    """Abnormal only: the five hazard flags."""

    @property
    def data_type(self) -> str:
        return "expert" if self.partition_key.endswith("/expert") else "abnormal"

    @property
    def road_kind(self) -> str:
        """Road network the scenario drives on: ``fmtc``, ``urban`` or ``highway``."""
        return self.behaviour.split("_", 1)[1] if self.behaviour.startswith("expert_") else "fmtc"

    def summary(self) -> dict[str, Any]:
        """Release-style summary (without the simulator's extra keys)."""
        out: dict[str, Any] = {"data_name": self.name, "data_type": self.data_type, "date": "2021-07-29",
                               "author": "r3-pipeline simulator", "email": "r3-sim@example.invalid",
                               "copyright": "r3-pipeline (simulated)"}
        if self.data_type == "expert":
            out["location"] = dict(self.location)
        else:
            out["road"] = dict(self.road)
            out["hazard"] = dict(self.hazard)
        out["n_frames"] = self.n_frames
        return out


def _split(total: int, n: int, tag: str) -> list[int]:
    """``n`` lengths summing to ``total``, each >= MIN_FRAMES, varying +-25 % (fixed per ``tag``)."""
    if n * MIN_FRAMES > total:
        raise ValueError(f"preset partition {tag!r}: {total} frames cannot hold {n} scenarios of >= {MIN_FRAMES}")
    rng = np.random.default_rng(zlib.crc32(tag.encode()))
    weights = rng.uniform(0.75, 1.25, n)
    spare = total - n * MIN_FRAMES
    raw = weights / weights.sum() * spare
    base = np.floor(raw).astype(int)
    rest = spare - int(base.sum())
    order = np.argsort(-(raw - base), kind="stable")
    base[order[:rest]] += 1
    return [int(b) + MIN_FRAMES for b in base]


PARITY_KEY = "fmtc/any/expert"
"""The expert partition driven where the abnormal scenarios are (FMTC)."""


def _parity_split(total: int, abnormal_lengths: list[int], tag: str) -> list[int]:
    """Clip lengths summing to ``total``, each drawn (seeded by ``tag``) from ``abnormal_lengths``;
    the remainder joins the last clip when shorter than MIN_FRAMES."""
    rng = np.random.default_rng(zlib.crc32(tag.encode()))
    out: list[int] = []
    while total - sum(out) >= 2 * MIN_FRAMES:
        out.append(min(int(rng.choice(abnormal_lengths)), total - sum(out) - MIN_FRAMES))
    out.append(total - sum(out))
    return out


def _counts(preset: str) -> dict[str, list[int]]:
    out = _raw_counts(preset)
    if preset != "paper":
        abnormal = [n for key, lengths in out.items() if key.startswith("fmtc/") and key != PARITY_KEY
                    for n in lengths]
        if preset == "tiny":
            out[PARITY_KEY] = [TINY_FRAMES["abnormal"]]
        else:
            out[PARITY_KEY] = _parity_split(sum(out[PARITY_KEY]), abnormal, f"{preset}/{PARITY_KEY}/parity")
    return out


def _raw_counts(preset: str) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for key in PARTITION_KEYS:
        n, frames = PAPER_COUNTS[key]
        if preset == "paper":
            if key == "fmtc/any/expert":
                out[key] = [FMTC_HIGHWAY_FRAMES] + _split(frames - FMTC_HIGHWAY_FRAMES, n - 1, f"{preset}/{key}")
            else:
                out[key] = _split(frames, n, f"{preset}/{key}")
        elif preset == "small":
            n_small = max(1, round(n / 20))
            f_small = max(round(frames / 20), n_small * MIN_FRAMES)
            out[key] = _split(f_small, n_small, f"{preset}/{key}")
        elif preset == "tiny":
            out[key] = [TINY_FRAMES["expert" if key.endswith("/expert") else "abnormal"]]
        else:
            raise ValueError(f"preset {preset!r}: expected one of {PRESETS}")
    return out


def preset_scenarios(preset: str) -> list[ScenarioSpec]:
    """Every scenario of ``preset`` in partition order, numbered over the whole preset."""
    counts = _counts(preset)
    specs: list[ScenarioSpec] = []
    number = {"expert": 0, "abnormal": 0}
    for key in PARTITION_KEYS:
        parts = key_parts(key)
        behaviours = BEHAVIOURS[key]
        for i, n_frames in enumerate(counts[key]):
            kind = "expert" if parts["hazards"] == "expert" else "abnormal"
            number[kind] += 1
            name = f"{kind}_scenario_{number[kind]:03d}"
            behaviour = behaviours[i % len(behaviours)]
            if kind == "expert":
                loc = parts["location"]
                location = {"highway": loc == "highway", "urban": loc == "urban", "FMTC": loc == "fmtc"}
                if preset == "paper" and key == "fmtc/any/expert" and i == 0:
                    location["highway"] = True  # the release's scenario flagged FMTC and highway
                specs.append(ScenarioSpec(name, key, behaviour, n_frames, location=location))
            else:
                flags = set(parts["hazards"].split("+"))
                specs.append(ScenarioSpec(
                    name, key, behaviour, n_frames,
                    road={"straight": parts["road_type"] == "straight", "cross": parts["road_type"] == "crossroad"},
                    hazard={h: h in flags for h in HAZARDS}))
    return specs
