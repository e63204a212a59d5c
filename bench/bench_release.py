"""Benchmark: importing the whole R3 light release (frames/s; target: whole release under 60 s).

Measured on one core, tables kept in memory only; wall and process CPU seconds are both reported
(the machine is shared, so CPU seconds are the steadier figure):

- the importer on the archive (``open_release(<.tar.gz>)`` + ``read_scenarios()``), split into
  opening (decompress, index, validate summaries and frame sets) and parsing frames to tables;
- reference in the same run: the plain approach, a :mod:`tarfile` streaming pass calling
  ``json.loads`` on every member (no validation, no tables). The ratio importer / reference says
  what the importer costs relative to merely reading and parsing the archive.

Archive: ``$R3_RELEASE`` when it names a file, else ``../shared/data/r3-light.tar.gz``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import json  # noqa: E402
import tarfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from r3_ops.sources.release import open_release  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 60.0


def archive_path() -> Path:
    """The release archive to import."""
    configured = os.environ.get("R3_RELEASE")
    if configured and Path(configured).is_file():
        return Path(configured)
    return REPO.parent / "shared" / "data" / "r3-light.tar.gz"


def _import(source: Path) -> dict[str, float]:
    """Wall and CPU seconds of one whole-release import, with its counts."""
    wall, cpu = time.perf_counter(), time.process_time()
    with open_release(source) as release:
        open_wall, open_cpu = time.perf_counter() - wall, time.process_time() - cpu
        ego_states, tracks = release.read_scenarios()
        n_scenarios = len(release.scenarios())
    return {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu,
            "open_wall": open_wall, "open_cpu": open_cpu, "scenarios": n_scenarios,
            "frames": ego_states.num_rows, "objects": tracks.num_rows}


def _reference(source: Path) -> dict[str, float]:
    """Wall and CPU seconds of a tarfile + json.loads pass, with its counts."""
    wall, cpu = time.perf_counter(), time.process_time()
    members = size = 0
    with tarfile.open(source, mode="r|gz") as archive:
        for member in archive:
            if member.isfile() and member.name.endswith(".json"):
                content = archive.extractfile(member).read()
                json.loads(content)
                members += 1
                size += len(content)
    return {"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu,
            "members": members, "bytes": size}


def main() -> str:
    source = archive_path()
    if not source.is_file():
        raise FileNotFoundError(f"{source}: release archive missing (set R3_RELEASE)")
    imported = _import(source)
    reference = _reference(source)
    n_frames = imported["frames"]
    json_mb = reference["bytes"] / 1e6
    lines = [
        "## Release import (R3 light release, one core)",
        "",
        f"Archive `{source.name}`: {source.stat().st_size / 1e6:.1f} MB compressed, "
        f"{reference['members']:,} JSON members ({json_mb:.1f} MB of JSON); "
        f"{imported['scenarios']} scenarios, {n_frames:,} frames, {imported['objects']:,} "
        f"objects. Tables in memory only.",
        "",
        "| pass | wall s | CPU s | of which open (wall / CPU s) | frames/s (wall) | "
        "frames/s (CPU) | JSON MB/s (wall) |",
        "|---|---:|---:|---:|---:|---:|---:|",
        f"| importer: `open_release` + `read_scenarios` | {imported['wall']:.2f} | "
        f"{imported['cpu']:.2f} | {imported['open_wall']:.2f} / {imported['open_cpu']:.2f} | "
        f"{n_frames / imported['wall']:,.0f} | {n_frames / imported['cpu']:,.0f} | "
        f"{json_mb / imported['wall']:.1f} |",
        f"| reference: tarfile stream + json.loads | {reference['wall']:.2f} | "
        f"{reference['cpu']:.2f} | - | {n_frames / reference['wall']:,.0f} | "
        f"{n_frames / reference['cpu']:,.0f} | {json_mb / reference['wall']:.1f} |",
        "",
        f"Importer / reference ratio: **{imported['wall'] / reference['wall']:.2f}** wall, "
        f"**{imported['cpu'] / reference['cpu']:.2f}** CPU (below 1: the whole import, validated "
        f"and into tables, is faster than merely streaming and parsing the archive with "
        f"tarfile + json).",
        f"Target, whole release from the archive under {TARGET_S:.0f} s: "
        f"**{'met' if imported['wall'] < TARGET_S else 'NOT met'}** ({imported['wall']:.1f} s "
        f"wall).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
