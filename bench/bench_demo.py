"""Benchmark of ``make demo`` from a fresh clone (issue 15: under 10 minutes after the install).

What a new user does, timed from outside: ``git clone`` of this checkout's HEAD into a temporary
folder with ``../shared`` beside it (a link to this checkout's), ``make install`` (virtual
environment, ``pip install -e .[dev]``, ``r3 warm-up``), then ``make demo`` (the ``tiny``
preset, full training of the release's models). The demo's phases come from its own progress
lines (the 13 partition runs end with the line ``[13/14]``, the learning run with ``[14/14]``),
its longest steps from the clone's Dagster instance. The 1-minute load average is sampled every
5 s during the demo: other work on the machine slows every figure. The reference in the same run
is the install's kernel compilation (``r3 warm-up``), which a fresh clone's demo paid in its
first runs before it moved into the install.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 600.0
"""Issue 15: the demo after the install in under 10 minutes."""

STEP_STATS = """
import json, dagster as dg
instance = dg.DagsterInstance.get()
run = instance.get_runs(limit=1)[0]
print(json.dumps(sorted(((s.step_key, (s.end_time or 0) - (s.start_time or 0))
                         for s in instance.get_run_step_stats(run.run_id)), key=lambda r: -r[1])))
"""


def _environment() -> dict[str, str]:
    drop = ("R3_", "DAGSTER_HOME", "VIRTUAL_ENV")
    return {k: v for k, v in os.environ.items() if not k.startswith(drop) and k != "CI"}


def _demo(clone: Path, env: dict[str, str]) -> tuple[float, dict[str, float], list[float]]:
    """Seconds of ``make demo``, the times its phase lines appeared, the load samples."""
    loads: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(5.0):
            loads.append(os.getloadavg()[0])

    sampler = threading.Thread(target=sample, daemon=True)
    marks: dict[str, float] = {}
    started = time.perf_counter()
    sampler.start()
    with subprocess.Popen(["make", "demo"], cwd=clone, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True) as process:
        for line in process.stdout:
            for mark in ("[13/14]", "[14/14]"):
                if line.startswith(mark):
                    marks[mark] = time.perf_counter() - started
    seconds = time.perf_counter() - started
    done.set()
    if process.returncode != 0:
        raise RuntimeError(f"make demo failed in {clone} (exit {process.returncode})")
    return seconds, marks, loads


def main() -> str:
    with tempfile.TemporaryDirectory(prefix="r3-bench-demo-") as folder:
        clone = Path(folder) / "main"
        subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
        (Path(folder) / "shared").symlink_to(REPO.parent / "shared")
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=clone, check=True,
                                capture_output=True, text=True).stdout.strip()
        env = _environment()
        started = time.perf_counter()
        install = subprocess.run(["make", "install"], cwd=clone, env=env, capture_output=True,
                                 text=True)
        install_s = time.perf_counter() - started
        if install.returncode != 0:
            raise RuntimeError(f"make install failed:\n{install.stdout[-2000:]}{install.stderr[-2000:]}")
        found = re.search(r"compiled into their caches in (\d+) s", install.stdout)
        warm_up_s = float(found.group(1)) if found else float("nan")
        load_before = os.getloadavg()[0]
        demo_s, marks, loads = _demo(clone, env)
        steps = json.loads(subprocess.run(
            [str(clone / ".venv" / "bin" / "python"), "-c", STEP_STATS], cwd=clone,
            env={**env, "DAGSTER_HOME": str(clone / ".dagster"), "PYTHONWARNINGS": "ignore"},
            check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
    partitions = marks.get("[13/14]", float("nan"))
    learning = marks.get("[14/14]", float("nan")) - partitions
    loads = loads or [load_before]
    lines = [
        "## `make demo` from a fresh clone (issue 15: under 10 minutes after the install)",
        "",
        f"`git clone` of {commit} with `../shared` beside it, `make install`, then `make demo` "
        "(the `tiny` preset, the release's models in full training); 2 cores. Load average "
        f"(1 min) before the demo {load_before:.1f}, during it mean {statistics.mean(loads):.1f}, "
        f"max {max(loads):.1f}.",
        "",
        "| phase | seconds |",
        "|---|---:|",
        f"| `make install` (reference: of which `r3 warm-up`, the kernels' compilation the demo "
        f"paid before) | {install_s:.0f} ({warm_up_s:.0f}) |",
        f"| **`make demo`** | **{demo_s:.0f}** ({demo_s / 60:.1f} min) |",
        f"| the 13 partition runs, two at a time | {partitions:.0f} |",
        f"| the learning run (all unpartitioned assets) | {learning:.0f} |",
        f"| the metric tables printed | {demo_s - partitions - learning:.0f} |",
        "",
        f"Target under {TARGET_S / 60:.0f} minutes: **{'met' if demo_s < TARGET_S else 'not met'}** "
        f"({demo_s / TARGET_S:.2f} of it). Longest steps of the learning run:",
        "",
        "| step | seconds |",
        "|---|---:|",
        *[f"| `{key}` | {seconds:.1f} |" for key, seconds in steps[:6]],
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
