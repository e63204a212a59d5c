"""PNG figures (matplotlib Agg, no pyplot state): ROC curves per category, training curves."""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import matplotlib
import numpy as np
import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from sklearn.metrics import roc_curve

from r3_ops.learning.metrics import ALL_ABNORMAL, METRIC_COLUMNS, category_label, score_column_names

if TYPE_CHECKING:
    from r3_ops.learning.models import ModelSet


def _png(figure: Figure) -> bytes:
    FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def roc_png(scores: pl.DataFrame) -> bytes:
    """ROC curves of every score column, one panel per category plus "all abnormal" (3 x 3 grid).

    Negatives: expert frames; positives: the category's abnormal frames (as the metric table).
    """
    columns = score_column_names(scores)
    if not columns:
        raise ValueError("roc_png: scores table has no score columns named '<score>_<n>f'")
    expert = scores["is_expert"].to_numpy()
    figure = Figure(figsize=(15, 14))
    axes = figure.subplots(3, 3, sharex=True, sharey=True).ravel()
    palette = matplotlib.colormaps["tab20"]
    colours = [palette(i % 20) for i in range(len(columns))]
    for axis, name in zip(axes, METRIC_COLUMNS):
        positive = ~expert if name == ALL_ABNORMAL else scores[name].to_numpy() & ~expert
        road, hazard = category_label(name)
        axis.set_title(f"{road}: {hazard} ({int(positive.sum())} vs {int(expert.sum())})", fontsize=10)
        axis.plot([0, 1], [0, 1], color="0.7", linewidth=0.8, linestyle=":")
        if positive.any() and expert.any():
            keep = positive | expert
            for column, colour in zip(columns, colours):
                false_positive, true_positive, _ = roc_curve(positive[keep], scores[column].to_numpy()[keep])
                style = "-" if column.endswith("_5f") else "--"
                axis.plot(false_positive, true_positive, style, color=colour, linewidth=1.0, label=column)
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1)
        axis.grid(alpha=0.3)
    for axis in axes[6:]:
        axis.set_xlabel("false positive rate (expert)")
    for axis in axes[::3]:
        axis.set_ylabel("true positive rate (abnormal)")
    handles, labels = max((a.get_legend_handles_labels() for a in axes), key=lambda h: len(h[0]))
    figure.legend(handles, labels, loc="lower center", ncol=5, fontsize=9)
    figure.tight_layout(rect=(0, 0.07, 1, 1))
    return _png(figure)


def training_curves_png(models: ModelSet) -> bytes:
    """Mean training loss per epoch of every network (MDN, VAE, ensemble; 1 and 5 frames)."""
    curves = models.training_curves
    if not curves:
        raise ValueError("training_curves_png: the model set has no training curves")
    kinds = sorted({name.rsplit("_", 1)[0] for name in curves})
    figure = Figure(figsize=(5 * len(kinds), 4))
    axes = np.atleast_1d(figure.subplots(1, len(kinds)))
    for axis, kind in zip(axes, kinds):
        for name in sorted(n for n in curves if n.rsplit("_", 1)[0] == kind):
            epochs = np.arange(1, len(curves[name]) + 1)
            seconds = models.training_seconds.get(name)
            label = name if seconds is None else f"{name} ({seconds:.0f} s)"
            axis.plot(epochs, curves[name], label=label)
        axis.set_title(f"{kind} ({models.protocol} protocol)")
        axis.set_xlabel("epoch")
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
        axis.set_ylabel("mean training loss")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=9)
    figure.tight_layout()
    return _png(figure)
