"""The paper comparison as text and picture: per Table III cell the paper's value, ours and the
difference (issue 14), from :func:`r3_ops.learning.published.paper_comparison` tables."""

from __future__ import annotations

import io

import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from r3_ops.learning.metrics import category_label


def comparison_markdown(comparison: pl.DataFrame, summary: dict[str, float],
                        title: str = "") -> str:
    """A Markdown pipe table, one row per cell, then the mean and max absolute differences."""
    lines = [f"{title}\n" if title else "",
             f"Mean |dAUROC| **{summary['mean_abs_d_auroc']:.3f}** (max "
             f"{summary['max_abs_d_auroc']:.3f}), mean |dAUPR| **{summary['mean_abs_d_aupr']:.3f}** "
             f"(max {summary['max_abs_d_aupr']:.3f}) over {summary['cells']} cells; d = ours - "
             f"paper.", "",
             "| score | frames | category | paper AUROC | AUROC | dAUROC | paper AUPR | AUPR | dAUPR |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for row in comparison.iter_rows(named=True):
        road, hazard = category_label(row["category"])
        cells = [_number(row[c], sign=c.startswith("d_")) for c in
                 ("paper_auroc", "auroc", "d_auroc", "paper_aupr", "aupr", "d_aupr")]
        lines.append(f"| {row['score']} | {row['frames']} | {road}: {hazard} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines).lstrip("\n") + "\n"


def _number(value: float | None, sign: bool = False) -> str:
    if value is None:
        return "-"
    return f"{value:+.3f}" if sign else f"{value:.3f}"


def comparison_png(comparison: pl.DataFrame, title: str = "") -> bytes:
    """Ours against the paper's value, AUROC and AUPR panels, one marker per cell, the diagonal
    and a +-0.05 band."""
    figure = Figure(figsize=(11, 5.2))
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2)
    markers = {1: "o", 5: "s"}
    scores = comparison["score"].unique(maintain_order=True).to_list()
    colours = {s: f"C{i}" for i, s in enumerate(scores)}
    for axis, metric in zip(axes, ("auroc", "aupr")):
        axis.plot([0, 1], [0, 1], color="0.5", linewidth=0.8)
        axis.fill_between([0, 1], [-0.05, 0.95], [0.05, 1.05], color="0.85", alpha=0.6,
                          label="within 0.05")
        for score in scores:
            for frames, marker in markers.items():
                part = comparison.filter((pl.col("score") == score) & (pl.col("frames") == frames)
                                         & pl.col(metric).is_not_null())
                if len(part):
                    axis.scatter(part[f"paper_{metric}"], part[metric], marker=marker, s=28,
                                 color=colours[score], label=f"{score} {frames}f")
        mean = comparison[f"d_{metric}"].abs().mean()
        axis.set_title(f"{metric.upper()}: mean |d| {mean:.3f}")
        axis.set_xlabel(f"paper {metric.upper()} (Table III)")
        axis.set_ylabel(f"ours {metric.upper()}")
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1)
        axis.grid(alpha=0.3)
    axes[1].legend(fontsize=8, loc="lower right")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()
