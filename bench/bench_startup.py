"""Benchmark of start-up (issue 15): what a user waits for before anything runs.

Each case is a fresh interpreter, timed from outside (interpreter start included), several times;
the median is reported with its ratio to ``import dagster`` alone (the floor: every case below
imports Dagster or polars, nothing else can be faster than that):

- loading the definitions: ``import r3_assets.definitions`` (which builds ``defs``) and
  resolving its repository, what ``dagster dev``, the UI's code server and every run and step
  process do first;
- ``r3 metrics --source logs`` with the table missing (an empty data root) and present;
- the first training call's fixed cost, measured inside one process: importing
  :mod:`r3_ops.learning.models` (torch), then the first and a second ``train_network`` call on
  64 samples for one epoch; the first minus the second is what the first call pays once
  (torch's optimizer imports its compiler stack on first use).

The 1-minute load average (``os.getloadavg``) is taken before each case: other work on the
machine slows every figure. ``R3_BENCH_BASELINE=/path/to/checkout`` adds a column measured with
that checkout's code (e.g. the commit before the start-up work).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = 5
TRAINING_RUNS = 3

IMPORT_DAGSTER = "import dagster"
LOAD_DEFINITIONS = ("import r3_assets.definitions as d; d.defs.get_repository_def()")
R3_METRICS = ("import sys; from r3_assets.runtime.cli import main; "
              "sys.exit(main(['metrics', '--source', 'logs']))")
FIRST_TRAINING = """
import json, time
import numpy as np
started = time.perf_counter()
from r3_ops.learning.models import TrainingConfig, train_network
imported = time.perf_counter()
rng = np.random.default_rng(0)
inputs, targets = rng.normal(size=(64, 33)).astype("f4"), rng.normal(size=(64, 2)).astype("f4")
config = TrainingConfig(epochs=1, late_epoch=1, ensemble_size=2, threads=1)
seconds = []
for _ in range(2):
    t = time.perf_counter()
    train_network("mdn", 1, inputs, targets, config)
    seconds.append(time.perf_counter() - t)
print(json.dumps({"import": imported - started, "first": seconds[0], "second": seconds[1]}))
"""


def _environment(code_root: Path, data_root: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("R3_")}
    env.update({"R3_DATA": str(data_root), "PYTHONWARNINGS": "ignore",
                "PYTHONPATH": os.pathsep.join([str(code_root), env.get("PYTHONPATH", "")])})
    return env


def _timed(code: str, code_root: Path, data_root: Path, expect: int = 0) -> dict:
    """Median wall seconds of :data:`RUNS` fresh interpreters running ``code`` (each must exit
    with ``expect``), and the load before them."""
    load = os.getloadavg()[0]
    seconds = []
    for _ in range(RUNS):
        started = time.perf_counter()
        result = subprocess.run([sys.executable, "-c", code], cwd=code_root, capture_output=True,
                                text=True, env=_environment(code_root, data_root), timeout=600)
        seconds.append(time.perf_counter() - started)
        if result.returncode != expect:
            raise RuntimeError(f"{code!r} exited {result.returncode}: {result.stderr[-2000:]}")
    return {"median": statistics.median(seconds), "min": min(seconds), "max": max(seconds),
            "load": load}


def _training(code_root: Path, data_root: Path) -> dict:
    """Medians of the import, first-call and second-call seconds of :data:`FIRST_TRAINING`."""
    load = os.getloadavg()[0]
    rows = []
    for _ in range(TRAINING_RUNS):
        result = subprocess.run([sys.executable, "-c", FIRST_TRAINING], cwd=code_root,
                                capture_output=True, text=True, timeout=600,
                                env=_environment(code_root, data_root))
        if result.returncode != 0:
            raise RuntimeError(result.stderr)
        rows.append(json.loads(result.stdout.strip().splitlines()[-1]))
    return {key: statistics.median(r[key] for r in rows) for key in rows[0]} | {"load": load}


def _metric_table_root(folder: Path) -> Path:
    """A data root holding a logs metric table (both protocols, two scores, synthetic scores)."""
    import numpy as np
    import polars as pl

    from r3_ops.core.categories import CATEGORY_NAMES
    from r3_ops.learning.metrics import metric_table
    from storage.layout import DataRoot

    rng = np.random.default_rng(0)
    expert = rng.random(2000) < 0.5
    scores = pl.DataFrame({"is_expert": expert,
                           **{c: ~expert & (rng.random(2000) < 0.5) for c in CATEGORY_NAMES},
                           **{s: rng.random(2000) + 0.3 * ~expert
                              for s in ("mdn_epistemic_1f", "vae_reconstruction_5f")}})
    table = pl.concat([metric_table(scores).with_columns(protocol=pl.lit(p))
                       for p in ("blocked", "paper")])
    root = DataRoot(str(folder))
    path = Path(root.uri_of(root.result_path("logs", "metric_table.parquet")))
    path.parent.mkdir(parents=True, exist_ok=True)
    table.write_parquet(path)
    return folder


def _measure(code_root: Path, empty: Path, present: Path) -> dict[str, dict]:
    return {
        "`import dagster` (reference)": _timed(IMPORT_DAGSTER, code_root, empty),
        "load the definitions (import + build + resolve)": _timed(LOAD_DEFINITIONS, code_root,
                                                                   empty),
        "`r3 metrics --source logs`, table missing": _timed(R3_METRICS, code_root, empty,
                                                            expect=1),
        "`r3 metrics --source logs`, table present": _timed(R3_METRICS, code_root, present),
        "first training call": _training(code_root, empty),
    }


def _rows(results: dict[str, dict[str, dict]]) -> list[str]:
    columns = list(results)
    header = "| case | " + " | ".join(f"{c}: s (x dagster) | load" for c in columns) + " |"
    lines = [header, "|---|" + "---:|---:|" * len(columns)]
    for case in results[columns[0]]:
        if case == "first training call":
            continue
        cells = []
        for column in columns:
            r, floor = results[column][case], results[column]["`import dagster` (reference)"]
            cells.append(f"{r['median']:.2f} ({r['median'] / floor['median']:.2f}) | "
                         f"{r['load']:.1f}")
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    return lines


def _training_lines(results: dict[str, dict[str, dict]]) -> list[str]:
    lines = ["| first training call | " + " | ".join(results) + " |",
             "|---|" + "---:|" * len(results)]
    for key, label in (("import", "import r3_ops.learning.models (torch), s"),
                       ("first", "first train_network call (64 samples, 1 epoch), s"),
                       ("second", "second call, s"), ("load", "load average")):
        lines.append(f"| {label} | " + " | ".join(
            f"{results[c]['first training call'][key]:.2f}" for c in results) + " |")
    return lines


def main() -> str:
    baseline = os.environ.get("R3_BENCH_BASELINE")
    with tempfile.TemporaryDirectory() as tmp:
        empty, present = Path(tmp) / "empty", _metric_table_root(Path(tmp) / "present")
        empty.mkdir()
        started = os.getloadavg()[0]
        results = {"this checkout": _measure(REPO, empty, present)}
        if baseline:
            commit = subprocess.run(["git", "-C", baseline, "rev-parse", "--short", "HEAD"],
                                    capture_output=True, text=True).stdout.strip()
            results[f"baseline {commit or Path(baseline).name}"] = _measure(Path(baseline), empty,
                                                                           present)
        ended = os.getloadavg()[0]
    return "\n".join([
        "## Start-up (issue 15)", "",
        f"Fresh interpreters on {os.cpu_count()} cores, median of {RUNS} runs each (first "
        f"training call: {TRAINING_RUNS}); in parentheses the ratio to `import dagster`; "
        f"\"load\": 1-minute load average before the case (section start {started:.1f}, end "
        f"{ended:.1f}). Targets: definitions under 3 s, `r3 metrics` under 1 s.", "",
        *_rows(results), "",
        "The first training call's fixed cost, inside one process (medians):", "",
        *_training_lines(results), "",
        "The definitions import no stage library (torch, numba, scikit-learn, scipy.stats, the "
        "simulator: `tests/test_startup.py`); a step imports what it runs, and the "
        "multiprocess executor's fork server preloads them once per run "
        "(`r3_assets.deployment.STEP_MODULES`). The first training call sets torch's "
        "deterministic mode without `torch.use_deterministic_algorithms`, which imports the "
        "compiler (`torch._inductor`, `torch._dynamo`: about 2 s of that call until 2026-12-18) "
        "to set a flag only `torch.compile` reads (`r3_ops.learning.models."
        "_use_deterministic_algorithms`; `tests/test_startup.py`).",
    ])


if __name__ == "__main__":
    print(main())
