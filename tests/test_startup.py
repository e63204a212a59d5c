"""Start-up stays light: loading the definitions and ``r3 metrics`` import no stage library.

Each case runs in a fresh interpreter and reports its ``sys.modules``; the heavy libraries (torch
and its compiler, numba, scikit-learn, scipy, matplotlib, shapely, motmetrics, the simulator)
must be imported only by the steps that use them (docs/ARCHITECTURE.md, Start-up). No timings
are asserted here; they are in ``bench/bench_startup.py``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import grimp
import polars as pl
import pytest

from r3_assets.deployment import STEP_MODULES

REPO = Path(__file__).resolve().parents[1]

HEAVY = ("torch", "torch._dynamo", "torch._inductor", "numba", "sklearn", "scipy", "matplotlib",
         "shapely", "motmetrics", "r3_ops.sim")
"""Packages that must not be imported (nor any of their submodules; ``scipy`` covers
``scipy.stats``)."""

LOAD_DEFINITIONS = """
import json, sys
import r3_assets.definitions as definitions
repository = definitions.defs.get_repository_def()
repository.get_all_jobs()
definitions.build_definitions().resolve_asset_graph()
print(json.dumps(sorted(sys.modules)))
"""

RUN_METRICS = """
import contextlib, io, json, sys
from r3_assets.runtime.cli import main
out, err = io.StringIO(), io.StringIO()
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
    code = main(["metrics", "--source", "logs"])
print(json.dumps({"code": code, "stdout": out.getvalue(), "stderr": err.getvalue(),
                  "modules": sorted(sys.modules)}))
"""


def _fresh(code: str, data_root: Path, **env: str) -> object:
    """Run ``code`` in a new interpreter with ``R3_DATA=data_root``; its last stdout line, parsed."""
    environment = {k: v for k, v in os.environ.items() if not k.startswith("R3_")}
    environment.update({"R3_DATA": str(data_root), "PYTHONWARNINGS": "ignore", **env})
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=environment,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def _heavy(modules: list[str]) -> list[str]:
    return sorted(m for m in modules for h in HEAVY if m == h or m.startswith(h + "."))


@pytest.fixture(scope="module")
def definitions_modules(tmp_path_factory) -> list[str]:
    """``sys.modules`` after loading and building the definitions (simulated raw logs)."""
    return _fresh(LOAD_DEFINITIONS, tmp_path_factory.mktemp("data"))


def test_loading_the_definitions_imports_no_stage_library(definitions_modules):
    assert "r3_assets.definitions" in definitions_modules
    assert "r3_ops.config.sim" in definitions_modules  # raw_logs' code version was computed
    assert _heavy(definitions_modules) == []


def test_loading_the_definitions_for_a_log_folder_imports_no_stage_library(tmp_path):
    modules = _fresh(LOAD_DEFINITIONS, tmp_path / "data", R3_RAW=str(tmp_path / "logs"))
    assert "r3_assets.definitions" in modules
    assert _heavy(modules) == []


def test_r3_metrics_reports_a_missing_table_without_stage_libraries(tmp_path):
    report = _fresh(RUN_METRICS, tmp_path)
    assert report["code"] == 1
    assert "metric_table.parquet does not exist" in report["stderr"]
    assert _heavy(report["modules"]) == []


def test_r3_metrics_prints_a_table_without_stage_libraries(tmp_path):
    from r3_ops.learning.metrics import METRIC_COLUMNS
    from storage.layout import DataRoot

    cells = {f"{c}_{m}": [0.75, 0.5] for c in METRIC_COLUMNS for m in ("auroc", "aupr")}
    table = pl.DataFrame({"score": ["mdn_epistemic", "mdn_epistemic"], "frames": [1, 1],
                          "n_expert": [10, 10], **cells, "protocol": ["blocked", "paper"]},
                         schema_overrides={"frames": pl.Int32})
    root = DataRoot(str(tmp_path))
    path = Path(root.uri_of(root.result_path("logs", "metric_table.parquet")))
    path.parent.mkdir(parents=True)
    table.write_parquet(path)
    report = _fresh(RUN_METRICS, tmp_path)
    assert report["code"] == 0, report["stderr"]
    assert "logs - protocol blocked" in report["stdout"] and "logs - protocol paper" in report["stdout"]
    assert "0.750" in report["stdout"] and "0.500" in report["stdout"]
    assert _heavy(report["modules"]) == []


def test_step_processes_preload_every_stage_module_the_assets_import(definitions_modules):
    """The fork server of the multiprocess executor preloads :data:`STEP_MODULES`; every stage
    module an asset or check imports in its body must be among them (or imported by them),
    and every name must exist (the fork server skips a module it cannot import, silently)."""
    assert [m for m in STEP_MODULES if importlib.util.find_spec(m) is None] == []
    graph = grimp.build_graph("r3_ops", "r3_assets", "storage", include_external_packages=False)
    importers = [m for m in graph.modules
                 if m.startswith("r3_assets.assets.") or m == "r3_assets.checks"]
    used = {d for m in importers for d in graph.find_modules_directly_imported_by(m)
            if d.startswith("r3_ops.")}
    preloaded = set(STEP_MODULES).union(*(graph.find_upstream_modules(m) for m in STEP_MODULES))
    missing = sorted(used - preloaded - set(definitions_modules))
    assert missing == []



TRAIN_ONCE = """
import json, sys
import numpy as np
import torch
from r3_ops.config.learning import TrainingConfig
from r3_ops.learning import models
seen = []
with models.torch_settings(1):
    seen.append(torch.are_deterministic_algorithms_enabled())
seen.append(torch.are_deterministic_algorithms_enabled())
x = np.zeros((64, models.INPUT_DIMS[1]), np.float32)
models.train_network("mdn", 1, x, np.zeros((64, 2), np.float32), TrainingConfig(epochs=1))
models.train_network("vae", 1, x, np.zeros((64, 2), np.float32), TrainingConfig(epochs=1))
modules = sorted(sys.modules)
import torch._inductor.config as compiler                # loaded now: the public setter is used
with models.torch_settings(1):
    seen.append([torch.are_deterministic_algorithms_enabled(), compiler.deterministic])
seen.append([torch.are_deterministic_algorithms_enabled(), compiler.deterministic])
print(json.dumps({"seen": seen, "modules": modules}))
"""


def test_training_sets_deterministic_algorithms_without_importing_the_compiler(tmp_path):
    """torch's public setter imports torch._inductor (and torch._dynamo, 1.3-1.9 s) to set a flag
    only torch.compile reads: the project's training sets the eager flag alone, and both flags
    once the compiler's configuration is loaded anyway. (The published variant trains with
    ``torch.optim.Adam`` as the authors do, whose constructor imports torch._dynamo.)"""
    result = _fresh(TRAIN_ONCE, tmp_path)
    assert result["seen"] == [True, False, [True, True], [False, False]]
    assert not [m for m in result["modules"] if m.startswith(("torch._dynamo", "torch._inductor"))]
