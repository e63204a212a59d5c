"""``r3 warm-up``: compile the numba kernels into numba's on-disk cache, once per checkout.

The simulator, ingest, detector, tracker, quality measures, the MDN's and the VAE's training
steps and the bootstrap are numba functions compiled on first use (``cache=True``: the machine
code is kept beside the sources, in ``__pycache__``, and reused by every later process until a
source file changes).
Compiling them all takes about 50 s of one core. On a fresh checkout every process pays that on
its first call, and the first partition runs of ``r3 materialize``, which go side by side,
each compile the same kernels at once. ``make install`` runs this command instead: the logs
chain of the ``tiny`` preset for one partition in a temporary folder (its own data root and an
ephemeral Dagster instance: nothing of the user's is read or written), then one epoch of each
network kind (their compiled steps) and one bootstrap replicate set on random inputs, so that every kernel is compiled
with the argument types production passes.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable

PARTITION = "fmtc/straight/near_collision"
"""The partition whose chain is run: an abnormal FMTC scenario with traffic (every kernel of the
logs chain sees objects, tracks and features)."""

LOGS_CHAIN = ("raw_logs", "logs/ego_states", "logs/ground_truth", "logs/point_clouds",
              "logs/object_lists", "logs/detection_quality", "logs/tracks", "logs/features",
              "logs/tracking_quality")
"""The partitioned assets of the logs chain (every numba kernel of simulation and perception)."""


def _learning_kernels() -> None:
    """The compiled training steps (single MDN, ensemble loss, VAE) and the bootstrap's kernel, on
    random inputs."""
    import numpy as np

    from r3_ops.config.learning import TrainingConfig
    from r3_ops.learning import bootstrap, models

    rng = np.random.default_rng(0)
    config = TrainingConfig(epochs=1)
    # the kernels' argument types (float32 arrays, C order) do not depend on the window length
    # or on dropout (an empty mask has the same type), so one frame count compiles them all
    inputs = rng.standard_normal((300, models.INPUT_DIMS[1])).astype(np.float32)
    targets = rng.standard_normal((300, 2)).astype(np.float32)
    for kind in ("mdn", "ensemble", "vae"):
        models.train_network(kind, 1, inputs, targets, config)
    curves = bootstrap.ScenarioCurves(rng.standard_normal(40), np.arange(40) < 20,
                                      np.arange(20) % 4, 4, np.arange(20) % 5, 5)
    curves.auroc_aupr(np.ones((2, 4)), np.ones((2, 5)))


def warm_up(echo: Callable[[str], None] = print) -> float:
    """Compile every numba kernel into its cache (see the module docstring); returns seconds.

    Meant for a process of its own (``r3 warm-up``): it points this process's ``R3_DATA``,
    ``R3_PRESET`` and ``DAGSTER_HOME`` at the temporary folder, drops ``R3_RAW``, ``R3_RIG`` and
    ``R3_DEPLOYMENT``, and loads the definitions with those settings."""
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="r3-warm-up-") as folder:
        for name in ("R3_RAW", "R3_RIG", "R3_DEPLOYMENT"):
            os.environ.pop(name, None)
        os.environ.update(R3_PRESET="tiny", R3_DATA=os.path.join(folder, "data"),
                          DAGSTER_HOME=os.path.join(folder, "dagster"))
        import dagster as dg

        from r3_assets.definitions import defs  # after the settings above: they are read here
        from r3_assets.runtime.materialize import materialize

        with dg.DagsterInstance.ephemeral() as instance:
            ok = materialize(defs, instance, ",".join(LOGS_CHAIN), [PARTITION],
                             echo=lambda line: echo(f"warm-up: {line}"))
        if not ok:
            raise RuntimeError(f"warm-up: the tiny logs chain failed for {PARTITION} (above)")
    _learning_kernels()
    return time.perf_counter() - started
