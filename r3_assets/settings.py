"""Configuration from the environment, read once when the definitions load.

| variable | meaning | default |
|---|---|---|
| ``R3_DATA`` | data root URI (local folder or ``s3://...``) | ``./data`` |
| ``R3_RAW`` | a folder of your own MCAP logs: ``raw_logs`` then only observes them | unset: simulate into ``<root>/raw`` |
| ``R3_PRESET`` | simulator preset for ``raw_logs`` (``tiny``, ``small``, ``paper``) | ``small`` |
| ``R3_SEED`` | simulator seed | ``0`` |
| ``R3_RELEASE`` | the R3 light release: its ``dataset/`` folder or the ``.tar.gz`` | ``../shared/data/r3-light.tar.gz`` |
| ``R3_PAPER_TABLE`` | the paper's Table III as JSON (``release/paper_comparison``) | ``../shared/data/paper_table3.json`` |
| ``R3_TRAINING`` | training preset: ``full`` (REFERENCE §7) or ``quick`` (few epochs, for tests) | ``full`` |
| ``R3_DEPLOYMENT`` | ``local`` (multiprocess executor) or ``cluster`` (Celery workers, see ``r3_assets.deployment``) | ``local`` |
| ``R3_BROKER`` | Celery broker and result backend URL for ``cluster`` | ``redis://127.0.0.1:56379/0`` |
| ``R3_ALLOW_SHRINK`` | ``1``: a write may replace a partition by an empty or much smaller one (refused otherwise, :mod:`storage.parquet`) | unset |
| ``R3_NIGHTLY_CRON`` | when the ``nightly_reprocessing`` automation runs (cron, UTC) | ``0 2 * * *`` |
| ``R3_RIG`` | the car that recorded the logs: a rig file naming each ``/tf_static`` LiDAR frame's sensor model and the body box (``r3_ops/perception/rigs/*.toml``; positions come from the logs) | the project's car, ``r3_sim_ioniq.toml`` |

Stage parameters are not settings: they are code (:mod:`r3_assets.stages`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BROKER = "redis://127.0.0.1:56379/0"
DEFAULT_CRON = "0 2 * * *"


@dataclass(frozen=True)
class Settings:
    data_root: str
    raw_folder: str | None
    preset: str
    seed: int
    release_path: str
    training: str
    deployment: str = "local"
    broker: str = DEFAULT_BROKER
    nightly_cron: str = DEFAULT_CRON
    allow_shrink: bool = False
    rig_file: str | None = None
    """The recording car's rig file (``R3_RIG``); None: the project's car."""
    paper_table_path: str = str(REPO.parent / "shared" / "data" / "paper_table3.json")

    @property
    def simulate(self) -> bool:
        """True when ``raw_logs`` runs the simulator (no user folder configured)."""
        return self.raw_folder is None


def load_settings() -> Settings:
    """The settings in force now (environment variables, then defaults)."""
    preset = os.environ.get("R3_PRESET", "small")
    if preset not in ("tiny", "small", "paper"):
        raise ValueError(f"R3_PRESET={preset!r}: expected tiny, small or paper")
    training = os.environ.get("R3_TRAINING", "full")
    if training not in ("full", "quick"):
        raise ValueError(f"R3_TRAINING={training!r}: expected full or quick")
    deployment = os.environ.get("R3_DEPLOYMENT", "local")
    if deployment not in ("local", "cluster"):
        raise ValueError(f"R3_DEPLOYMENT={deployment!r}: expected local or cluster")
    rig_file = os.environ.get("R3_RIG") or None
    if rig_file is not None and not Path(rig_file).is_file():
        raise ValueError(f"R3_RIG={rig_file!r}: no such rig file (a TOML file like "
                         f"r3_ops/perception/rigs/r3_sim_ioniq.toml)")
    seed = os.environ.get("R3_SEED", "0")
    try:
        seed_value = int(seed)
    except ValueError:
        raise ValueError(f"R3_SEED={seed!r}: expected an integer") from None
    return Settings(
        data_root=os.environ.get("R3_DATA", "./data"),
        raw_folder=os.environ.get("R3_RAW") or None,
        preset=preset,
        seed=seed_value,
        release_path=os.environ.get("R3_RELEASE",
                                    str(REPO.parent / "shared" / "data" / "r3-light.tar.gz")),
        training=training,
        deployment=deployment,
        broker=os.environ.get("R3_BROKER", DEFAULT_BROKER),
        nightly_cron=os.environ.get("R3_NIGHTLY_CRON", DEFAULT_CRON),
        allow_shrink=os.environ.get("R3_ALLOW_SHRINK", "") == "1",
        rig_file=rig_file,
        paper_table_path=os.environ.get("R3_PAPER_TABLE",
                                        str(REPO.parent / "shared" / "data" / "paper_table3.json")),
    )
