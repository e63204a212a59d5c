"""Benchmark: label leakage of the simulator's small preset against the real release (issue 13).

:func:`r3_ops.sim.calibration.calibration_report` simulates every FMTC scenario of the small preset
(dynamics only: ground truth within the release tracker's reach stands in for the tracks, so the
figure is the simulator's, not the detector's) and sets its nuisance statistics beside the real
release's. Issue 13's target: leakage AUROC <= 0.6 (grouped cross-validation by scenario). This
was a test that ran only on request (about 4 CPU-minutes); it lives here so that the suite skips
nothing.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import polars as pl

from r3_ops.sim.calibration import calibration_report

RELEASE = Path(os.environ.get("R3_RELEASE", Path(__file__).resolve().parents[2] / "shared" / "data"
                              / "r3-light.tar.gz"))
TARGET = 0.6


def _markdown(table: pl.DataFrame) -> str:
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    for row in table.iter_rows():
        lines.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float)
                                       else str(v).replace("|", "\\|") for v in row) + " |")
    return "\n".join(lines)


def main() -> str:
    started = time.perf_counter()
    report = calibration_report(RELEASE, "small", 0)
    seconds = time.perf_counter() - started
    verdict = "met" if report.simulated_auroc <= TARGET else "NOT met"
    return (f"## Label leakage: small preset vs the release (issue 13)\n\n"
            f"FMTC frames of both; simulated objects are ground truth within the release "
            f"tracker's reach (dynamics only). {seconds:.0f} s, load average "
            f"{os.getloadavg()[0]:.1f} at the end.\n\n"
            f"{_markdown(report.table)}\n\n"
            f"Leakage AUROC of the simulator (grouped CV by scenario): "
            f"**{report.simulated_auroc:.3f}** (target <= {TARGET}: {verdict}); of the release: "
            f"{report.release_auroc:.3f}. Background density the release's objects per frame "
            f"would ask for: {report.suggested_density:.3f} vehicles/km/lane.\n")
