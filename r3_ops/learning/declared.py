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

**Candidates** (:func:`candidates`, :class:`CandidateScores`): every score column of the scores
table and the rank fusion (the mean of the scores' normalised ranks over the frames being scored,
no labels; :func:`r3_ops.learning.uncertainty.rank_fusion`) of every two and every three of them
(``DeclaredConfig.max_fused``): the paper recommends fusing epistemic uncertainty with
reconstruction, and three let a prediction score, an uncertainty score and a density score meet.
Each is tried as it is and averaged over a trailing window of 10, 20 and 40 frames (1, 2 and 4 s;
``DeclaredConfig.windows``, :class:`r3_ops.learning.uncertainty.TrailingWindows`): a frame's
value is the mean over it and the scored frames just before it of its scenario, never a later
frame, so the detector stays one that could run on the car. The release labels whole
scenarios, and a score that is noisy from frame to frame flags more of an abnormal scenario once
averaged; the longest window is about as long as an abnormal scenario (26 scored frames at the
median).

**Choice** (:func:`choose_detector`): the candidate with the highest mean validation AUROC over
the categories that have validation positives (ties: the first in candidate order: shorter
windows, then fewer scores). **Report** (:func:`declared_report`): the chosen candidate on the
test half, with the scenario-level bootstrap intervals of :mod:`r3_ops.learning.bootstrap`,
beside the paper's best per column (Table III), the published variant's best per column on this
release, their maximum (the target) and, for context only, the best candidate per column picked
on the test half itself.
"""

from __future__ import annotations

import io
import itertools
import math
import textwrap
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from r3_ops.config.learning import BootstrapConfig, DeclaredConfig
from r3_ops.core.categories import CATEGORY_NAMES
from r3_ops.learning.metrics import category_label, score_column_names
from r3_ops.learning.uncertainty import TrailingWindows, rank_fusion

__all__ = ["DeclaredConfig", "Candidate", "CandidateScores", "Choice", "validation_halves",
           "candidates", "choose_detector", "column_targets", "declared_report", "report_markdown",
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


@dataclass(frozen=True)
class Candidate:
    """One candidate detector: the score columns it fuses (one: the score itself; more: their
    rank fusion) and the trailing window (frames; 1: none) its values are averaged over."""

    columns: tuple[str, ...]
    window: int = 1

    @property
    def name(self) -> str:
        inner = (self.columns[0] if len(self.columns) == 1
                 else f"rank_fusion({', '.join(self.columns)})")
        return inner if self.window == 1 else f"trailing_mean({inner}, {self.window} frames)"


def candidates(columns: Sequence[str], config: DeclaredConfig = DeclaredConfig()
               ) -> list[Candidate]:
    """Every combination of 1 to ``config.max_fused`` of ``columns`` (table order) at every
    window of ``config.windows``; simpler first: shorter windows, then fewer columns."""
    if not columns:
        raise ValueError("candidates: no score columns named '<score>_<n>f'")
    return [Candidate(tuple(combo), window) for window in sorted(set(config.windows))
            for k in range(1, min(config.max_fused, len(columns)) + 1)
            for combo in itertools.combinations(columns, k)]


class CandidateScores:
    """The values of candidates over the rows of one scores table (``scenario``, ``frame`` and
    the score columns): each column's normalised ranks and the rows' trailing windows are
    computed once, so thousands of candidates cost one mean and one window each."""

    def __init__(self, scores: pl.DataFrame) -> None:
        self.columns = score_column_names(scores)
        if not self.columns:
            raise ValueError("candidate scores: no score columns named '<score>_<n>f'")
        self.raw = {c: scores[c].to_numpy().astype(np.float64) for c in self.columns}
        for column, array in self.raw.items():
            if not np.isfinite(array).all():
                raise ValueError(f"candidate scores: score column {column!r} has non-finite "
                                 f"values")
        self.ranks = {c: rank_fusion(v) for c, v in self.raw.items()}
        self.windows = TrailingWindows(scores["scenario"].to_numpy(), scores["frame"].to_numpy())

    def values(self, candidate: Candidate) -> np.ndarray:
        """The candidate's score per row: the column itself or the mean of the columns'
        normalised ranks (:func:`r3_ops.learning.uncertainty.rank_fusion`), averaged over each
        row's trailing window."""
        unknown = [c for c in candidate.columns if c not in self.raw]
        if unknown:
            raise ValueError(f"candidate {candidate.name!r}: the scores lack columns {unknown}")
        if len(candidate.columns) == 1:
            fused = self.raw[candidate.columns[0]]
        else:
            fused = np.mean([self.ranks[c] for c in candidate.columns], axis=0)
        return self.windows.mean(fused, candidate.window)


def _category_aurocs(values: np.ndarray, expert: np.ndarray,
                     positives: Mapping[str, np.ndarray]) -> dict[str, float | None]:
    """AUROC per category: the share of (positive, expert) pairs the positive wins, ties
    counting a half (Mann-Whitney; equal to ``sklearn.metrics.roc_auc_score``); None without
    positives or negatives."""
    negatives = np.sort(values[expert])
    below = np.searchsorted(negatives, values, side="left")
    wins = below + 0.5 * (np.searchsorted(negatives, values, side="right") - below)
    result: dict[str, float | None] = {}
    for category, positive in positives.items():
        n_positive = int(positive.sum())
        result[category] = (float(wins[positive].sum() / (n_positive * len(negatives)))
                            if n_positive and len(negatives) else None)
    return result


def _ranking_table(scores: pl.DataFrame, config: DeclaredConfig,
                   table: CandidateScores | None = None) -> tuple[pl.DataFrame, list[Candidate]]:
    """AUROC of every candidate per category on ``scores`` (expert frames negative, the
    category's abnormal frames positive) with their mean, in candidate order; ``table``: the
    candidates' values over ``scores`` if already built."""
    if table is None:
        table = CandidateScores(scores)
    listed = candidates(table.columns, config)
    expert = scores["is_expert"].to_numpy()
    positives = {c: scores[c].to_numpy() & ~expert for c in CATEGORY_NAMES}
    rows = [{"candidate": c.name, **_category_aurocs(table.values(c), expert, positives)}
            for c in listed]
    schema = {"candidate": pl.String, **{c: pl.Float64 for c in CATEGORY_NAMES}}
    ranking = pl.DataFrame(rows, schema=schema)
    return ranking.with_columns(mean_auroc=pl.mean_horizontal(*CATEGORY_NAMES)), listed


@dataclass(frozen=True)
class Choice:
    """The declared detector: the candidate, the configuration its candidates came from, and
    the validation ranking of every candidate (``candidate``, AUROC per category,
    ``mean_auroc``; best first)."""

    candidate: Candidate
    ranking: pl.DataFrame
    config: DeclaredConfig = DeclaredConfig()

    @property
    def name(self) -> str:
        return self.candidate.name


def choose_detector(validation: pl.DataFrame, config: DeclaredConfig = DeclaredConfig()
                    ) -> Choice:
    """The candidate with the highest mean AUROC over the categories on ``validation`` (a scores
    table holding the validation half only); ties: the first in candidate order."""
    _require_classes(validation, "validation")
    table, listed = _ranking_table(validation, config)
    if table["mean_auroc"].null_count() == len(table):
        raise ValueError("choose_detector: no category has validation positives")
    ranking = table.with_row_index("order").sort(["mean_auroc", "order"],
                                                 descending=[True, False])
    chosen = listed[int(ranking["order"][0])]
    return Choice(candidate=chosen, ranking=ranking.drop("order"), config=config)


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
    column = "declared"
    candidate_values = CandidateScores(test)
    table = test.select("scenario", "partition_key", "is_expert", *CATEGORY_NAMES).with_columns(
        pl.Series(column, candidate_values.values(choice.candidate), dtype=pl.Float64))
    cells = bootstrap.bootstrap_cells(table, [column], config).drop("score_column")
    on_test, _ = _ranking_table(test, choice.config, candidate_values)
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
    axis.set_title("\n".join(textwrap.wrap(title, 110)), fontsize=10)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def _require_classes(scores: pl.DataFrame, half: str) -> None:
    missing = [c for c in ("scenario", "frame", "is_expert", *CATEGORY_NAMES)
               if c not in scores.columns]
    if missing:
        raise ValueError(f"{half} scores lack columns {missing}")
    expert = scores["is_expert"]
    if not expert.any() or expert.all():
        raise ValueError(f"the {half} half needs expert and abnormal frames: it holds "
                         f"{int(expert.sum())} expert and {int((~expert).sum())} abnormal "
                         f"frames")
