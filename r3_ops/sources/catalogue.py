"""A folder of raw logs: every MCAP file below it with its scenario, category key and size.

Each log's key comes from its ``r3.scenario`` metadata record (or, failing that, the
``<scenario>.summary.json`` beside it).

A scan never fails on one bad file (issue 17): :func:`scan_logs` returns the good logs, the
*quarantined* files with the reason (empty, truncated, unreadable metadata, a scenario name or
flags outside the vocabulary, two logs claiming one scenario) and the files still being written
(:data:`SETTLE_S`), which are simply looked at again on the next scan.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from r3_ops.core.categories import check_scenario_name, partition_key
from r3_ops.logformat.contract import METADATA_NAME

MAGIC = b"\x89MCAP0\r\n"
"""The MCAP leading and closing magic (MCAP specification, "Magic")."""

SETTLE_S = 60.0
"""s; an unfinished log (empty, or no closing magic yet) modified less than this long ago is
*being written* and waits for the next scan instead of being quarantined. A recorder appends a
chunk at least every few seconds (three LiDARs at 10 Hz fill the writer's 1 MiB chunks in well
under a second), so a minute without a write means it stopped; 60 s is also the ``new_raw_logs``
sensor's tick, so a dead recorder's file is quarantined one tick later."""
@dataclass(frozen=True)
class LogFile:
    """One scenario's raw log."""

    path: Path
    scenario: str
    partition_key: str
    n_frames: int
    bytes: int
    mtime_ns: int


@dataclass(frozen=True)
class LogProblem:
    """A file of the folder that is not used, and why."""

    path: Path
    reason: str


@dataclass(frozen=True)
class LogScan:
    """One scan of a raw folder: the good logs (sorted by scenario), the quarantined files and
    the files still being written (sorted by path)."""

    logs: list[LogFile]
    quarantined: list[LogProblem] = field(default_factory=list)
    pending: list[Path] = field(default_factory=list)

    def quarantine_markdown(self) -> str:
        """The quarantined files as a Markdown table (``(none)`` when there are none)."""
        if not self.quarantined:
            return "(none)"
        rows = [f"| `{p.path}` | {p.reason.replace('|', '/')} |" for p in self.quarantined]
        return "\n".join(["| file | reason |", "| --- | --- |", *rows])


def read_log_summary(path: Path) -> dict[str, str]:
    """The ``r3.scenario`` metadata of a log (or its ``.summary.json`` sidecar)."""
    sidecar = path.with_name(path.stem + ".summary.json")
    try:
        with open(path, "rb") as stream:
            for record in make_reader(stream).iter_metadata():
                if record.name == METADATA_NAME:
                    return dict(record.metadata)
    except Exception as error:  # noqa: BLE001 - any reader failure is a bad log
        if sidecar.exists():
            return _sidecar(sidecar)
        raise ValueError(f"{path}: cannot read the {METADATA_NAME!r} metadata: {error}") \
            from error
    if sidecar.exists():
        return _sidecar(sidecar)
    raise ValueError(f"{path}: no {METADATA_NAME!r} metadata record and no summary.json")


def _sidecar(path: Path) -> dict:
    try:
        summary = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: malformed JSON ({error})") from error
    if not isinstance(summary, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    return summary


def _unfinished(path: Path, size: int) -> str | None:
    """Why ``path`` is not a finished MCAP file (empty, bad magic, no closing magic), or None."""
    if size == 0:
        return "empty file (0 bytes)"
    with open(path, "rb") as stream:
        head = stream.read(len(MAGIC))
        stream.seek(max(0, size - len(MAGIC)))
        tail = stream.read(len(MAGIC))
    if head != MAGIC:
        return f"not an MCAP file (bad leading magic {head!r})"
    if size < 2 * len(MAGIC) or tail != MAGIC:
        return f"truncated MCAP file ({size} bytes, no closing magic)"
    return None


def read_log_file(path: Path) -> LogFile:
    """One finished log's catalogue entry; ``ValueError`` naming the file and the reason."""
    stat = path.stat()
    problem = _unfinished(path, stat.st_size)
    if problem:
        raise ValueError(f"{path}: {problem}")
    summary = read_log_summary(path)
    try:
        scenario = check_scenario_name(summary.get("data_name", path.stem))
        key = partition_key(summary)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
    return LogFile(path=path, scenario=scenario, partition_key=key,
                   n_frames=int(summary.get("n_frames", 0)), bytes=stat.st_size,
                   mtime_ns=stat.st_mtime_ns)


def scan_logs(folder: str | Path, now: float | None = None,
              settle_s: float = SETTLE_S) -> LogScan:
    """Every ``*.mcap`` below ``folder``: good, quarantined or still being written.

    ``now`` (seconds since the epoch, default the clock) decides what counts as recent."""
    now = time.time() if now is None else now
    logs: list[LogFile] = []
    quarantined: list[LogProblem] = []
    pending: list[Path] = []
    for path in sorted(Path(folder).rglob("*.mcap")) if Path(folder).is_dir() else []:
        try:
            stat = path.stat()
            if _unfinished(path, stat.st_size) and now - stat.st_mtime_ns / 1e9 < settle_s:
                pending.append(path)
                continue
            logs.append(read_log_file(path))
        except (ValueError, OSError) as error:
            reason = str(error)
            prefix = f"{path}: "
            quarantined.append(LogProblem(path, reason[len(prefix):]
                                          if reason.startswith(prefix) else reason))
    by_name: dict[str, list[LogFile]] = {}
    for log in logs:
        by_name.setdefault(log.scenario, []).append(log)
    for name, claims in by_name.items():
        if len(claims) > 1:
            files = ", ".join(str(log.path) for log in claims)
            quarantined += [LogProblem(log.path, f"scenario {name!r} is claimed by {len(claims)} "
                                                 f"logs: {files}") for log in claims]
    good = sorted((claims[0] for claims in by_name.values() if len(claims) == 1),
                  key=lambda log: log.scenario)
    return LogScan(good, sorted(quarantined, key=lambda p: str(p.path)), pending)


def discover_logs(folder: str | Path) -> list[LogFile]:
    """The good logs below ``folder`` (:func:`scan_logs`), sorted by scenario name."""
    return scan_logs(folder).logs


def logs_fingerprint(logs: list[LogFile]) -> str:
    """A data version for a set of logs: names, sizes and modification times."""
    blob = json.dumps([(log.scenario, log.bytes, log.mtime_ns) for log in logs]).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
