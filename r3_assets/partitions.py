"""The one partitions definition every asset uses: a category key per SPEC section 9."""

from __future__ import annotations

import dagster as dg

from r3_ops.categories import EXPERT_KEYS, PARTITION_KEYS, partition_key

categories = dg.StaticPartitionsDefinition(list(PARTITION_KEYS))
"""``location/road_type/hazards`` keys, e.g. ``fmtc/straight/near_collision`` (13 in all)."""

expert_partitions: tuple[str, ...] = EXPERT_KEYS

__all__ = ["categories", "expert_partitions", "partition_key"]
