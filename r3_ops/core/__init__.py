"""Shared vocabulary of every stage.

- :mod:`~r3_ops.core.schemas`: the table schemas (``POINT_CLOUDS``, ``EGO_STATES``,
  ``GROUND_TRUTH``, ``OBJECT_LISTS``, ``TRACKS``, ``TABLE_SCHEMAS``), declared once.
- :mod:`~r3_ops.core.categories`: partition keys and evaluation categories:
  ``partition_key(summary)``, ``key_parts``, ``category_membership``, ``is_expert``.
- :mod:`~r3_ops.core.tables`: ``sum_by`` (additive sums, bit-identical across processes).
"""
