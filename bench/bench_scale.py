"""Scale (issue 15): the logs chain end to end at three sizes, per stage, and the `paper` preset
projected from them.

Sizes: the ``tiny`` and ``small`` presets, and the ``paper`` preset twice, with every scenario's
length scaled by the fractions of ``R3_BENCH_PAPER_FRACTIONS`` (default ``0.1,0.2``; at least the
presets' shortest scenario, :data:`~r3_ops.sim.presets.MIN_FRAMES`): all 382 scenarios and 13
partitions, a tenth and a fifth of the frames. The whole preset (about 53 GB with everything the
pipeline stores, about 1.8 CPU hours) is projected, not run; each size's data is deleted once
measured.
Each size runs in a fresh data root and Dagster instance, stage by stage, each stage one
``r3 materialize --select ...`` in a fresh interpreter (the local deployment: every run in that
process, one after another, so one core), with the simulated logs as a user's folder
(``R3_RAW``) so that simulation is timed on its own. Per stage: CPU seconds of the process (user
+ system, the cost on a dedicated core; wall time is also given), frames per CPU second, peak
RSS; per table the bytes per frame on disk. The stage's checks run with it; every stage pays the
definitions' load and one Dagster run per partition (its fixed cost, visible at ``tiny``).

Projection: the two ``paper`` fractions have the same scenarios, partitions and runs, so what
differs between them is frames alone: per stage the cost of a frame more is the difference of
their costs over the difference of their frames, and the whole preset is the larger fraction plus
that marginal cost for each frame it lacks (the fixed, per-run and per-scenario costs counted
once, as the preset pays them; scaling the cost per frame of a fraction instead counts them ten
times). The growth column compares the cost per frame at the larger fraction with ``small``'s
(1.0: linear).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PAPER_FRAMES = 62_755
STAGES: tuple[tuple[str, str], ...] = (
    ("ingest", "logs/ego_states,logs/ground_truth,logs/point_clouds"),
    ("detect", "logs/object_lists"),
    ("detection quality", "logs/detection_quality"),
    ("track", "logs/tracks"),
    ("tracking quality", "logs/tracking_quality"),
    ("features", "logs/features"),
    ("train", "logs/models"),
    ("score", "logs/scores"),
    ("tables", "logs/metric_table,logs/metric_intervals,logs/nuisance_leakage,"
               "logs/perception_quality"),
)
TABLES = ("point_clouds", "ego_states", "ground_truth", "object_lists", "tracks", "features",
          "scores", "models")

_SIMULATE = """
import json, resource, sys, time
from dataclasses import replace
from r3_ops.sim.presets import MIN_FRAMES, preset_scenarios
from r3_ops.sim.simulate import scenario_path, write_scenario
preset, fraction, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
specs = preset_scenarios(preset)
if fraction < 1:
    specs = [replace(s, n_frames=max(MIN_FRAMES, round(fraction * s.n_frames))) for s in specs]
for k, spec in enumerate(specs):
    write_scenario(spec, 0, scenario_path(out, spec), preset)
    if k % 25 == 0:
        print(f"   simulated {k + 1}/{len(specs)}", file=sys.stderr, flush=True)
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"frames": sum(s.n_frames for s in specs), "scenarios": len(specs),
                  "cpu_s": usage.ru_utime + usage.ru_stime, "rss_mib": usage.ru_maxrss / 1024}))
"""

_MATERIALIZE = """
import json, resource, sys
from r3_assets.runtime.cli import main
code = main(["materialize", "--select", sys.argv[1]])
usage = resource.getrusage(resource.RUSAGE_SELF)
children = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"code": code, "cpu_s": usage.ru_utime + usage.ru_stime + children.ru_utime
                  + children.ru_stime, "rss_mib": max(usage.ru_maxrss, children.ru_maxrss) / 1024}))
"""


def _run(code: str, args: list[str], env: dict[str, str], log: Path) -> dict:
    """Run ``code`` in a fresh interpreter; its last stdout line (JSON) plus the wall seconds."""
    started = time.perf_counter()
    with log.open("a") as sink:
        done = subprocess.run([sys.executable, "-c", code, *args], env=env, cwd=REPO, text=True,
                              stdout=subprocess.PIPE, stderr=sink)
    lines = done.stdout.strip().splitlines()
    with log.open("a") as sink:
        sink.write("\n".join(lines[:-1]) + "\n")
    if done.returncode != 0:
        raise RuntimeError(f"{args}: exit {done.returncode}; see {log}")
    result = json.loads(lines[-1])
    # a failed asset check (e.g. AUROC above chance on `tiny`'s few frames) is a finding, not a
    # failed stage: the assets were written
    errors = [e for line in lines if line.startswith("  ") and ": " in line
              for e in line.split(": ", 1)[1].split(" | ")]
    if result.get("code", 0) != 0 and not (errors and all(e.startswith("check ") for e in errors)):
        raise RuntimeError(f"{args}: r3 materialize failed; see {log}")
    return {**result, "wall_s": time.perf_counter() - started,
            "failed_checks": [e.removeprefix("check ") for e in errors] if result.get("code") else []}


def _table_bytes(data: Path, table: str) -> int:
    """Bytes of a table's committed version (every partition; superseded versions awaiting their
    sweep not counted), or of its file(s) ``logs/<table>*`` when it is not partitioned."""
    from storage import parquet
    from storage.layout import DataRoot

    root = DataRoot(str(data))
    total = 0
    for key in parquet.committed_keys(root, "logs", table):
        folder, files = parquet.committed_partition(root, "logs", table, key)
        total += sum(Path(folder, name).stat().st_size for name in files)
    return total or _bytes(data / "logs" / table)


def _bytes(path: Path) -> int:
    """Bytes of a folder's files, of a file, or of the files ``path.*`` (a table stored as
    ``scores.parquet``)."""
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return sum(p.stat().st_size for p in path.parent.glob(f"{path.name}*") if p.is_file())


def measure(name: str, preset: str, fraction: float, base: Path) -> dict:
    """One size end to end: simulation and every stage, then the bytes per table."""
    raw, data, home = base / "raw", base / "data", base / "dagster"
    for folder in (raw, data, home):
        folder.mkdir(parents=True)
    log = base / "console.log"
    env = {**os.environ, "R3_RAW": str(raw), "R3_DATA": str(data), "DAGSTER_HOME": str(home),
           "R3_PRESET": preset, "R3_TRAINING": "full", "R3_DEPLOYMENT": "local",
           "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    print(f"  {name}: simulate ...", flush=True)
    simulated = _run(_SIMULATE, [preset, str(fraction), str(raw)], env, log)
    stages = {"simulate": simulated}
    for stage, selection in STAGES:
        print(f"  {name}: {stage} ...", flush=True)
        stages[stage] = _run(_MATERIALIZE, [selection], env, log)
    sizes = {"raw MCAP": _bytes(raw)}
    sizes.update({table: _table_bytes(data, table) for table in TABLES})
    sizes["everything else"] = _bytes(data) - sum(sizes[t] for t in TABLES)
    shutil.rmtree(base)  # the next size needs the disk
    return {"name": name, "frames": simulated["frames"], "scenarios": simulated["scenarios"],
            "stages": stages, "bytes": sizes, "load": os.getloadavg()[0]}


def _stage_rows(sizes: list[dict]) -> list[str]:
    head = " | ".join(f"{s['name']} ({s['frames']:,} frames)" for s in sizes)
    rows = [f"| stage | {head} | growth | ms a frame more | projected `paper` (CPU h) | "
            f"peak RSS (MiB) |", "|---|" + "---:|" * len(sizes) + "---:|---:|---:|---:|"]
    largest, lesser, small = sizes[-1], sizes[-2], next(s for s in sizes if s["name"] == "small")
    total = 0.0
    for stage in ["simulate", *[s for s, _ in STAGES]]:
        cells = []
        for size in sizes:
            run = size["stages"][stage]
            cells.append(f"{run['cpu_s']:.0f} s, {size['frames'] / run['cpu_s']:.0f} frames/s")
        per_frame = largest["stages"][stage]["cpu_s"] / largest["frames"]
        growth = per_frame / (small["stages"][stage]["cpu_s"] / small["frames"])
        marginal = _marginal(lesser, largest, stage)
        projected = (largest["stages"][stage]["cpu_s"]
                     + marginal * (PAPER_FRAMES - largest["frames"])) / 3600
        total += projected
        rss = " / ".join(f"{size['stages'][stage]['rss_mib']:.0f}" for size in sizes)
        rows.append(f"| {stage} | {' | '.join(cells)} | {growth:.2f} | {marginal * 1e3:.1f} | "
                    f"{projected:.2f} | {rss} |")
    failed = sorted({f"{size['name']}: {check}" for size in sizes
                     for run in size["stages"].values() for check in run["failed_checks"]})
    walls = " | ".join(f"{sum(r['wall_s'] for r in s['stages'].values()) / 60:.1f} min wall"
                       for s in sizes)
    rows.append(f"| **total** | {walls} |  |  | **{total:.2f}** |  |")
    if failed:
        rows += ["", "Checks that failed (the assets were written): " + "; ".join(failed) + "."]
    return rows


def _marginal(lesser: dict, larger: dict, stage: str) -> float:
    """CPU seconds of one frame more of ``stage`` between two sizes of the same scenarios."""
    return ((larger["stages"][stage]["cpu_s"] - lesser["stages"][stage]["cpu_s"])
            / (larger["frames"] - lesser["frames"]))


def _size_rows(sizes: list[dict]) -> list[str]:
    rows = ["| table | " + " | ".join(s["name"] for s in sizes) + " | projected `paper` (GB) |",
            "|---|" + "---:|" * len(sizes) + "---:|"]
    largest = sizes[-1]
    names = list(largest["bytes"])
    for table in [*names, "total"]:
        def per_frame(size: dict) -> float:
            value = sum(size["bytes"].values()) if table == "total" else size["bytes"][table]
            return value / size["frames"]
        cells = " | ".join(f"{per_frame(s) / 1e3:,.1f} KB" for s in sizes)
        label = f"**{table}**" if table == "total" else table
        rows.append(f"| {label} | {cells} | {per_frame(largest) * PAPER_FRAMES / 1e9:.1f} |")
    return rows


def main() -> str:
    fractions = [float(f) for f in os.environ.get("R3_BENCH_PAPER_FRACTIONS", "0.1,0.2").split(",")]
    if len(fractions) != 2 or not 0 < fractions[0] < fractions[1] <= 1:
        raise SystemExit("R3_BENCH_PAPER_FRACTIONS: two increasing fractions in (0, 1], e.g. 0.1,0.2")
    started = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(dir=os.environ.get("R3_BENCH_TMP")) as tmp:
        sizes = [measure("tiny", "tiny", 1.0, Path(tmp) / "tiny"),
                 measure("small", "small", 1.0, Path(tmp) / "small"),
                 *(measure(f"paper x {f:g}", "paper", f, Path(tmp) / f"paper-{f:g}")
                   for f in fractions)]
    largest = sizes[-1]
    stored = sum(largest["bytes"].values()) - largest["bytes"]["raw MCAP"]
    total_h = sum((largest["stages"][stage]["cpu_s"] + _marginal(sizes[-2], largest, stage)
                   * (PAPER_FRAMES - largest["frames"])) / 3600
                  for stage in ["simulate", *[s for s, _ in STAGES]])
    share = _largest_partition_share()
    return "\n".join([
        "## Scale: the logs chain end to end, and the `paper` preset projected (issue 15)", "",
        f"Fresh data root and instance per size; each stage one `r3 materialize` in a fresh "
        f"interpreter, one core (NUMBA/OMP threads 1), full training; CPU seconds of the stage's "
        f"process and frames per CPU second (the stage's checks and its per-partition Dagster "
        f"runs included); growth: cost per frame at `{largest['name']}` over `small`'s (1.0: "
        f"linear); ms a frame more: between the two `paper` fractions, which keep all "
        f"{largest['scenarios']} scenarios with their lengths scaled (the projection: the larger "
        f"fraction plus that for each frame it lacks). Load average {started:.1f} at the start, "
        f"{max(s['load'] for s in sizes):.1f} at most after a size.", "",
        *_stage_rows(sizes), "",
        "Bytes per frame on disk (each table's committed version; `models` is the trained "
        "networks, `everything else` the rest of the data root: metric tables, pictures, "
        "manifests, and versions superseded by the stage reruns awaiting their sweep):", "",
        *_size_rows(sizes), "",
        f"Everything the pipeline stores besides the raw logs: "
        f"{stored / largest['frames'] / 1e6:.2f} MB per frame at `{largest['name']}` "
        f"(target 0.5); with the raw logs "
        f"{sum(largest['bytes'].values()) / largest['frames'] / 1e6:.2f} MB.", "",
        f"On the 2-core machine: {total_h:.2f} CPU h is **{total_h / 2:.2f} h** of wall time when "
        f"both cores work (simulation as two processes, the partitioned stages two partition runs "
        f"at a time, as `r3 materialize` does by default); the largest partition holds "
        f"{100 * share:.0f} % of the preset's frames, so the partitions split evenly enough over "
        f"two cores. Target: under 1 hour.",
    ])


def _largest_partition_share() -> float:
    """The largest partition's share of the ``paper`` preset's frames."""
    from r3_ops.sim.presets import preset_scenarios

    frames: dict[str, int] = {}
    for spec in preset_scenarios("paper"):
        frames[spec.partition_key] = frames.get(spec.partition_key, 0) + spec.n_frames
    return max(frames.values()) / sum(frames.values())


if __name__ == "__main__":
    print(main())
