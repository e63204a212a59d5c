"""Raw logs on disk: a partition's folder and its atomic replacement.

Raw logs live in a local folder, ``<raw>/<location>/<road_type>/<hazards>/<scenario>.mcap``:
the simulator and recorders write files, and MCAP readers need random access.
"""

from __future__ import annotations

import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

from storage.layout import partition_parts


def partition_folder(raw_root: str | Path, key: str) -> Path:
    """``<raw>/<location>/<road_type>/<hazards>`` for a key."""
    parts = partition_parts(key)
    return Path(raw_root, parts["location"], parts["road_type"], parts["hazards"])


def replace_partition_logs(raw_root: str | Path, key: str,
                           write: Callable[[Path], object]) -> Path:
    """Write a partition's logs into a staging folder via ``write(staging_root)`` (which lays out
    ``<staging_root>/<location>/<road_type>/<hazards>/...``), then swap it into place."""
    raw_root = Path(raw_root)
    staging_root = raw_root.parent / ".staging" / f"raw-{uuid.uuid4().hex[:12]}"
    staging_root.mkdir(parents=True)
    try:
        write(staging_root)
        staged = partition_folder(staging_root, key)
        staged.mkdir(parents=True, exist_ok=True)
        target = partition_folder(raw_root, key)
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            trash = staging_root / "old"
            target.rename(trash)
            staged.rename(target)
        else:
            staged.rename(target)
    finally:
        shutil.rmtree(staging_root, ignore_errors=True)
    return target
