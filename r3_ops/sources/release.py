"""R3 light release importer: ``summary.json`` + per-frame JSON -> ``ego_states`` and ``tracks``.

The release (REFERENCE §2) is the ``dataset/`` folder of the public repository
``rllab-snu/R3-Driving-Dataset``: ``expert/scenario_001..013`` and ``abnormal/scenario_001..369``,
each with a ``summary.json`` and ``data/000001.json ...`` (one file per frame, 10 Hz, from 1).
:func:`open_release` takes that folder, its parent, or a tar archive of it (``.tar.gz``).

Reading an archive: the archive is **read once** when it is opened, with no temporary directory:
it is decompressed into memory (about 120 MB for the whole release, 13.5 MB compressed), its
members are indexed (in any order), and each scenario's JSON is parsed only when
:meth:`Release.read_scenario` asks for it.
:class:`Release` is a context manager for both inputs; closing it frees the archive bytes.

Validation happens in two places. :func:`open_release` parses and checks every summary (required
keys, partition key, ``data_type`` agreeing with the ``expert``/``abnormal`` folder, unique names)
and checks that the frame files are exactly ``000001.json .. n_frames``; a missing, extra or
misnamed frame file, a scenario with no frames, and a folder without ``summary.json`` are errors
naming the file. :meth:`Release.read_scenario` checks each frame's JSON (malformed JSON, missing
keys, wrong types, non-finite values) and names the frame file. Nothing is repaired silently.

Mapping to the tables (``r3_ops.core.schemas``):

- ``ego_states``: ``latitude_deg`` = ``x``, ``longitude_deg`` = ``y``, ``heading_rad`` = ``theta``,
  ``speed_mps`` = ``v``, ``accel_lon_mps2`` / ``accel_lat_mps2`` = ``ax`` / ``ay``,
  ``yaw_rate_rps`` = ``omega``, ``lane{i}_c{j}`` = ``lanes[i]["c{j}"]``, ``lane_deviation_m`` =
  ``deviation``, ``decision`` as given, ``time_s`` = ``(frame - 1) * frame_period_s``. The release
  has no sensor timing, so ``has_front_right`` and ``has_rear`` are True; ``has_lanes`` is False
  (and the lane columns NaN) when a frame has no ``lanes`` (absent, null or empty); ``complete``
  equals ``has_lanes``.
- ``tracks``: one row per object per frame, in the frame's list order (the public baseline's
  feature variant relies on that order), fields ``x, y, theta, v, ax, omega, l, w, age, id``.

Decision codes. The release README documents 0 keep lane, 1 change left, 2 change right, 3 stop,
but the release holds only the codes 1..4. Observed frame counts (expert / abnormal):
code 1: 34,652 / 19,250; code 2: 1,479 / 610; code 3: 825 / 107; code 4: 5,444 / 388.
Code 4 frames have a mean speed of 0.11 m/s (92 % below 0.5 m/s; every other code averages
above 10 m/s), so code 4 is *stop*, and the observed codes are the README's shifted by one:
1 keep lane, 2 change left, 3 change right, 4 stop. Codes 2 and 3 are opposite lane changes (lane
deviation jumps of more than 1.5 m during code 2 frames are mostly downward, during code 3 frames
mostly upward). The pipeline keeps the code as an opaque categorical value and never remaps it.

Partition keys come from :func:`r3_ops.core.categories.partition_key` (the expert scenario with two
location flags goes to ``fmtc``, the one without any to ``unknown``; see that module).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import re
import tarfile
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from r3_ops.core.categories import check_scenario_name, partition_key
from r3_ops.core.schemas import EGO_STATES, LANE_COLUMNS, OBJECT_FIELDS, TRACKS
from r3_ops.config.sources import ReleaseConfig

__all__ = ["ReleaseConfig", "ReleaseScenario", "Release", "open_release", "release_fingerprint"]

GROUPS: tuple[str, ...] = ("expert", "abnormal")
"""The release's top-level folders, one per ``data_type``."""

EGO_KEYS: tuple[str, ...] = ("x", "y", "theta", "v", "ax", "ay", "omega", "deviation")
"""Numeric ego keys of a frame file, in the order of the ``ego_states`` columns they fill."""

FRAME_KEYS: tuple[str, ...] = (*EGO_KEYS, "decision", "objects")
"""Keys every frame file must have (``lanes`` may be absent)."""

OBJECT_KEYS: tuple[str, ...] = (*OBJECT_FIELDS, "age", "id")
"""Keys every object of a frame must have."""

_SUMMARY_KEYS: tuple[str, ...] = ("data_name", "data_type", "n_frames")
_GROUP_KEYS: dict[str, tuple[str, ...]] = {"expert": ("location",), "abnormal": ("road", "hazard")}
_FRAME_NAME = re.compile(r"^(\d{6})\.json$")
_MEMBER = re.compile(r"(?:^|/)(expert|abnormal)/(scenario_[^/]+)/(summary\.json|data/([^/]+))$")


@dataclass(frozen=True)
class ReleaseScenario:
    """One scenario of the release, as its ``summary.json`` describes it."""

    name: str
    """``data_name`` of the summary, e.g. ``expert_scenario_001``."""
    data_type: str
    """``expert`` or ``abnormal``."""
    partition_key: str
    """``location/road_type/hazards`` (:func:`r3_ops.core.categories.partition_key`)."""
    n_frames: int
    """Number of frames (frame files ``000001.json .. n_frames``)."""
    folder: str
    """Folder inside the release, e.g. ``expert/scenario_001``."""
    summary: Mapping[str, Any] = field(hash=False, compare=False, repr=False)
    """The parsed ``summary.json``."""


class _DirectoryStore:
    """Frame and summary bytes from an unpacked release folder."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._base = str(root)

    def describe(self, folder: str, relative: str) -> str:
        return os.path.join(self._base, folder, relative)

    def folders(self) -> list[str]:
        found = []
        for group in GROUPS:
            base = self.root / group
            if base.is_dir():
                found += [f"{group}/{p.name}" for p in base.iterdir()
                          if p.is_dir() and p.name.startswith("scenario_")]
        return sorted(found)

    def summary(self, folder: str) -> bytes | None:
        path = self.root / folder / "summary.json"
        return path.read_bytes() if path.is_file() else None

    def frame_files(self, folder: str) -> list[str]:
        data = self.root / folder / "data"
        return sorted(os.listdir(data)) if data.is_dir() else []

    def frame(self, folder: str, file_name: str) -> bytes:
        with open(os.path.join(self._base, folder, "data", file_name), "rb") as handle:
            return handle.read()

    def close(self) -> None:
        pass


class _ArchiveStore:
    """Frame and summary bytes from a tar archive, read in one pass (see :func:`_tar_members`)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._summaries: dict[str, bytes | memoryview] = {}
        self._frames: dict[str, dict[str, bytes | memoryview]] = {}
        self._folders: set[str] = set()
        for name, content in _tar_members(path):
            match = _MEMBER.search(name)
            if match is None:
                continue
            group, scenario, _, file_name = match.groups()
            if file_name is not None and file_name.startswith("."):
                continue
            folder = f"{group}/{scenario}"
            self._folders.add(folder)
            target = self._summaries if file_name is None else self._frames.setdefault(folder, {})
            key = folder if file_name is None else file_name
            if key in target:
                raise ValueError(f"{path}: member {name!r} appears twice")
            target[key] = content
        if not self._folders:
            raise ValueError(f"{path}: no expert/ or abnormal/ scenario folders in the archive")

    def describe(self, folder: str, relative: str) -> str:
        return f"{self.path}:{folder}/{relative}"

    def folders(self) -> list[str]:
        return sorted(self._folders)

    def summary(self, folder: str) -> bytes | None:
        content = self._summaries.get(folder)
        return None if content is None else bytes(content)

    def frame_files(self, folder: str) -> list[str]:
        return sorted(self._frames.get(folder, {}))

    def frame(self, folder: str, file_name: str) -> bytes:
        return bytes(self._frames[folder][file_name])

    def close(self) -> None:
        self._frames.clear()
        self._summaries.clear()


def _tar_members(path: Path) -> list[tuple[str, bytes | memoryview]]:
    """``(name, content)`` of every regular file of a tar archive (gzip-compressed or plain).

    The archive is decompressed into memory once; plain ustar headers (what GNU tar and Python's
    tarfile write for short ASCII names, the case of the release) are parsed directly, which is
    about ten times faster than :mod:`tarfile` on the release's 63,000 small members, and the
    contents stay zero-copy views into the decompressed bytes. Any other header (pax, GNU long
    names, links, sparse files) hands the whole archive to :mod:`tarfile`; a ustar header with a
    bad checksum is an error (gzip's own CRC catches corruption of a ``.tar.gz`` first).
    """
    try:
        data = path.read_bytes()
        if data[:2] == b"\x1f\x8b":
            data = gzip.decompress(data)
        elif data[:3] == b"BZh" or data[:6] == b"\xfd7zXZ\x00":
            return _tarfile_members(path, data=None)
    except (EOFError, OSError, zlib.error) as error:
        raise ValueError(f"{path}: cannot read the archive ({error})") from error
    members = _ustar_members(path, data)
    return members if members is not None else _tarfile_members(path, data)


def _ustar_members(path: Path, data: bytes) -> list[tuple[str, memoryview]] | None:
    """Regular files of a plain ustar archive, or None when a header needs :mod:`tarfile`."""
    view = memoryview(data)
    members = []
    offset = 0
    while True:
        if offset + 512 > len(data):
            raise ValueError(f"{path}: cannot read the archive (truncated at byte {offset})")
        header = data[offset:offset + 512]
        if header.count(0) == 512:
            return members
        magic, kind = header[257:263], header[156:157]
        if magic not in (b"ustar\x00", b"ustar ") or kind not in (b"0", b"\x00", b"5"):
            return None
        try:
            checksum = int(header[148:156].strip(b"\x00 ") or b"0", 8)
            size = int(header[124:136].strip(b"\x00 ") or b"0", 8)
        except ValueError:
            return None
        if checksum != sum(header[:148]) + 256 + sum(header[156:]):
            raise ValueError(f"{path}: cannot read the archive (corrupt header at byte {offset})")
        name = header[:100].split(b"\x00", 1)[0]
        prefix = header[345:500].split(b"\x00", 1)[0] if magic == b"ustar\x00" else b""
        offset += 512
        if offset + size > len(data):
            raise ValueError(f"{path}: cannot read the archive (member "
                             f"{name.decode(errors='replace')!r} is truncated)")
        if kind != b"5":
            full = (prefix + b"/" + name) if prefix else name
            try:
                members.append((full.decode("utf-8"), view[offset:offset + size]))
            except UnicodeDecodeError:
                return None
        offset += (size + 511) // 512 * 512


def _tarfile_members(path: Path, data: bytes | None) -> list[tuple[str, bytes]]:
    """Regular files of any archive :mod:`tarfile` reads (``data``: the decompressed bytes)."""
    members = []
    try:
        source = tarfile.open(fileobj=io.BytesIO(data), mode="r:") if data is not None \
            else tarfile.open(path, mode="r:*")
        with source as archive:
            for member in archive:
                if member.isfile():
                    handle = archive.extractfile(member)
                    members.append((member.name, handle.read() if handle is not None else b""))
    except (tarfile.TarError, EOFError, OSError, zlib.error) as error:
        raise ValueError(f"{path}: cannot read the archive ({error})") from error
    return members


def open_release(path: str | os.PathLike[str], config: ReleaseConfig = ReleaseConfig()) -> Release:
    """Open the R3 light release at ``path``: the ``dataset/`` folder, its parent, or a tar archive
    (``.tar.gz``) of either. Summaries and frame-file sets are validated here (see the module doc);
    frame JSON is parsed by :meth:`Release.read_scenario`. Use it as a context manager."""
    path = Path(path)
    if path.is_dir():
        root = path / "dataset" if (path / "dataset").is_dir() else path
        if not any((root / group).is_dir() for group in GROUPS):
            raise ValueError(f"{path}: not an R3 release folder (no expert/ or abnormal/ "
                             f"folder in it or in its dataset/ folder)")
        store: _DirectoryStore | _ArchiveStore = _DirectoryStore(root)
    elif path.is_file():
        store = _ArchiveStore(path)
    else:
        raise ValueError(f"{path}: no such release folder or archive")
    try:
        return Release(store, config)
    except BaseException:
        store.close()
        raise


def release_fingerprint(path: str | os.PathLike[str]) -> str:
    """A data version of the release at ``path`` without reading it: for an archive its name,
    size and modification time; for a folder every file's relative name, size and modification
    time (a few thousand ``stat`` calls for the R3 light release). ``"absent"`` when missing."""
    path = Path(path)
    if path.is_file():
        stat = path.stat()
        entries = [(path.name, stat.st_size, stat.st_mtime_ns)]
    elif path.is_dir():
        entries = [(str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns)
                   for p in sorted(path.rglob("*")) if p.is_file()]
    else:
        return "absent"
    return hashlib.sha256(json.dumps(entries).encode()).hexdigest()[:16]


class Release:
    """An opened release: its scenarios and their tables. Create it with :func:`open_release`."""

    def __init__(self, store: _DirectoryStore | _ArchiveStore, config: ReleaseConfig) -> None:
        self._store = store
        self.config = config
        scenarios = [_read_summary(store, folder) for folder in store.folders()]
        if not scenarios:
            raise ValueError(f"{store.describe('', '')}: the release holds no scenario folders")
        by_name: dict[str, ReleaseScenario] = {}
        for scenario in scenarios:
            if scenario.name in by_name:
                raise ValueError(f"{store.describe(scenario.folder, 'summary.json')}: data_name "
                                 f"{scenario.name!r} is also used by "
                                 f"{by_name[scenario.name].folder}")
            by_name[scenario.name] = scenario
            _check_frame_files(store, scenario)
        self._scenarios = sorted(scenarios, key=lambda s: s.name)

    def __enter__(self) -> Release:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Free the archive bytes held in memory (nothing to do for a folder)."""
        self._store.close()

    def scenarios(self) -> list[ReleaseScenario]:
        """Every scenario of the release, sorted by name."""
        return list(self._scenarios)

    def read_scenario(self, scenario: ReleaseScenario) -> tuple[pa.Table, pa.Table]:
        """``(ego_states, tracks)`` of one scenario, in the schemas ``EGO_STATES`` and ``TRACKS``,
        rows ordered by frame (tracks: then by the frame's object list order)."""
        return _read_frames(self._store, scenario, self.config)

    def read_scenarios(self, scenarios: Iterable[ReleaseScenario] | None = None
                       ) -> tuple[pa.Table, pa.Table]:
        """``(ego_states, tracks)`` of several scenarios (default: all), concatenated in the
        given order."""
        chosen = self._scenarios if scenarios is None else list(scenarios)
        tables = [self.read_scenario(s) for s in chosen]
        if not tables:
            return EGO_STATES.empty_table(), TRACKS.empty_table()
        return (pa.concat_tables([t[0] for t in tables]),
                pa.concat_tables([t[1] for t in tables]))


def _load_json(raw: bytes, where: str) -> Any:
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{where}: malformed JSON ({error})") from error


def _read_summary(store: _DirectoryStore | _ArchiveStore, folder: str) -> ReleaseScenario:
    where = store.describe(folder, "summary.json")
    raw = store.summary(folder)
    if raw is None:
        raise ValueError(f"{where}: missing (every scenario folder needs a summary.json)")
    summary = _load_json(raw, where)
    if not isinstance(summary, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(summary).__name__}")
    missing = [k for k in _SUMMARY_KEYS if k not in summary]
    if missing:
        raise ValueError(f"{where}: summary is missing keys {missing}")
    data_type = summary["data_type"]
    group = folder.split("/")[0]
    if data_type != group:
        raise ValueError(f"{where}: data_type {data_type!r} but the scenario is in the "
                         f"{group}/ folder")
    missing = [k for k in _GROUP_KEYS[group] if not isinstance(summary.get(k), dict)]
    if missing:
        raise ValueError(f"{where}: {group} summary is missing keys (or they are not objects) "
                         f"{missing}")
    n_frames = summary["n_frames"]
    if type(n_frames) is not int or n_frames < 0:
        raise ValueError(f"{where}: n_frames {n_frames!r} is not a non-negative integer")
    if n_frames == 0:
        raise ValueError(f"{where}: n_frames is 0 (a scenario with no frames)")
    try:
        name = check_scenario_name(summary["data_name"])
        key = partition_key(summary)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error
    return ReleaseScenario(name=name, data_type=data_type, partition_key=key, n_frames=n_frames,
                           folder=folder, summary=summary)


def _check_frame_files(store: _DirectoryStore | _ArchiveStore, scenario: ReleaseScenario) -> None:
    files = store.frame_files(scenario.folder)
    if not files:
        raise ValueError(f"{store.describe(scenario.folder, 'data/')}: no frame files "
                         f"(a scenario with no frames; summary n_frames = {scenario.n_frames})")
    numbers = set()
    for file_name in files:
        match = _FRAME_NAME.match(file_name)
        if match is None:
            raise ValueError(f"{store.describe(scenario.folder, 'data/' + file_name)}: not a "
                             f"frame file name (expected NNNNNN.json)")
        numbers.add(int(match.group(1)))
    expected = set(range(1, scenario.n_frames + 1))
    absent = sorted(expected - numbers)
    if absent:
        shown = ", ".join(f"{n:06d}.json" for n in absent[:5])
        raise ValueError(f"{store.describe(scenario.folder, f'data/{absent[0]:06d}.json')}: "
                         f"frame {absent[0]} is missing ({len(absent)} missing: {shown}"
                         f"{' ...' if len(absent) > 5 else ''}; summary n_frames = "
                         f"{scenario.n_frames})")
    extra = sorted(numbers - expected)
    if extra:
        raise ValueError(f"{store.describe(scenario.folder, f'data/{extra[0]:06d}.json')}: "
                         f"frame {extra[0]} is beyond summary n_frames = {scenario.n_frames} "
                         f"({len(extra)} extra frame files)")


_NUMBER_TYPES = frozenset((float, int))


def _is_number(value: Any) -> bool:
    return type(value) in _NUMBER_TYPES


def _all_numbers(values: list[Any]) -> bool:
    return set(map(type, values)) <= _NUMBER_TYPES


def _parse_frame(data: Any, frame: int, where: str) -> tuple[list, int, list | None, list]:
    """One frame file's ego values (:data:`EGO_KEYS` order), decision, 16 lane coefficients
    (None without lanes) and object rows (:data:`OBJECT_KEYS` order), checked."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: frame {frame}: expected a JSON object, "
                         f"got {type(data).__name__}")
    missing = [k for k in FRAME_KEYS if k not in data]
    if missing:
        raise ValueError(f"{where}: frame {frame} is missing keys {missing}")
    values = [data[k] for k in EGO_KEYS]
    if not _all_numbers(values):
        bad = [k for k, v in zip(EGO_KEYS, values) if not _is_number(v)]
        raise ValueError(f"{where}: frame {frame}: keys {bad} are not numbers")
    code = data["decision"]
    if type(code) is not int or not -128 <= code <= 127:
        raise ValueError(f"{where}: frame {frame}: decision {code!r} is not a small integer")
    coefficients = None
    lane_list = data.get("lanes")
    if lane_list:
        if not isinstance(lane_list, list) or len(lane_list) != 4:
            raise ValueError(f"{where}: frame {frame}: expected 4 lanes, got {lane_list!r:.80}")
        try:
            coefficients = [lane[c] for lane in lane_list for c in ("c0", "c1", "c2", "c3")]
        except (KeyError, TypeError) as error:
            raise ValueError(f"{where}: frame {frame}: a lane lacks coefficient "
                             f"{error} (expected c0..c3)") from error
        if not _all_numbers(coefficients):
            raise ValueError(f"{where}: frame {frame}: lane coefficients are not numbers")
    objects = data["objects"]
    if not isinstance(objects, list):
        raise ValueError(f"{where}: frame {frame}: objects is not a list")
    rows = []
    for number, obj in enumerate(objects):
        try:
            row = [obj[k] for k in OBJECT_KEYS]
        except (KeyError, TypeError) as error:
            raise ValueError(f"{where}: frame {frame}: object {number} lacks key "
                             f"{error}") from error
        if not _all_numbers(row[:-2]) or type(row[-2]) is not int or type(row[-1]) is not int:
            raise ValueError(f"{where}: frame {frame}: object {number} has non-numeric "
                             f"fields (age and id must be integers): {obj!r:.200}")
        rows.append(row)
    return values, code, coefficients, rows


def _read_frames(store: _DirectoryStore | _ArchiveStore, scenario: ReleaseScenario,
                 config: ReleaseConfig) -> tuple[pa.Table, pa.Table]:
    n = scenario.n_frames
    ego = np.empty((n, len(EGO_KEYS)), dtype=np.float64)
    lanes = np.full((n, len(LANE_COLUMNS)), np.nan, dtype=np.float64)
    has_lanes = np.zeros(n, dtype=bool)
    decision = np.empty(n, dtype=np.int8)
    object_rows: list[list[Any]] = []
    object_frames: list[int] = []
    for index in range(n):
        frame = index + 1
        file_name = f"{frame:06d}.json"
        where = store.describe(scenario.folder, f"data/{file_name}")
        values, code, coefficients, rows = _parse_frame(
            _load_json(store.frame(scenario.folder, file_name), where), frame, where)
        ego[index] = values
        decision[index] = code
        if coefficients is not None:
            lanes[index] = coefficients
            has_lanes[index] = True
        object_rows += rows
        object_frames += [frame] * len(rows)
    _check_finite(store, scenario, ego, "ego key", EGO_KEYS)
    _check_finite(store, scenario, np.where(has_lanes[:, None], lanes, 0.0), "lane coefficient",
                  LANE_COLUMNS)
    return (_ego_table(scenario, ego, lanes, has_lanes, decision, config),
            _tracks_table(store, scenario, object_rows, object_frames))


def _ego_table(scenario: ReleaseScenario, ego: np.ndarray, lanes: np.ndarray,
               has_lanes: np.ndarray, decision: np.ndarray, config: ReleaseConfig) -> pa.Table:
    n = len(ego)
    frames = np.arange(1, n + 1, dtype=np.int32)
    ego_columns: dict[str, Any] = {
        "scenario": pa.array([scenario.name] * n, pa.string()),
        "frame": frames,
        "time_s": (frames - 1) * config.frame_period_s,
        "latitude_deg": ego[:, 0], "longitude_deg": ego[:, 1], "heading_rad": ego[:, 2],
        "speed_mps": ego[:, 3], "accel_lon_mps2": ego[:, 4], "accel_lat_mps2": ego[:, 5],
        "yaw_rate_rps": ego[:, 6],
        **{column: lanes[:, i] for i, column in enumerate(LANE_COLUMNS)},
        "lane_deviation_m": ego[:, 7],
        "decision": decision,
        "has_front_right": np.ones(n, dtype=bool),
        "has_rear": np.ones(n, dtype=bool),
        "has_lanes": has_lanes,
        "complete": has_lanes.copy(),
    }
    return pa.table({name: ego_columns[name] for name in EGO_STATES.names}, schema=EGO_STATES)


def _tracks_table(store: _DirectoryStore | _ArchiveStore, scenario: ReleaseScenario,
                  object_rows: list[list[Any]], object_frames: list[int]) -> pa.Table:
    fields = np.array([r[:-2] for r in object_rows], dtype=np.float64).reshape(-1, 8)
    object_frame_array = np.array(object_frames, dtype=np.int32)
    if len(object_rows):
        _check_finite(store, scenario, fields, "object field", OBJECT_FIELDS,
                      frame_of_row=object_frame_array)
    ages = np.array([r[-2] for r in object_rows], dtype=np.int64)
    ids = np.array([r[-1] for r in object_rows], dtype=np.int64)
    if ages.size and (ages.min() < np.iinfo(np.int32).min or ages.max() > np.iinfo(np.int32).max):
        raise ValueError(f"{store.describe(scenario.folder, 'data/')}: object age out of int32")
    track_columns: dict[str, Any] = {
        "scenario": pa.array([scenario.name] * len(object_rows), pa.string()),
        "frame": object_frame_array,
        "id": ids,
        **{name: fields[:, i] for i, name in enumerate(OBJECT_FIELDS)},
        "age": ages.astype(np.int32),
    }
    return pa.table({name: track_columns[name] for name in TRACKS.names}, schema=TRACKS)


def _check_finite(store: _DirectoryStore | _ArchiveStore, scenario: ReleaseScenario,
                  values: np.ndarray, what: str, names: tuple[str, ...],
                  frame_of_row: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(values)
    if not bad.any():
        return
    row, column = (int(i[0]) for i in np.nonzero(bad))
    frame = int(frame_of_row[row]) if frame_of_row is not None else row + 1
    where = store.describe(scenario.folder, f"data/{frame:06d}.json")
    value = float(values[row, column])
    raise ValueError(f"{where}: frame {frame}: {what} {names[column]!r} is {value!r} "
                     f"(non-finite values are not repaired)")
