"""Shared test fixtures: paths to ../shared data (a failure in CI when missing, a skip elsewhere)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from r3_assets.runtime.signals import restore_interrupts

# A suite started in the background of a non-interactive shell inherits SIGINT ignored; tests
# run with Python's own handlers, whoever started them (r3_assets/runtime/signals.py says why).
restore_interrupts()

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("R3_SHARED", REPO.parent / "shared"))


def shared_path(relative: str) -> Path:
    """A file under ../shared: fails in CI (CI=true) when missing, skips on a developer machine."""
    path = SHARED / relative
    if not path.exists():
        message = f"{path} is missing (the shared data folder must sit beside the repository)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def release_archive() -> Path:
    """The real R3 light release archive, ../shared/data/r3-light.tar.gz."""
    return shared_path("data/r3-light.tar.gz")


@pytest.fixture(scope="session")
def published_golden() -> Path:
    """Inputs and outputs of the authors' scoring, ../shared/data/golden/published_scores.npz."""
    return shared_path("data/golden/published_scores.npz")


@pytest.fixture(scope="session")
def paper_table3() -> Path:
    """The paper's Table III cells, ../shared/data/paper_table3.json."""
    return shared_path("data/paper_table3.json")


@pytest.fixture(scope="session")
def real_lidar_dir() -> Path:
    """Real LiDAR sources with labelled boxes (KITTI, SUSTech, PandaSet), ../shared/data/real-lidar."""
    return shared_path("data/real-lidar")


@pytest.fixture()
def dagster_instance(tmp_path, monkeypatch):
    """A persistent Dagster instance in a temporary $DAGSTER_HOME."""
    import dagster as dg

    home = tmp_path / "dagster_home"
    home.mkdir()
    (home / "dagster.yaml").write_text((REPO / "deploy" / "dagster.yaml").read_text())
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    with dg.DagsterInstance.get() as instance:
        yield instance
