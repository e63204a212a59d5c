"""Code versions derived from the algorithm configs, so a parameter change invalidates exactly
the assets that run that algorithm (and, through data versions, everything downstream)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, float | int | str | bool) or value is None:
        return value
    return repr(value)


def parameters(*configs: Any) -> dict[str, Any]:
    """The configs as plain JSON-able dicts (for metadata)."""
    return {type(c).__name__: _plain(c) for c in configs}


def code_version(*configs: Any, extra: str = "") -> str:
    """``<versions>-<hash of all parameters>``, e.g. ``1-3f9a0c12de``."""
    versions = "+".join(str(getattr(c, "version", "0")) for c in configs)
    blob = json.dumps([parameters(*configs), extra], sort_keys=True).encode()
    return f"{versions}-{hashlib.sha256(blob).hexdigest()[:10]}"
