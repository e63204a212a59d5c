"""Category keys: the partition scheme of REFERENCE §9 and the eight evaluation categories.

A scenario belongs to exactly one *partition key* ``location/road_type/hazards``; evaluation uses
multi-label membership in the eight road x hazard *categories* of REFERENCE §2.

Rules (deterministic, documented in docs/ARCHITECTURE.md):

- expert scenarios: ``<location>/any/expert``. The location is the first flag set in the order
  ``fmtc, highway, urban`` (so the release's one scenario flagged FMTC and highway goes to
  ``fmtc``); a scenario with no location flag goes to ``unknown``.
- abnormal scenarios: ``fmtc/<road_type>/<hazards>``. The release's abnormal summaries carry no
  location; R3 recorded all abnormal driving on the FMTC test track. ``road_type`` is ``straight``
  or ``crossroad`` (the release's ``cross``); ``hazards`` is the set flags joined by ``+`` in
  the order of :data:`HAZARDS`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

VEHICLE_CLASSES: tuple[str, ...] = ("car", "suv", "van", "pickup", "bus", "articulated_bus", "truck",
                                    "semi_trailer")
"""Ground-truth classes of vehicles (what the detector must report), in the simulator's integer
class-code order."""

NON_VEHICLE_CLASSES: tuple[str, ...] = ("pedestrian", "cyclist", "bollard", "bike_rack", "barrier", "sign",
                                        "wall", "pole", "tree", "shrub")
"""Ground-truth classes of labelled objects that are not vehicles (the detector must not report
them; false positives on them are counted by class)."""

LOCATIONS: tuple[str, ...] = ("fmtc", "highway", "urban")
"""Location flags in priority order (release spelling ``FMTC`` maps to ``fmtc``)."""

HAZARDS: tuple[str, ...] = (
    "unstable_driving",
    "failing_lane_keeping",
    "dangerous_lane_changing",
    "dangerous_overtaking",
    "near_collision",
)
"""Hazard flags in canonical order (REFERENCE §2)."""

CATEGORIES: tuple[tuple[str, str], ...] = (
    ("straight", "unstable_driving"),
    ("straight", "failing_lane_keeping"),
    ("straight", "dangerous_lane_changing"),
    ("straight", "dangerous_overtaking"),
    ("straight", "near_collision"),
    ("crossroad", "unstable_driving"),
    ("crossroad", "failing_lane_keeping"),
    ("crossroad", "near_collision"),
)
"""The eight evaluation categories (road, hazard), REFERENCE §2."""

CATEGORY_NAMES: tuple[str, ...] = tuple(f"{road}_{hazard}" for road, hazard in CATEGORIES)
"""Column names of the category labels, e.g. ``straight_near_collision``."""

PARTITION_KEYS: tuple[str, ...] = (
    "fmtc/any/expert",
    "highway/any/expert",
    "urban/any/expert",
    "unknown/any/expert",
    "fmtc/straight/unstable_driving",
    "fmtc/straight/unstable_driving+failing_lane_keeping",
    "fmtc/straight/failing_lane_keeping",
    "fmtc/straight/near_collision",
    "fmtc/straight/dangerous_lane_changing+near_collision",
    "fmtc/straight/dangerous_lane_changing+dangerous_overtaking+near_collision",
    "fmtc/crossroad/unstable_driving",
    "fmtc/crossroad/failing_lane_keeping",
    "fmtc/crossroad/near_collision",
)
"""Every partition key: the category combinations present in the R3 release."""

EXPERT_KEYS: tuple[str, ...] = tuple(k for k in PARTITION_KEYS if k.endswith("/expert"))
ABNORMAL_KEYS: tuple[str, ...] = tuple(k for k in PARTITION_KEYS if not k.endswith("/expert"))

_ROAD_ALIASES = {"straight": "straight", "cross": "crossroad", "crossroad": "crossroad"}

SCENARIO_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
"""Characters a scenario name (``data_name``) may use: it becomes a file name (``<name>.mcap``)
and a folder (``scenario=<name>``), so no separator, no ``=``, no leading dot (hence no ``..``),
no NUL or other control character (issue 17)."""

SCENARIO_NAME_MAX = 128
"""Longest scenario name, characters (release names are ~21; far below the 255-byte file name
limit of ext4 even with ``.summary.json`` appended)."""

RESERVED_NAMES: frozenset[str] = frozenset(
    part for key in PARTITION_KEYS for segment in key.split("/") for part in segment.split("+"))
"""Partition folder names (``fmtc``, ``any``, ``expert``, ``near_collision``, ...): a scenario
named like one would be confused with a partition folder of the raw log tree."""


def check_scenario_name(name: Any) -> str:
    """``name`` if it is a valid scenario name (:data:`SCENARIO_NAME`, not reserved), else a
    ``ValueError`` naming it (callers prefix the file)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"scenario name {name!r} is not a non-empty string")
    if len(name) > SCENARIO_NAME_MAX or not SCENARIO_NAME.fullmatch(name):
        raise ValueError(f"scenario name {name!r} is not allowed: it must match "
                         f"{SCENARIO_NAME.pattern} (at most {SCENARIO_NAME_MAX} characters; no "
                         f"path separator, '..' or control character)")
    if name in RESERVED_NAMES:
        raise ValueError(f"scenario name {name!r} is not allowed: it is a partition folder name")
    return name


def _unknown_flags(name: Any, group: str, flags: Mapping[str, Any], known) -> None:
    """Flags set in ``group`` that the vocabulary does not know are an error naming them."""
    unknown = sorted(str(k) for k, v in flags.items() if _flag(v) and str(k).lower() not in known)
    if unknown:
        raise ValueError(f"scenario {name!r}: unknown {group} flags {unknown} (known: "
                         f"{sorted(known)})")


def _flag(value: Any) -> bool:
    """A summary flag as a bool (MCAP metadata flattens booleans to strings)."""
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)


def partition_key(summary: Mapping[str, Any]) -> str:
    """The partition key ``location/road_type/hazards`` of a release-style summary.

    ``summary`` is a ``summary.json`` dict (nested ``location`` / ``road`` / ``hazard`` dicts) or
    its flattened form from the MCAP ``r3.scenario`` metadata (keys like ``hazard.near_collision``).

    >>> partition_key({"data_type": "expert", "location": {"highway": True, "urban": False,
    ...                "FMTC": False}})
    'highway/any/expert'
    """
    data_type = str(summary.get("data_type", "")).lower()
    name = summary.get("data_name", "<unnamed>")
    if data_type == "expert":
        flags = _group(summary, "location")
        _unknown_flags(name, "location", flags, LOCATIONS)
        set_flags = {k.lower() for k, v in flags.items() if _flag(v)}
        location = next((loc for loc in LOCATIONS if loc in set_flags), "unknown")
        return f"{location}/any/expert"
    if data_type == "abnormal":
        _unknown_flags(name, "road", _group(summary, "road"), _ROAD_ALIASES)
        _unknown_flags(name, "hazard", _group(summary, "hazard"), HAZARDS)
        roads = [_ROAD_ALIASES[k.lower()] for k, v in _group(summary, "road").items()
                 if _flag(v) and k.lower() in _ROAD_ALIASES]
        if len(roads) != 1:
            raise ValueError(f"scenario {name!r}: expected exactly one road flag, got {roads}")
        hazard_flags = _group(summary, "hazard")
        hazards = [h for h in HAZARDS if _flag(hazard_flags.get(h, False))]
        if not hazards:
            raise ValueError(f"scenario {name!r}: abnormal scenario without a hazard flag")
        key = f"fmtc/{roads[0]}/{'+'.join(hazards)}"
        if key not in PARTITION_KEYS:
            raise ValueError(f"scenario {name!r}: category key {key!r} is not one of the "
                             f"pipeline's partitions {PARTITION_KEYS}")
        return key
    raise ValueError(f"scenario {name!r}: data_type {data_type!r}; expected 'expert' or 'abnormal'")


def _group(summary: Mapping[str, Any], group: str) -> dict[str, Any]:
    """A nested flag group, from either the nested or the flattened (``group.flag``) form."""
    nested = summary.get(group)
    if isinstance(nested, Mapping):
        return dict(nested)
    prefix = f"{group}."
    return {k[len(prefix):]: v for k, v in summary.items() if k.startswith(prefix)}


def key_parts(key: str) -> dict[str, str]:
    """``'fmtc/straight/near_collision'`` -> ``{'location': 'fmtc', 'road_type': 'straight',
    'hazards': 'near_collision'}`` (the hive partition columns)."""
    parts = key.split("/")
    if len(parts) != 3:
        raise ValueError(f"partition key {key!r}: expected 'location/road_type/hazards'")
    return dict(zip(("location", "road_type", "hazards"), parts))


def category_membership(key: str) -> dict[str, bool]:
    """Multi-label membership of a partition key in the eight categories (all False for expert)."""
    parts = key_parts(key)
    hazards = set(parts["hazards"].split("+"))
    return {f"{road}_{hazard}": parts["road_type"] == road and hazard in hazards
            for road, hazard in CATEGORIES}


def is_expert(key: str) -> bool:
    """True for an expert partition key."""
    return key_parts(key)["hazards"] == "expert"
