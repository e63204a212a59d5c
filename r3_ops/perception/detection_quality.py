"""Detection quality against simulator ground truth (issue 4, asset ``logs/detection_quality``).

**Which ground truth counts.** ``GROUND_TRUTH`` rows of a vehicle class
(:data:`~r3_ops.core.categories.VEHICLE_CLASSES`) are what the detector must find; rows of the
other classes (pedestrians, cyclists, street furniture, walls, poles, trees:
:data:`~r3_ops.core.categories.NON_VEHICLE_CLASSES`) are never matched, they only name what a
false positive sits on. Parked cars count as vehicles (``count_parked``, default True): a single-frame detector sees a
parked car exactly as a stopped one, and the tracker, not the detector, tells them apart; leaving
them out would score every correct parked-car detection as a false positive. A vehicle is
*evaluated* when at least ``min_returns`` points of the frame's cloud lie inside its box (grown by
``box_margin_m``, from ``clearance_m`` above its bottom so that road returns do not count) and its centre range is inside the range bins; the others (occluded, too far,
parked when not counted) are *ignored*: a detection matched to an ignored vehicle is neither a
true nor a false positive.

**Matching** (per frame, one-to-one, Hungarian on the pair score; two matchings, reported
separately), each detection against the truth at its ``capture_dt_s`` (the truth boxes, stamped at
the frame time, moved on along their headings at their speeds; a parked car stays where it is):
bird's-eye-view IoU of the rotated boxes (shapely) at least ``iou_threshold``;
centre distance at most ``centre_threshold_m``. True positives and false negatives fall in the
range bin of the ground-truth centre, false positives in that of the detection's centre
(detections outside every bin are dropped). Errors of true positives: heading modulo 180 degrees
(a box's heading is 180-degree ambiguous), absolute length and width differences, centre distance.

**Per class** (column ``object_class``): true positives and misses count under the vehicle's
class; a false positive under the class of the ground-truth box its centre lies in (grown by
``box_margin_m``; vehicles first), else ``unlabelled`` (ground, buildings, unlabelled clutter).
Summing over ``object_class`` gives the totals.

:func:`detection_counts` returns raw counts and error sums, so that the counts of several
partitions can be added before :func:`summarize_quality` turns them into rates and means.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Sequence

import numpy as np
import polars as pl
import pyarrow as pa
import shapely
from numba import njit
from scipy.optimize import linear_sum_assignment

from r3_ops.core.categories import NON_VEHICLE_CLASSES, VEHICLE_CLASSES
from r3_ops.core.tables import frame_starts, sorted_by_frame, sum_by
from r3_ops.config.perception import QualityConfig

COUNT_COLUMNS: tuple[str, ...] = ("tp", "fp", "fn", "heading_error_sum_rad", "length_error_sum_m",
                                  "width_error_sum_m", "centre_error_sum_m")
"""Additive columns of :func:`detection_counts`."""

MATCHINGS: tuple[str, ...] = ("iou", "centre")

OBJECT_CLASSES: tuple[str, ...] = (*VEHICLE_CLASSES, *NON_VEHICLE_CLASSES, "unlabelled")
"""Values of the ``object_class`` column of :func:`detection_counts`."""

DETECTION_BOX: tuple[str, ...] = ("cx", "cy", "yaw", "length", "width")
"""OBJECT_LISTS columns of a box, in the order :func:`count_frame` takes them."""
TRUTH_BOX: tuple[str, ...] = ("x", "y", "theta", "l", "w")
"""GROUND_TRUTH columns of a box, in the same order."""


def _frame(table) -> pl.DataFrame:
    if isinstance(table, pl.DataFrame):
        return table
    if isinstance(table, pa.Table):
        return pl.from_arrow(table)
    return pl.DataFrame(table)


@njit(cache=True)
def _returns_in_boxes(pt_start, px, py, pz, box_frame, bx, by, bz, byaw, bl, bw, bh, margin, clearance):
    out = np.zeros(bx.size, np.int64)
    for g in range(bx.size):
        f = box_frame[g]
        c = np.cos(byaw[g])
        s = np.sin(byaw[g])
        hl = bl[g] / 2 + margin
        hw = bw[g] / 2 + margin
        top = bh[g] / 2 + margin
        bottom = -bh[g] / 2 + clearance
        n = 0
        for i in range(pt_start[f], pt_start[f + 1]):
            dz = pz[i] - bz[g]
            if dz > top or dz < bottom:
                continue
            dx = px[i] - bx[g]
            dy = py[i] - by[g]
            if abs(c * dx + s * dy) <= hl and abs(-s * dx + c * dy) <= hw:
                n += 1
        out[g] = n
    return out


def returns_in_boxes(ground_truth, point_clouds, margin_m: float = 0.1,
                     clearance_m: float = 0.2) -> np.ndarray:
    """Number of points of the same scenario and frame inside each ground-truth box (grown by
    ``margin_m`` sideways and at the top, from ``clearance_m`` above its bottom), in the row
    order of ``ground_truth``."""
    gt = _frame(ground_truth)
    if gt.height == 0:
        return np.zeros(0, np.int64)
    pts = sorted_by_frame(_frame(point_clouds).select("scenario", "frame", "x", "y", "z"))
    pt_start = frame_starts(pts)
    runs = pl.DataFrame({"scenario": pts["scenario"].gather(pt_start[:-1]),
                         "frame": pts["frame"].gather(pt_start[:-1])}).with_row_index("run")
    # a box of a frame without points gets the empty run appended at the end
    gt_run = gt.select("scenario", "frame").join(runs, on=["scenario", "frame"], how="left",
                                                 maintain_order="left")["run"] \
        .fill_null(runs.height).to_numpy().astype(np.int64)
    pt_start = np.append(pt_start, pt_start[-1])
    col = lambda f, c: f[c].to_numpy().astype(np.float64)  # noqa: E731
    return _returns_in_boxes(pt_start, col(pts, "x"), col(pts, "y"), col(pts, "z"),
                             gt_run, col(gt, "x"), col(gt, "y"), col(gt, "z"),
                             col(gt, "theta"), col(gt, "l"), col(gt, "w"), col(gt, "h"),
                             float(margin_m), float(clearance_m))


def box_polygons(cx, cy, yaw, length, width) -> np.ndarray:
    """Shapely polygons of rotated bird's-eye-view boxes (arrays of equal length)."""
    cx, cy, yaw, length, width = (np.asarray(a, dtype=np.float64) for a in (cx, cy, yaw, length, width))
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx = corners[None, :, 0] * length[:, None]
    ly = corners[None, :, 1] * width[:, None]
    x = cx[:, None] + c[:, None] * lx - s[:, None] * ly
    y = cy[:, None] + s[:, None] * lx + c[:, None] * ly
    return shapely.polygons(np.stack([x, y], axis=-1))


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of two arrays of shapely polygons."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    inter = shapely.area(shapely.intersection(a[:, None], b[None, :]))
    union = shapely.area(a)[:, None] + shapely.area(b)[None, :] - inter
    return inter / np.maximum(union, 1e-12)


def range_bin(r: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Index of the range bin (``edges`` in m) of each range ``r`` (m); -1 outside every bin."""
    idx = np.searchsorted(edges, r, side="right") - 1
    idx[(r < edges[0]) | (r >= edges[-1])] = -1
    return idx


def _match(score: np.ndarray, ok: np.ndarray, maximise: bool) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching over the admissible pairs ``ok``; returns matched (det, gt) indices."""
    if score.size == 0 or not ok.any():
        return np.empty(0, np.int64), np.empty(0, np.int64)
    big = 1e6
    cost = np.where(ok, -score if maximise else score, big)
    rows, cols = linear_sum_assignment(cost)
    keep = ok[rows, cols]
    return rows[keep], cols[keep]


def count_frame(tables: dict[str, np.ndarray], det: Sequence[np.ndarray], gt: Sequence[np.ndarray],
                evaluated: np.ndarray, edges: np.ndarray, config: QualityConfig,
                gt_class: np.ndarray | None = None, det_class: np.ndarray | None = None,
                capture: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Add one frame's counts and error sums to ``tables`` (matching -> (bins, COUNT_COLUMNS)).

    ``det`` and ``gt`` are the boxes as ``(x, y, yaw, length, width)`` arrays (m, rad) in the
    sensor frame; ``evaluated`` marks the ground-truth boxes that count (see the module
    docstring). With ``gt_class`` and ``det_class`` (per box, a row index: the class a truth box's
    true positive or miss, and a detection's false positive, counts under) the tables are
    (classes, bins, COUNT_COLUMNS). ``capture``: each detection's capture time (s after the frame
    time) and each truth box's speed over ground (m/s); detection ``i`` is then compared with the
    truth boxes moved on along their headings to its capture time (a moving vehicle's box is where
    it was when its points were seen; range bins stay those of the frame time). Returns, per
    matching, the indices of the unmatched detections inside a range bin: the false positives just
    counted.
    """
    dx, dy, dyaw, dlength, dwidth = (np.asarray(a, dtype=np.float64) for a in det)
    gx, gy, gyaw, glength, gwidth = (np.asarray(a, dtype=np.float64) for a in gt)
    d_bin, g_bin = range_bin(np.hypot(dx, dy), edges), range_bin(np.hypot(gx, gy), edges)
    g_row = np.zeros(gx.size, np.int64) if gt_class is None else np.asarray(gt_class, np.int64)
    d_row = np.zeros(dx.size, np.int64) if det_class is None else np.asarray(det_class, np.int64)
    if dx.size and gx.size and capture is not None and np.any(capture[0]) and np.any(capture[1]):
        step = np.outer(np.asarray(capture[0], np.float64), np.asarray(capture[1], np.float64))
        px, py = gx[None, :] + step * np.cos(gyaw)[None, :], gy[None, :] + step * np.sin(gyaw)[None, :]
        shape = px.shape
        moved = box_polygons(px.ravel(), py.ravel(), *(np.broadcast_to(a, shape).ravel()
                                                        for a in (gyaw, glength, gwidth))).reshape(shape)
        polygons = box_polygons(dx, dy, dyaw, dlength, dwidth)[:, None]
        inter = shapely.area(shapely.intersection(polygons, moved))
        iou = inter / np.maximum(shapely.area(polygons) + shapely.area(moved) - inter, 1e-12)
        dist = np.hypot(dx[:, None] - px, dy[:, None] - py)
    elif dx.size and gx.size:
        iou = bev_iou(box_polygons(dx, dy, dyaw, dlength, dwidth),
                      box_polygons(gx, gy, gyaw, glength, gwidth))
        dist = np.hypot(dx[:, None] - gx[None, :], dy[:, None] - gy[None, :])
    else:
        iou = dist = np.zeros((dx.size, gx.size))
    false_positives = {}
    for matching in MATCHINGS:
        if matching == "iou":
            rows, cols = _match(iou, iou >= config.iou_threshold, maximise=True)
        else:
            rows, cols = _match(dist, dist <= config.centre_threshold_m, maximise=False)
        table = tables[matching] if gt_class is not None else tables[matching][None]
        det_matched = np.zeros(dx.size, bool)
        det_matched[rows] = True
        gt_matched = np.zeros(gx.size, bool)
        gt_matched[cols] = True
        tp = evaluated[cols]
        for r, c in zip(rows[tp], cols[tp]):
            cell = table[g_row[c], g_bin[c]]
            cell[0] += 1
            cell[3] += abs((dyaw[r] - gyaw[c] + np.pi / 2) % np.pi - np.pi / 2)
            cell[4] += abs(dlength[r] - glength[c])
            cell[5] += abs(dwidth[r] - gwidth[c])
            cell[6] += dist[r, c]
        unmatched = np.flatnonzero(~det_matched & (d_bin >= 0))
        for r in unmatched:
            table[d_row[r], d_bin[r], 1] += 1
        for c in np.flatnonzero(~gt_matched & evaluated):
            table[g_row[c], g_bin[c], 2] += 1
        false_positives[matching] = unmatched
    return false_positives


def box_containing(x: np.ndarray, y: np.ndarray, cx, cy, yaw, length, width,
                   margin_m: float = 0.0) -> np.ndarray:
    """Per point ``(x, y)`` (m), the index of the first bird's-eye-view box (centre, heading in
    rad, length and width in m, each grown by ``margin_m`` on every side) that contains it, in
    the boxes' order; -1 where none does. (N,) int."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    cx, cy, yaw, length, width = (np.asarray(a, dtype=np.float64) for a in (cx, cy, yaw, length, width))
    out = np.full(x.size, -1, np.int64)
    if not x.size or not cx.size:
        return out
    ex, ey = x[:, None] - cx[None, :], y[:, None] - cy[None, :]
    c, s = np.cos(yaw)[None, :], np.sin(yaw)[None, :]
    inside = ((np.abs(c * ex + s * ey) <= length / 2 + margin_m)
              & (np.abs(-s * ex + c * ey) <= width / 2 + margin_m))
    hit = inside.any(axis=1)
    out[hit] = np.argmax(inside[hit], axis=1)
    return out


def _sits_on(det: Sequence[np.ndarray], truth: pl.DataFrame | None, margin_m: float) -> np.ndarray:
    """Per detection, the :data:`OBJECT_CLASSES` row of the first truth box (grown by
    ``margin_m``) its centre lies in, in ``truth``'s order (:func:`detection_counts` puts the
    vehicles first), else ``unlabelled``."""
    unlabelled = OBJECT_CLASSES.index("unlabelled")
    if truth is None or not truth.height:
        return np.full(np.asarray(det[0]).size, unlabelled, np.int64)
    box = box_containing(det[0], det[1], *(truth[c].to_numpy() for c in TRUTH_BOX), margin_m=margin_m)
    rows = np.array([OBJECT_CLASSES.index(k) if k in OBJECT_CLASSES else unlabelled
                     for k in truth["vehicle_class"].to_list()] + [unlabelled], np.int64)
    return rows[box]  # -1: the appended unlabelled row


def detection_counts(object_lists, ground_truth, point_clouds,
                     config: QualityConfig = QualityConfig()) -> pl.DataFrame:
    """Raw TP/FP/FN counts and error sums per matching (``iou``, ``centre``) and range bin.

    ``object_lists``: OBJECT_LISTS rows; ``ground_truth``: GROUND_TRUTH rows; ``point_clouds``:
    the frames' points (POINT_CLOUDS, for the returns-per-box filter). One row per matching,
    bin (bins named like ``0-15``) and :data:`OBJECT_CLASSES` entry, columns :data:`COUNT_COLUMNS`.
    """
    det = _frame(object_lists)
    everything = _frame(ground_truth)
    is_vehicle = pl.col("vehicle_class").is_in(list(VEHICLE_CLASSES))
    gt = everything.filter(is_vehicle) if everything.height else everything
    others = everything.filter(~is_vehicle) if everything.height else everything
    edges = np.asarray(config.range_bins_m, dtype=np.float64)
    n_bins = edges.size - 1
    sums = {m: np.zeros((len(OBJECT_CLASSES), n_bins, len(COUNT_COLUMNS))) for m in MATCHINGS}
    returns = returns_in_boxes(gt, point_clouds, config.box_margin_m, config.clearance_m)
    gt = gt.with_columns(pl.Series("returns", returns, dtype=pl.Int64))
    groups = {name: {key: part for key, part in table.group_by(["scenario", "frame"])} if table.height else {}
              for name, table in (("det", det), ("gt", gt), ("all", pl.concat([gt.drop("returns"), others])
                                                                  if everything.height else everything))}
    none = np.empty(0)
    for key in sorted(set(groups["det"]) | set(groups["gt"])):  # fixed order: same float sums
        d = groups["det"].get(key)
        g = groups["gt"].get(key)
        boxes = [d[c].to_numpy() if d is not None else none for c in DETECTION_BOX]
        truth = [g[c].to_numpy() if g is not None else none for c in TRUTH_BOX]
        evaluated = np.empty(0, bool)
        classes = np.empty(0, np.int64)
        if g is not None:
            in_bins = range_bin(np.hypot(truth[0], truth[1]), edges) >= 0
            evaluated = (g["returns"].to_numpy() >= config.min_returns) & in_bins
            if not config.count_parked:
                evaluated &= ~g["parked"].to_numpy()
            classes = np.array([OBJECT_CLASSES.index(k) for k in g["vehicle_class"].to_list()], np.int64)
        capture = None
        if d is not None and g is not None and "capture_dt_s" in d.columns:
            capture = d["capture_dt_s"].to_numpy(), g["v"].to_numpy()
        count_frame(sums, boxes, truth, evaluated, edges, config, classes,
                    _sits_on(boxes, groups["all"].get(key), config.box_margin_m), capture)
    labels = [f"{edges[i]:g}-{edges[i + 1]:g}" for i in range(n_bins)]
    rows_out = []
    for matching in MATCHINGS:
        for k, object_class in enumerate(OBJECT_CLASSES):
            for b, label in enumerate(labels):
                cell = sums[matching][k, b]
                row = {"matching": matching, "range_bin": label, "object_class": object_class}
                for j, name in enumerate(COUNT_COLUMNS):
                    row[name] = int(cell[j]) if j < 3 else float(cell[j])
                rows_out.append(row)
    return pl.DataFrame(rows_out, schema={"matching": pl.String, "range_bin": pl.String,
                                          "object_class": pl.String, "tp": pl.Int64, "fp": pl.Int64,
                                          "fn": pl.Int64, **{c: pl.Float64 for c in COUNT_COLUMNS[3:]}})


def class_table(counts: pl.DataFrame, matching: str = "iou") -> pl.DataFrame:
    """Per object class of ``counts`` (one matching): vehicles evaluated, found and recall for the
    vehicle classes; detections reported as vehicles on it (false positives) for every class."""
    rows = sum_by(counts.filter(pl.col("matching") == matching), ["object_class"], COUNT_COLUMNS)
    order = {name: i for i, name in enumerate(OBJECT_CLASSES)}
    return rows.with_columns(
        vehicle=pl.col("object_class").is_in(list(VEHICLE_CLASSES)),
        evaluated=pl.col("tp") + pl.col("fn"),
        order=pl.col("object_class").replace_strict(order, default=len(order)),
    ).sort("order").select(
        "object_class", "vehicle", "evaluated", pl.col("tp").alias("found"),
        pl.when(pl.col("tp") + pl.col("fn") > 0).then(pl.col("tp") / (pl.col("tp") + pl.col("fn")))
        .otherwise(None).alias("recall"),
        pl.col("fp").alias("reported_as_vehicle"))


def summarize_quality(counts: pl.DataFrame) -> pl.DataFrame:
    """Precision, recall and mean errors per key (every non-count column, e.g. matching, range_bin,
    and partition columns a caller added), plus a range bin ``all`` summing the bins.

    Columns: the keys, tp, fp, fn, precision, recall, mean_heading_error_deg,
    mean_length_error_m, mean_width_error_m, mean_size_error_m (mean of the two),
    mean_centre_error_m. Rates are null where undefined (no detections / no vehicles).
    """
    keys = [c for c in counts.columns if c not in COUNT_COLUMNS]
    totals = sum_by(counts, keys, COUNT_COLUMNS)
    if "range_bin" in keys:
        other = [k for k in keys if k != "range_bin"]
        every = sum_by(totals, other, COUNT_COLUMNS)
        every = every.with_columns(pl.lit("all").alias("range_bin")).select(totals.columns)
        totals = pl.concat([totals, every])
    tp = pl.col("tp").cast(pl.Float64)

    def ratio(num, den):
        return pl.when(den > 0).then(num / den).otherwise(None)

    return totals.select(
        *keys, "tp", "fp", "fn",
        ratio(tp, tp + pl.col("fp")).alias("precision"),
        ratio(tp, tp + pl.col("fn")).alias("recall"),
        ratio(pl.col("heading_error_sum_rad") * (180.0 / np.pi), tp).alias("mean_heading_error_deg"),
        ratio(pl.col("length_error_sum_m"), tp).alias("mean_length_error_m"),
        ratio(pl.col("width_error_sum_m"), tp).alias("mean_width_error_m"),
        ratio((pl.col("length_error_sum_m") + pl.col("width_error_sum_m")) / 2, tp).alias("mean_size_error_m"),
        ratio(pl.col("centre_error_sum_m"), tp).alias("mean_centre_error_m"),
    )


def bev_png(points, objects, ground_truth, extent_m: float = 50.0) -> bytes:
    """Bird's-eye-view PNG of one frame: points (grey), ground truth (green), detections (red).

    ``points``: an (N, >=2) array or a table with x, y; ``objects``: OBJECT_LISTS rows or
    :func:`r3_ops.perception.detect.detect_frame`'s dict; ``ground_truth``: GROUND_TRUTH rows (parked cars
    dashed). ``extent_m``: half width of the square view around the origin.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    if isinstance(points, np.ndarray):
        xy = points[:, :2]
    else:
        p = _frame(points)
        xy = np.column_stack([p["x"].to_numpy(), p["y"].to_numpy()])
    det = _frame(objects)
    gt = _frame(ground_truth)
    fig = Figure(figsize=(8, 8), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    near = (np.abs(xy[:, 0]) < extent_m) & (np.abs(xy[:, 1]) < extent_m)
    ax.scatter(xy[near, 0], xy[near, 1], s=0.3, c="0.55", linewidths=0, rasterized=True)

    def outline(polys, color, styles):
        for poly, style in zip(polys, styles):
            x, y = np.asarray(poly.exterior.coords).T
            ax.plot(x, y, color=color, linewidth=1.2, linestyle=style)

    if gt.height:
        polys = box_polygons(gt["x"], gt["y"], gt["theta"], gt["l"], gt["w"])
        parked = gt["parked"].to_numpy() if "parked" in gt.columns else np.zeros(gt.height, bool)
        outline(polys, "tab:green", ["--" if p else "-" for p in parked])
    if det.height:
        polys = box_polygons(det["cx"], det["cy"], det["yaw"], det["length"], det["width"])
        outline(polys, "tab:red", ["-"] * det.height)
    return bev_figure_png(fig, ax, extent_m, f"{det.height} detections (red), {gt.height} "
                                             f"ground-truth vehicles (green)")


def bev_figure_png(fig, ax, extent_m: float, title: str) -> bytes:
    """Finish a bird's-eye-view figure as PNG bytes: the sensor at the origin (black
    triangle), a square view of half width ``extent_m`` (m), axis labels and ``title``."""
    ax.plot([0], [0], marker="^", color="k")
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def scenario_counts(object_lists: pl.DataFrame, ground_truth: pl.DataFrame,
                    point_chunks: Iterable[pl.DataFrame], config: QualityConfig = QualityConfig()
                    ) -> pl.DataFrame:
    """:func:`detection_counts` over many frames, summed per scenario, matching and range bin.

    ``point_chunks``: POINT_CLOUDS tables of consecutive frames of one scenario each (so a
    partition's points never sit in memory at once); the detections and truth of each chunk's
    frames are picked from ``object_lists`` and ``ground_truth``. Rows sorted by scenario,
    matching and range bin.
    """
    # each table split by scenario once, not filtered whole for every chunk
    by_scenario = [{key[0]: part for key, part in
                    table.partition_by("scenario", as_dict=True, maintain_order=True).items()}
                   for table in (object_lists, ground_truth)]
    parts = []
    for points in point_chunks:
        scenario = points["scenario"][0]
        in_chunk = pl.col("frame").is_in(points["frame"].unique().implode())
        mine = [d.get(scenario, table.head(0)).filter(in_chunk)
                for d, table in zip(by_scenario, (object_lists, ground_truth))]
        parts.append(detection_counts(*mine, points, config).with_columns(scenario=pl.lit(scenario)))
    if not parts:
        raise ValueError("detection quality: no frame has points")
    keys = ["scenario", "matching", "range_bin", "object_class"]
    return sum_by(pl.concat(parts), keys, COUNT_COLUMNS).sort(keys)


def quality_by(counts: pl.DataFrame, by: Sequence[str]) -> pl.DataFrame:
    """Precision, recall and errors of ``counts`` rows summed per group of ``by``."""
    return summarize_quality(sum_by(counts, list(by), COUNT_COLUMNS).sort(list(by)))


def preview_frame(points: pl.DataFrame, offset: int = 20) -> int:
    """The frame a bird's-eye view shows of a chunk of one scenario's frames: ``offset`` frames
    in (two seconds at 10 Hz, once tracks have formed), or the chunk's last frame."""
    return int(points["frame"].min()) + min(offset, points["frame"].n_unique() - 1)


def frame_bev_png(points: pl.DataFrame, object_lists: pl.DataFrame, ground_truth: pl.DataFrame,
                  scenario: str, frame: int) -> bytes:
    """:func:`bev_png` of one scenario's frame, picked from whole tables."""
    pick = (pl.col("scenario") == scenario) & (pl.col("frame") == frame)
    return bev_png(points.filter(pick), object_lists.filter(pick), ground_truth.filter(pick))
