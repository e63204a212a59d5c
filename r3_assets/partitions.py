"""The one partitions definition every asset uses: one key per category combination
``location/road_type/hazards`` (hazards multi-label, ``+``-joined; see
:mod:`r3_ops.core.categories`)."""

from __future__ import annotations

import dagster as dg

from r3_ops.core.categories import PARTITION_KEYS

categories = dg.StaticPartitionsDefinition(list(PARTITION_KEYS))
"""``location/road_type/hazards`` keys, e.g. ``fmtc/straight/near_collision`` (13 in all)."""
