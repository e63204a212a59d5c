"""Raw logs on disk: a partition's folder and its atomic replacement.

Raw logs live in a local folder, ``<raw>/<location>/<road_type>/<hazards>/<scenario>.mcap``:
the simulator and recorders write files, and MCAP readers need random access.

A partition's logs are written into ``<raw>/../.staging/raw-<time>-<id>/`` and then swapped with
the partition folder in one ``renameat2(RENAME_EXCHANGE)`` (Linux): a reader listing the folder
sees the old logs or the new ones, never none, and concurrent writers each swap their own folder
in (the last one wins). The old logs move to ``.staging/retired-<time>-<id>/`` and are deleted
after :data:`storage.parquet.GRACE_S` (a reader may still be reading them); staging folders of
killed writers are deleted once idle for :data:`storage.parquet.ORPHAN_S`. Where the exchange is
not available (another OS or file system) the folder is replaced by two renames, with a moment
in which it is missing.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from storage.layout import partition_parts
from storage.parquet import GRACE_S, ORPHAN_S

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
"""``AT_FDCWD`` and ``RENAME_EXCHANGE`` from Linux's ``<fcntl.h>`` and ``<linux/fs.h>``."""


def partition_folder(raw_root: str | Path, key: str) -> Path:
    """``<raw>/<location>/<road_type>/<hazards>`` for a key (each part checked)."""
    parts = partition_parts(key)
    return Path(raw_root, parts["location"], parts["road_type"], parts["hazards"])


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths atomically; False where the system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _swap_in(staged: Path, target: Path, retired: Path) -> None:
    """Put ``staged`` at ``target``; the previous ``target`` (if any) ends up at ``retired``."""
    for _ in range(3):  # a concurrent writer may create the target between the checks
        try:
            if not target.exists():
                staged.rename(target)
                return
            if _exchange(staged, target):
                staged.rename(retired)
                return
            target.rename(retired)  # no atomic exchange here: two renames
            staged.rename(target)
            return
        except OSError as error:
            if error.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOENT):
                raise
    raise OSError(f"could not replace {target}: concurrent writers kept changing it")


def replace_partition_logs(raw_root: str | Path, key: str,
                           write: Callable[[Path], object]) -> Path:
    """Write a partition's logs into a staging folder via ``write(staging_root)`` (which lays out
    ``<staging_root>/<location>/<road_type>/<hazards>/...``), then swap it into place."""
    raw_root = Path(raw_root)
    staging = raw_root.parent / ".staging"
    sweep_staging(staging)
    staging_root = staging / f"raw-{int(time.time())}-{uuid.uuid4().hex[:12]}"
    staging_root.mkdir(parents=True)
    target = partition_folder(raw_root, key)
    try:
        write(staging_root)
        staged = partition_folder(staging_root, key)
        staged.mkdir(parents=True, exist_ok=True)
        target.parent.mkdir(parents=True, exist_ok=True)
        _swap_in(staged, target,
                 staging / f"retired-{int(time.time())}-{uuid.uuid4().hex[:12]}")
    finally:
        shutil.rmtree(staging_root, ignore_errors=True)
    return target


def sweep_staging(staging: Path, now: float | None = None) -> list[Path]:
    """Delete retired raw folders past the grace period and staging folders idle for
    :data:`ORPHAN_S` (also those of earlier versions, ``<time>-<id>[-old]``); returns them."""
    now = time.time() if now is None else now
    removed = []
    for folder in sorted(staging.iterdir()) if staging.is_dir() else []:
        kind, _, rest = folder.name.partition("-")
        started = (rest if not kind.isdigit() else folder.name).split("-", 1)[0]
        if not started.isdigit():
            continue
        if kind == "retired":
            stale = now - int(started) > GRACE_S
        else:
            stale = now - _newest(folder, int(started)) > ORPHAN_S
        if stale:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _newest(folder: Path, started: float) -> float:
    """The latest modification time of anything in ``folder`` (at least ``started``)."""
    newest = started
    try:
        for path in folder.rglob("*"):
            try:
                newest = max(newest, path.stat().st_mtime)
            except FileNotFoundError:  # deleted while we walk
                pass
    except FileNotFoundError:  # a folder moved away while we walk: a live writer's
        return time.time()
    return newest
