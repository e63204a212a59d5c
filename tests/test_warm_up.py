"""``r3 warm-up`` (run by ``make install``) leaves every kernel it reaches compiled in numba's
cache: a later process running the same work compiles nothing, and nothing of the user's data
root or Dagster home is touched."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

WARM_UP_AND_COUNT = """
import contextlib, io, json, sys
from numba.core.registry import CPUDispatcher
from r3_assets.runtime.warm_up import warm_up
with contextlib.redirect_stdout(io.StringIO()):
    warm_up()
dispatchers = [obj for name, module in list(sys.modules.items()) if name.startswith("r3_ops.")
               for obj in vars(module).values() if isinstance(obj, CPUDispatcher)]
print(json.dumps({"dispatchers": len({id(d) for d in dispatchers}),
                  "hits": sum(sum(d._cache_hits.values()) for d in dispatchers),
                  "compiled": sorted({d.__qualname__ for d in dispatchers
                                      if sum(d._cache_misses.values())})}))
"""


def _environment(tmp_path: Path) -> dict[str, str]:
    environment = {k: v for k, v in os.environ.items() if not k.startswith("R3_")}
    environment.update(R3_DATA=str(tmp_path / "users_data"), DAGSTER_HOME=str(tmp_path / "home"),
                       PYTHONWARNINGS="ignore")
    return environment


def test_after_the_warm_up_a_new_process_compiles_no_kernel(tmp_path: Path) -> None:
    environment = _environment(tmp_path)
    first = subprocess.run([sys.executable, "-m", "r3_assets.runtime.cli", "warm-up"], cwd=REPO,
                           env=environment, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "numba kernels compiled into their caches" in first.stdout
    second = subprocess.run([sys.executable, "-c", WARM_UP_AND_COUNT], cwd=REPO, env=environment,
                            capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    report = json.loads(second.stdout.strip().splitlines()[-1])
    assert report["dispatchers"] >= 40          # simulator, perception, tracking, learning
    assert report["hits"] >= 20, report         # loaded from the cache ...
    assert report["compiled"] == [], report     # ... and none compiled again
    assert not (tmp_path / "users_data").exists() and not (tmp_path / "home").exists()
