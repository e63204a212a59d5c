"""``r3 reproduce``: the published variant on the whole R3 release for several seeds, compared with
the paper's Table III, written to ``docs/results/published/`` (issue 14).

The Dagster chain (``release/published_*``, ``release/paper_comparison``) computes one seed
inside the pipeline; this command runs the same :mod:`r3_ops.learning.published` functions for every seed
given, side by side in worker processes (one torch thread each), and writes:

- ``paper_comparison.md`` / ``.csv`` / ``.png``: seed ``seeds[0]`` cell by cell, and the spread of
  mean / max |dAUROC| and |dAUPR| over all seeds;
- ``paper_comparison_seeds.csv``: every seed's cells;
- ``metric_table_published.md``: seed ``seeds[0]``'s metric table;
- ``bootstrap_published.md`` / ``.csv``: scenario-level 95 % intervals of seed ``seeds[0]``'s
  cells (:mod:`r3_ops.learning.bootstrap`), the AUPR base rate, inverted scores;
- ``manifest.json``: seeds, configuration, versions, the summary numbers (a rerun must match
  them; see ``docs/results/published/README.md`` for the tolerance).

Usage: ``r3 reproduce [--seeds 0 1 2] [--out docs/results/published] [--workers 2]
[--cache DIR]`` (``--cache``: keep the trained models, named by the configuration's code
version, and reuse them on the next run).
"""

import argparse
import dataclasses
import io
import json
import platform
import time
from pathlib import Path

import polars as pl

from r3_ops.learning import bootstrap

from r3_ops.learning import metrics

from r3_ops.learning import paper_report

from r3_ops.learning import published
from r3_ops.learning.parallel import run_on_cores, worker_count


def release_features(release_path: str, config=published.FEATURES) -> pl.DataFrame:
    """The whole release's features table with ``config`` (default: the published variant's),
    outside the pipeline (the commands that train many model sets on it)."""
    from r3_ops.learning import features
    from r3_ops.sources.release import open_release

    with open_release(release_path) as release:
        ego, tracks = release.read_scenarios()
        keys = {s.name: s.partition_key for s in release.scenarios()}
    return features.build_features(pl.from_arrow(ego), pl.from_arrow(tracks), keys, config)


def _cache_path(cache: Path | None, config: published.PublishedConfig) -> Path | None:
    """Where ``cache`` keeps the models of ``config``: named by the configuration and by the
    training code itself (the source of :mod:`r3_ops.learning.published`), so models trained by
    older code are never reused."""
    import hashlib

    from r3_assets.versions import code_version

    if cache is None:
        return None
    source = hashlib.sha256(Path(published.__file__).read_bytes()).hexdigest()[:12]
    return cache / (f"published_models_{code_version(config, published.FEATURES)}"
                    f"_{source}.bin")


def _run_seed(features_ipc: bytes, config: published.PublishedConfig,
              cache: Path | None = None, network_workers: int | None = None) -> bytes:
    """One seed: train (on ``network_workers`` cores; default all) or load the models trained
    with the same configuration from ``cache``, score; the scores table as IPC bytes."""
    table = pl.read_ipc(io.BytesIO(features_ipc))
    started = time.perf_counter()
    path = _cache_path(cache, config)
    if path is not None and path.exists():
        models = published.PublishedModels.from_bytes(path.read_bytes())
    else:
        models = published.train_published(table, config, workers=network_workers)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.with_suffix(".tmp").write_bytes(models.to_bytes())
            path.with_suffix(".tmp").rename(path)
    scores = published.score_published(models, table).with_columns(
        pl.lit(config.seed).alias("seed"),
        pl.lit(time.perf_counter() - started).alias("seconds"))
    buffer = io.BytesIO()
    scores.write_ipc(buffer)
    return buffer.getvalue()


def _write_bootstrap(first_scores: pl.DataFrame, lead: int, resamples: int,
                     out: Path) -> bootstrap.BootstrapConfig:
    """Scenario-level bootstrap intervals of the lead seed's cells, as Markdown and CSV."""
    config = bootstrap.BootstrapConfig(resamples=resamples)
    cells, text = [], [f"## Scenario-level bootstrap, seed {lead} ({resamples} resamples, "
                       f"seed {config.seed})", ""]
    for n_frames in sorted(first_scores["frames"].unique().to_list()):
        part = first_scores.filter(pl.col("frames") == n_frames).rename(
            {name: f"{name}_{n_frames}f" for name in published.SCORE_NAMES})
        result = bootstrap.bootstrap_cells(
            part, [f"{name}_{n_frames}f" for name in published.SCORE_NAMES], config)
        cells.append(result)
        text += [f"### {n_frames} frame(s)", "", bootstrap.format_cells(result)]
    all_cells = pl.concat(cells)
    inverted = all_cells.filter(pl.col("inverted")).select("score_column", "category").rows()
    text += ["Inverted (AUROC < 0.5): " + (", ".join(f"{s} / {c}" for s, c in inverted)
                                           or "none"), ""]
    (out / "bootstrap_published.md").write_text("\n".join(text))
    all_cells.write_csv(out / "bootstrap_published.csv")
    return config


def reproduce(release_path: str, paper_path: str, out: Path, seeds: list[int],
              workers: int = 2, epochs: int | None = None, resamples: int = 1000,
              cache: Path | None = None, log=print) -> dict:
    """Run every seed, write the outputs (module docstring) to ``out``; returns the manifest."""
    import torch

    paper = json.loads(Path(paper_path).read_text())
    table = release_features(release_path)
    buffer = io.BytesIO()
    table.write_ipc(buffer)
    payload = buffer.getvalue()
    base = published.PublishedConfig() if epochs is None else published.PublishedConfig(
        epochs=epochs)
    configs = [dataclasses.replace(base, seed=s) for s in seeds]
    log(f"reproduce: {len(table)} frames, seeds {seeds}, {workers} worker(s)")
    # seeds side by side train their networks on one core each; one seed at a time, on all
    network_workers = 1 if worker_count(len(configs), workers) > 1 else None
    results = run_on_cores(_run_seed, [(payload, c, cache, network_workers) for c in configs],
                           workers=workers)
    out.mkdir(parents=True, exist_ok=True)
    comparisons, summaries, tables, first_scores, seconds = [], {}, {}, None, {}
    for config, result in zip(configs, results):
        scores = pl.read_ipc(io.BytesIO(result))
        seconds[config.seed] = float(scores["seconds"][0])
        scores = scores.drop("seed", "seconds")
        first_scores = scores if first_scores is None else first_scores
        metric_table = published.published_metric_table(scores)
        tables[config.seed] = metric_table
        comparison = published.paper_comparison(metric_table, paper)
        summaries[config.seed] = published.comparison_summary(comparison)
        comparisons.append(comparison.with_columns(pl.lit(config.seed).alias("seed")))
        log(f"seed {config.seed}: {summaries[config.seed]} ({seconds[config.seed]:.0f} s)")
    lead = seeds[0]
    lead_comparison = comparisons[0].drop("seed")
    spread = {key: {"mean": sum(s[key] for s in summaries.values()) / len(summaries),
                    "min": min(s[key] for s in summaries.values()),
                    "max": max(s[key] for s in summaries.values())}
              for key in ("mean_abs_d_auroc", "max_abs_d_auroc", "mean_abs_d_aupr",
                          "max_abs_d_aupr")}
    title = f"Published variant (seed {lead}) against the paper's Table III"
    seed_lines = ["", f"Over seeds {seeds}:", "",
                  "| seed | mean abs dAUROC | max abs dAUROC | mean abs dAUPR | max abs dAUPR |",
                  "|---:|---:|---:|---:|---:|"]
    seed_lines += [f"| {s} | {v['mean_abs_d_auroc']:.4f} | {v['max_abs_d_auroc']:.4f} | "
                   f"{v['mean_abs_d_aupr']:.4f} | {v['max_abs_d_aupr']:.4f} |"
                   for s, v in summaries.items()]
    markdown = paper_report.comparison_markdown(lead_comparison, summaries[lead],
                                                title=f"## {title}")
    (out / "paper_comparison.md").write_text(markdown + "\n".join(seed_lines) + "\n")
    lead_comparison.write_csv(out / "paper_comparison.csv")
    pl.concat(comparisons).write_csv(out / "paper_comparison_seeds.csv")
    (out / "paper_comparison.png").write_bytes(paper_report.comparison_png(lead_comparison, title))
    (out / "metric_table_published.md").write_text(
        metrics.format_table(tables[lead], style="markdown"))
    config = _write_bootstrap(first_scores, lead, resamples, out)
    manifest = {"seeds": seeds, "summaries": {str(k): v for k, v in summaries.items()},
                "spread": spread, "training_seconds": {str(k): v for k, v in seconds.items()},
                "config": dataclasses.asdict(base) | {"seed": "per run"},
                "bootstrap": dataclasses.asdict(config), "torch": torch.__version__,
                "python": platform.python_version(), "machine": platform.machine(),
                "frames": len(table)}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, default=str) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    from r3_assets.settings import load_settings

    settings = load_settings()
    parser = argparse.ArgumentParser(prog="r3 reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=Path("docs/results/published"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=None, help="default: the authors' 100")
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--cache", type=Path, default=None,
                        help="keep trained models here, named by their configuration's code "
                             "version, and reuse them (default: train every seed)")
    args = parser.parse_args(argv)
    reproduce(settings.release_path, settings.paper_table_path, args.out, args.seeds,
              workers=args.workers, epochs=args.epochs, resamples=args.resamples,
              cache=args.cache)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
