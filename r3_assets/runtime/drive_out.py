"""``r3 drive-out``: leave-one-expert-drive-out evaluation of the project's models on the whole
R3 release (:mod:`r3_ops.learning.drive_out`), written to ``docs/results/drive_out/``.

One full model set per expert drive (13 on the release, each as long as one protocol's training
in ``release/models``), so this is a command beside the pipeline, like ``r3 reproduce``, not an
asset every ``make demo`` pays for. Folds run side by side in worker processes, one torch thread
each. Writes:

- ``drive_out.md``: mean AUROC over the folds per score and category, its range, the mean over
  the FMTC drives, and the blocked protocol's AUROC beside it (from ``$R3_DATA/release/
  metric_table.parquet`` when it exists);
- ``drive_out_cells.csv``: every fold's AUROC / AUPR per score and category;
  ``drive_out_summary.csv``: the summary;
- ``manifest.json``: drives, configuration, training seconds per fold, versions.

Usage: ``r3 drive-out [--out docs/results/drive_out] [--workers 2] [--epochs N]
[--drives NAME ...]``.
"""

import argparse
import dataclasses
import io
import json
import multiprocessing
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import polars as pl

from r3_ops.config.learning import FeatureConfig, TrainingConfig
from r3_ops.learning import drive_out


def _run_fold(features_ipc: bytes, drive: str, config: TrainingConfig) -> tuple[bytes, float]:
    """One fold: train on the other drives, score, its metric table's cells (IPC bytes) and the
    fold's seconds."""
    from r3_ops.learning import metrics, models, scores

    started = time.perf_counter()
    table = drive_out.fold_features(pl.read_ipc(io.BytesIO(features_ipc)), drive)
    model_set = models.train_models(table, "blocked", config)
    scored = scores.score_frames(model_set, table, "blocked")
    location = table.filter(pl.col("scenario") == drive)["partition_key"][0].split("/")[0]
    cells = drive_out.fold_cells(drive, location, metrics.metric_table(scored))
    buffer = io.BytesIO()
    cells.write_ipc(buffer)
    return buffer.getvalue(), time.perf_counter() - started


def run(release_path: str, out: Path, workers: int = 2, epochs: int | None = None,
        drives: list[str] | None = None, blocked_table: Path | None = None,
        log=print) -> dict:
    """Every fold (all expert drives, or ``drives``), the outputs (module docstring) into
    ``out``; returns the manifest."""
    import torch

    from r3_assets.runtime.reproduce import release_features

    table = release_features(release_path, FeatureConfig())
    chosen = drives or drive_out.expert_drives(table)
    base = TrainingConfig(threads=1) if epochs is None else TrainingConfig(
        threads=1, epochs=epochs, late_epoch=min(TrainingConfig().late_epoch, epochs))
    buffer = io.BytesIO()
    table.write_ipc(buffer)
    payload = buffer.getvalue()
    log(f"drive-out: {len(table)} frames, {len(chosen)} folds, {workers} worker(s)")
    results: dict[str, tuple[bytes, float]] = {}
    if workers < 2:
        for drive in chosen:
            results[drive] = _run_fold(payload, drive, base)
            log(f"fold {drive}: {results[drive][1]:.0f} s")
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {d: pool.submit(_run_fold, payload, d, base) for d in chosen}
            for drive, future in futures.items():
                results[drive] = future.result()
                log(f"fold {drive}: {results[drive][1]:.0f} s")
    cells = pl.concat([pl.read_ipc(io.BytesIO(results[d][0])) for d in chosen])
    summary = drive_out.summarise(cells)
    blocked = None
    if blocked_table is not None and blocked_table.exists():
        blocked = pl.read_parquet(blocked_table).filter(pl.col("protocol") == "blocked")
    out.mkdir(parents=True, exist_ok=True)
    title = (f"# Leave-one-expert-drive-out ({len(chosen)} folds, {base.epochs} epochs)\n\n")
    (out / "drive_out.md").write_text(title + drive_out.summary_markdown(summary, blocked))
    cells.write_csv(out / "drive_out_cells.csv")
    summary.write_csv(out / "drive_out_summary.csv")
    manifest = {"drives": chosen, "seconds": {d: results[d][1] for d in chosen},
                "config": dataclasses.asdict(base), "features": dataclasses.asdict(FeatureConfig()),
                "blocked_table": str(blocked_table) if blocked is not None else None,
                "torch": torch.__version__, "python": platform.python_version(),
                "machine": platform.machine(), "frames": len(table)}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, default=str) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    from r3_assets.settings import load_settings

    settings = load_settings()
    parser = argparse.ArgumentParser(prog="r3 drive-out", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/results/drive_out"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=None, help="default: REFERENCE §7's 100")
    parser.add_argument("--drives", nargs="+", default=None,
                        help="expert scenarios to leave out (default: every one)")
    args = parser.parse_args(argv)
    from storage.layout import DataRoot

    root = DataRoot(settings.data_root)
    blocked = Path(root.result_path("release", "metric_table.parquet")) if root.is_local else None
    run(settings.release_path, args.out, workers=args.workers, epochs=args.epochs,
        drives=args.drives, blocked_table=blocked)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
