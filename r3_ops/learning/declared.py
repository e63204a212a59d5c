"""One declared detector, chosen on a validation split and reported on a test split (issue 14,
part 3).

Picking the best score per column of a metric table looks at the test labels: the best of 15
scores on a few dozen scenarios is optimistic. Here the choice is made once, on data the report
never uses.

**Split.** The held-out frames of one protocol (``DeclaredConfig.protocol``, the blocked one) are
cut in two disjoint halves, per partition key (so every category keeps scenarios on both sides):

- expert frames by **block** (a block is 30 s of one drive, ``features.block``): the key's
  held-out blocks, ordered by (scenario, block), are permuted with
  ``numpy.random.default_rng([seed, crc32(partition key)])`` and the first
  ``floor(validation_fraction * n)`` go to validation;
- abnormal frames by **scenario**, the same way over the key's abnormal scenarios (ordered by
  name).

A key with a single unit gives it to test. Validation and test therefore share no block and no
abnormal scenario; the models never saw either (their training blocks and guard frames are
outside the held-out set).

**Candidates** (:func:`candidate_scores`): every score column of the scores table, and the rank
fusion (:func:`r3_ops.learning.uncertainty.rank_fusion`, the mean of the two scores' normalised
ranks over the frames being scored, no labels) of every pair of them: the paper recommends
fusing epistemic uncertainty with reconstruction, and a pair is the smallest fixed fusion.

**Choice** (:func:`choose_detector`): the candidate with the highest mean validation AUROC over
the categories that have validation positives (ties: the first in candidate order, single scores
before fusions). **Report** (:func:`declared_report`): the chosen candidate on the test half,
with the scenario-level bootstrap intervals of :mod:`r3_ops.learning.bootstrap`, beside the
paper's best per column (Table III), the published variant's best per column on this release,
their maximum (the target) and, for context only, the best candidate per column picked on the
test half itself.
"""

from __future__ import annotations

import io
import itertools
import math
import textwrap
import zlib
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import polars as pl

from r3_ops.config.learning import BootstrapConfig, DeclaredConfig
from r3_ops.core.categories import CATEGORY_NAMES
from r3_ops.learning.metrics import category_label, score_column_names
from r3_ops.learning.uncertainty import rank_fusion

__all__ = ["DeclaredConfig", "Choice", "validation_halves", "candidate_scores",
           "choose_detector", "column_targets", "declared_report", "report_markdown",
           "report_png"]

HALVES: tuple[str, ...] = ("validation", "test")


def validation_halves(frames: pl.DataFrame, config: DeclaredConfig = DeclaredConfig()
                      ) -> np.ndarray:
    """``"validation"`` or ``"test"`` per row of ``frames`` (held-out frames of one protocol with
    ``scenario``, ``partition_key``, ``is_expert`` and, for expert rows, ``block``); the rules in
    the module docstring."""
    missing = [c for c in ("scenario", "partition_key", "is_expert", "block")
               if c not in frames.columns]
    if missing:
        raise ValueError(f"validation_halves: frames lack columns {missing}")
    unit = pl.when(pl.col("is_expert")).then(
        pl.col("scenario") + pl.lit("\x00") + pl.col("block").cast(pl.String)
    ).otherwise(pl.col("scenario"))
    keyed = frames.select("partition_key", unit=unit)
    if keyed["unit"].null_count():
        row = frames.filter(unit.is_null()).row(0, named=True)
        raise ValueError(f"validation_halves: expert frame {row['scenario']!r} "
                         f"{row.get('frame')} has no block")
    units = keyed.unique().sort("partition_key", "unit")
    chosen: set[tuple[str, str]] = set()
    for (key,), group in units.group_by("partition_key", maintain_order=True):
        names = group["unit"].to_list()
        rng = np.random.default_rng([config.seed, zlib.crc32(key.encode("utf-8"))])
        order = rng.permutation(len(names))
        n_validation = math.floor(config.validation_fraction * len(names))
        chosen.update((key, names[i]) for i in order[:n_validation])
    pairs = zip(keyed["partition_key"].to_list(), keyed["unit"].to_list())
    return np.array(["validation" if p in chosen else "test" for p in pairs], dtype=object)


def candidate_scores(scores: pl.DataFrame) -> dict[str, np.ndarray]:
    """Every score column of ``scores`` and the rank fusion of every pair of them (named
    ``rank_fusion(a, b)``), over the rows of ``scores``; single scores first, in table order."""
    columns = score_column_names(scores)
    if not columns:
        raise ValueError("candidate_scores: no score columns named '<score>_<n>f'")
    values = {c: scores[c].to_numpy().astype(np.float64) for c in columns}
    for column, array in values.items():
        if not np.isfinite(array).all():
            raise ValueError(f"candidate_scores: score column {column!r} has non-finite values")
    fused = {f"rank_fusion({a}, {b})": rank_fusion(values[a], values[b])
             for a, b in itertools.combinations(columns, 2)}
    return {**values, **fused}


def _aurocs(candidates: Mapping[str, np.ndarray], scores: pl.DataFrame) -> pl.DataFrame:
    """AUROC of every candidate per category (expert frames negative, the category's abnormal
    frames positive; null for a category without positives or negatives)."""
    from sklearn.metrics import roc_auc_score  # seconds to import

    expert = scores["is_expert"].to_numpy()
    rows = []
    for name, values in candidates.items():
        row: dict[str, object] = {"candidate": name}
        for category in CATEGORY_NAMES:
            positive = scores[category].to_numpy() & ~expert
            keep = positive | expert
            row[category] = (float(roc_auc_score(positive[keep], values[keep]))
                             if positive.any() and expert.any() else None)
        rows.append(row)
    schema = {"candidate": pl.String, **{c: pl.Float64 for c in CATEGORY_NAMES}}
    table = pl.DataFrame(rows, schema=schema)
    return table.with_columns(mean_auroc=pl.mean_horizontal(*CATEGORY_NAMES))


@dataclass(frozen=True)
class Choice:
    """The declared detector: its candidate name and the validation ranking of every candidate
    (``candidate``, AUROC per category, ``mean_auroc``; best first)."""

    name: str
    ranking: pl.DataFrame


def choose_detector(validation: pl.DataFrame) -> Choice:
    """The candidate with the highest mean AUROC over the categories on ``validation`` (a scores
    table holding the validation half only)."""
    _require_classes(validation, "validation")
    table = _aurocs(candidate_scores(validation), validation)
    if table["mean_auroc"].null_count() == len(table):
        raise ValueError("choose_detector: no category has validation positives")
    ranking = table.with_row_index("order").sort(["mean_auroc", "order"],
                                                 descending=[True, False]).drop("order")
    return Choice(name=ranking["candidate"][0], ranking=ranking)


def column_targets(paper: Mapping, published_table: pl.DataFrame) -> pl.DataFrame:
    """Per category: the paper's best AUROC in Table III (``paper``: the parsed
    ``paper_table3.json``), the published variant's best on this release (``published_table``:
    its metric table) and ``target``, the higher of the two."""
    from r3_ops.learning.published import PAPER_COLUMNS

    paper_best = {PAPER_COLUMNS[c]: max(row["auroc"][i] for row in paper["rows"])
                  for i, c in enumerate(paper["columns"])}
    rows = []
    for category in CATEGORY_NAMES:
        column = f"{category}_auroc"
        published = (published_table[column].max() if column in published_table.columns
                     else None)
        best = [v for v in (paper_best.get(category), published) if v is not None]
        rows.append({"category": category, "paper_best": paper_best.get(category),
                     "published_best": published, "target": max(best) if best else None})
    return pl.DataFrame(rows, schema={"category": pl.String, "paper_best": pl.Float64,
                                      "published_best": pl.Float64, "target": pl.Float64})


def declared_report(test: pl.DataFrame, choice: Choice, targets: pl.DataFrame,
                    config: BootstrapConfig = BootstrapConfig()) -> pl.DataFrame:
    """The declared detector on ``test`` (a scores table holding the test half only), one row
    per category: AUROC and AUPR with scenario-level bootstrap intervals, base rate and counts
    (:func:`r3_ops.learning.bootstrap.bootstrap_cells`), the targets (:func:`column_targets`),
    ``beaten`` (AUROC above the target), ``beaten_low`` (the interval's lower bound above it),
    and ``best_on_test`` / ``best_on_test_candidate``: the best candidate per category picked on
    this same test half (optimistic; for context)."""
    from r3_ops.learning import bootstrap

    _require_classes(test, "test")
    candidates = candidate_scores(test)
    if choice.name not in candidates:
        raise ValueError(f"declared_report: the chosen candidate {choice.name!r} cannot be "
                         f"computed from the test scores' columns")
    column = "declared"
    table = test.select("scenario", "partition_key", "is_expert", *CATEGORY_NAMES).with_columns(
        pl.Series(column, candidates[choice.name], dtype=pl.Float64))
    cells = bootstrap.bootstrap_cells(table, [column], config).drop("score_column")
    on_test = _aurocs(candidates, test)
    best = []
    for category in CATEGORY_NAMES:
        values = on_test[category]
        if values.null_count() == len(values):
            best.append({"category": category, "best_on_test": None,
                         "best_on_test_candidate": None})
            continue
        row = on_test.filter(pl.col(category) == values.max()).row(0, named=True)
        best.append({"category": category, "best_on_test": row[category],
                     "best_on_test_candidate": row["candidate"]})
    report = (cells.join(targets, on="category", how="left")
              .join(pl.DataFrame(best, schema={"category": pl.String, "best_on_test": pl.Float64,
                                               "best_on_test_candidate": pl.String}),
                    on="category", how="left"))
    return report.with_columns(
        detector=pl.lit(choice.name),
        beaten=pl.col("auroc") > pl.col("target"),
        beaten_low=pl.col("auroc_low") > pl.col("target"))


def split_summary(held_out: pl.DataFrame, halves: np.ndarray) -> pl.DataFrame:
    """Per half: expert blocks and frames, abnormal scenarios and frames (``held_out`` as for
    :func:`validation_halves`)."""
    table = held_out.with_columns(half=pl.Series(halves, dtype=pl.String))
    expert = table.filter(pl.col("is_expert"))
    abnormal = table.filter(~pl.col("is_expert"))
    rows = []
    for half in HALVES:
        e = expert.filter(pl.col("half") == half)
        a = abnormal.filter(pl.col("half") == half)
        rows.append({"half": half, "expert_blocks": e.select("scenario", "block").n_unique()
                     if len(e) else 0, "expert_frames": len(e),
                     "abnormal_scenarios": a["scenario"].n_unique(), "abnormal_frames": len(a)})
    return pl.DataFrame(rows)


def report_markdown(report: pl.DataFrame, choice: Choice, summary: pl.DataFrame,
                    protocol: str, top: int = 10) -> str:
    """The beaten / not-beaten table with intervals, the split's sizes and the validation
    ranking's head, as Markdown."""
    name = choice.name
    validation_mean = choice.ranking["mean_auroc"][0]
    beaten = int(report["beaten"].fill_null(False).sum())
    beaten_low = int(report["beaten_low"].fill_null(False).sum())
    scored = int(report["auroc"].is_not_null().sum())
    lines = [f"# One declared detector ({protocol} protocol, test half)", "",
             f"Declared detector: **`{name}`**, chosen on the validation half alone (highest "
             f"mean AUROC over the categories, {validation_mean:.3f}); reported once on the "
             f"test half. Above the target in **{beaten} of {scored}** categories (point "
             f"estimate), {beaten_low} of {scored} with the interval's lower bound above it.",
             "",
             "| category | AUROC [95 % CI] | AUPR [95 % CI] | AUPR base rate | paper best | "
             "published best | target | beaten | best on test (picked on test) |",
             "|---|---:|---:|---:|---:|---:|---:|:---:|---|"]
    for row in report.iter_rows(named=True):
        road, hazard = category_label(row["category"])
        if row["auroc"] is None:
            lines.append(f"| {road}: {hazard} | - | - | - | - | - | - | - | - |")
            continue
        auroc = f"{row['auroc']:.3f} [{row['auroc_low']:.3f}, {row['auroc_high']:.3f}]"
        if row["inverted"]:
            auroc = f"*{auroc}*"
        verdict = "yes" if row["beaten"] else "no"
        if row["beaten_low"]:
            verdict = "**yes**"
        best = ("-" if row["best_on_test"] is None else
                f"{row['best_on_test']:.3f} `{row['best_on_test_candidate']}`")
        lines.append(
            f"| {road}: {hazard} | {auroc} | {row['aupr']:.3f} [{row['aupr_low']:.3f}, "
            f"{row['aupr_high']:.3f}] | {row['aupr_base_rate']:.3f} | {_num(row['paper_best'])} | "
            f"{_num(row['published_best'])} | {_num(row['target'])} | {verdict} | {best} |")
    lines += ["", "Target: the higher of the paper's best (Table III, random split) and the "
              "published variant's best on this release, per column. beaten: the test AUROC is "
              "above the target (**yes**: its interval's lower bound is too). Intervals: "
              "scenario-level bootstrap of the test half; *italic*: AUROC below 0.5.", "",
              "## The split", "",
              "| half | expert blocks | expert frames | abnormal scenarios | abnormal frames |",
              "|---|---:|---:|---:|---:|"]
    lines += [f"| {r['half']} | {r['expert_blocks']} | {r['expert_frames']} | "
              f"{r['abnormal_scenarios']} | {r['abnormal_frames']} |"
              for r in summary.iter_rows(named=True)]
    lines += ["", f"## Validation ranking (first {top} of {len(choice.ranking)} candidates)", "",
              "| candidate | mean AUROC | " + " | ".join(
                  ": ".join(category_label(c)) for c in CATEGORY_NAMES) + " |",
              "|---|---:|" + "---:|" * len(CATEGORY_NAMES)]
    for row in choice.ranking.head(top).iter_rows(named=True):
        lines.append(f"| `{row['candidate']}` | {_num(row['mean_auroc'])} | "
                     + " | ".join(_num(row[c]) for c in CATEGORY_NAMES) + " |")
    return "\n".join(lines) + "\n"


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def report_png(report: pl.DataFrame, title: str) -> bytes:
    """Per category: the declared detector's test AUROC with its interval, the target, the
    paper's best and the best picked on test."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 4.8))
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    rows = [r for r in report.iter_rows(named=True) if r["auroc"] is not None]
    x = np.arange(len(rows))
    auroc = np.array([r["auroc"] for r in rows])
    low = np.array([r["auroc_low"] for r in rows])
    high = np.array([r["auroc_high"] for r in rows])
    axis.errorbar(x, auroc, yerr=[auroc - low, high - auroc], fmt="o", color="C0", capsize=4,
                  label="declared detector, test half (95 % CI)")
    markers = (("target", "_", "C3", "target"),
               ("paper_best", "x", "C1", "paper's best (Table III)"),
               ("best_on_test", "^", "0.5", "best per column, picked on test"))
    for key, marker, colour, label in markers:
        values = [r[key] for r in rows]
        keep = [i for i, v in enumerate(values) if v is not None]
        axis.scatter(x[keep], [values[i] for i in keep], marker=marker, s=160 if marker == "_"
                     else 40, color=colour, label=label, zorder=3)
    labels = []
    for r in rows:
        road, hazard = category_label(r["category"])
        labels.append("\n".join([road, *textwrap.wrap(hazard, 14)]))
    axis.set_xticks(x, labels, fontsize=8)
    axis.set_ylabel("AUROC")
    axis.set_ylim(0.3, 1.0)
    axis.axhline(0.5, color="0.7", linewidth=0.8)
    axis.grid(alpha=0.3, axis="y")
    axis.legend(fontsize=8, loc="lower left")
    axis.set_title(title, fontsize=10)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def _require_classes(scores: pl.DataFrame, half: str) -> None:
    missing = [c for c in ("scenario", "is_expert", *CATEGORY_NAMES) if c not in scores.columns]
    if missing:
        raise ValueError(f"{half} scores lack columns {missing}")
    expert = scores["is_expert"]
    if not expert.any() or expert.all():
        raise ValueError(f"the {half} half needs expert and abnormal frames: it holds "
                         f"{int(expert.sum())} expert and {int((~expert).sum())} abnormal "
                         f"frames")
