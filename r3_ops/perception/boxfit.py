"""Box fitting by gradient descent on REFERENCE §5's loss (issue 4 step 5).

For a cluster's bird's-eye-view hull, the box (centre cx, cy, heading yaw, length l, width w)
minimises

    L = a_w (w - w_g)^2 + a_l (l - l_g)^2 + (a_p / N) sum_i d_box(p_i)^2
        + a_cvh (d_cvh(O) - d_box(O))^2

- ``p_i``: the N *valid* hull vertices. A vertex is valid when it is seen from the ego origin
  ``O``: at least one of its two hull edges faces ``O``. A vertex whose both edges face away is
  seen through the hull's interior (the far side of the object, occluded) and is left out.
- ``d_box(p)``: unsigned distance from ``p`` to the box *outline* (inside points count too: the
  hull's visible vertices should lie on the box's faces). ``d_cvh(O)``: distance from the origin
  to the hull; the last term keeps the box's near face on the hull's visible face.
- ``w_g``, ``l_g``: the expected size, the observed size completed with vehicle priors: the
  minimum-area rectangle of the hull gives the observed extents; each is raised to at least
  ``expected_length_m`` / ``expected_width_m``. A thin hull (one face seen, "I shape") shorter
  than ``max_face_width_m`` is taken as a front or rear face (its extent is the width, the length
  is the prior); a longer one is a side. When both seen faces are shorter than
  ``max_face_width_m``, the length is put along the more radial axis (the hidden part of a
  vehicle extends away from the sensor).

Initialisation: among the bounding rectangles aligned with the hull's edges (rotating calipers),
the one whose outline is closest to the valid vertices (an L-shape criterion; the minimum-area
rectangle would align an L-shaped hull with its hypotenuse), grown to the expected size away from
the origin (an occluded vehicle extends behind what is seen).

Optimiser: gradient descent with an analytic gradient, the heading step scaled by the squared
half-size (so that all five steps are in metres at the box corners) and an adaptive step: a step
that would raise the loss is rejected and halves the step size, an accepted one grows it by 1.25.
The accepted losses therefore never increase. All clusters of a frame run in one compiled batch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from r3_ops.perception.gjk import _polygon_distance
from r3_ops.config.perception import BoxFitConfig


class BoxFit(NamedTuple):
    """Fitted boxes of K clusters, (K,) arrays; headings in [-pi/2, pi/2), length >= width."""

    cx: np.ndarray
    cy: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    loss: np.ndarray
    """Final loss L."""
    iterations: np.ndarray
    """Gradient steps taken (accepted and rejected)."""
    rms_m: np.ndarray
    """Root mean square distance of the valid hull vertices to the box outline, m (fit quality)."""
    valid_count: np.ndarray
    """N, the number of valid (visible) hull vertices."""


@njit(cache=True)
def _valid_vertices(hx, hy, ox, oy):
    n = hx.size
    valid = np.ones(n, np.bool_)
    if n <= 2:
        return valid
    front = np.empty(n, np.bool_)
    inside = True
    for i in range(n):
        j = (i + 1) % n
        ex = hx[j] - hx[i]
        ey = hy[j] - hy[i]
        # counter-clockwise hull: outward normal (ey, -ex)
        f = ey * (ox - hx[i]) - ex * (oy - hy[i])
        front[i] = f > 0.0
        if f > 0.0:
            inside = False
    if inside:
        return valid
    for i in range(n):
        valid[i] = front[i] or front[(i - 1) % n]
    return valid


@njit(cache=True)
def _outline_distance(px, py, cx, cy, c, s, hl, hw):
    """Distance to the rectangle outline and its gradient w.r.t. (cx, cy, yaw, hl, hw)."""
    dx = px - cx
    dy = py - cy
    qx = c * dx + s * dy
    qy = -s * dx + c * dy
    sx = 1.0 if qx >= 0 else -1.0
    sy = 1.0 if qy >= 0 else -1.0
    ex = abs(qx) - hl
    ey = abs(qy) - hw
    if ex > 0.0 or ey > 0.0:
        mx = max(ex, 0.0)
        my = max(ey, 0.0)
        d = math.sqrt(mx * mx + my * my)
        if d <= 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        gqx = sx * mx / d
        gqy = sy * my / d
        ghl = -mx / d
        ghw = -my / d
    elif -ex < -ey:
        d = -ex
        gqx = -sx
        gqy = 0.0
        ghl = 1.0
        ghw = 0.0
    else:
        d = -ey
        gqx = 0.0
        gqy = -sy
        ghl = 0.0
        ghw = 1.0
    # dq/dcx = (-c, s), dq/dcy = (-s, -c), dq/dyaw = (qy, -qx)
    gcx = -c * gqx + s * gqy
    gcy = -s * gqx - c * gqy
    gyaw = qy * gqx - qx * gqy
    return d, gcx, gcy, gyaw, ghl, ghw


@njit(cache=True)
def _loss(p, vx, vy, lg, wg, dcvh, ox, oy, weights, grad):
    """Loss at p = (cx, cy, yaw, l, w); writes the gradient into ``grad``."""
    a_w, a_l, a_p, a_cvh = weights[0], weights[1], weights[2], weights[3]
    cx, cy, yaw, ln, wd = p[0], p[1], p[2], p[3], p[4]
    c = math.cos(yaw)
    s = math.sin(yaw)
    hl = 0.5 * ln
    hw = 0.5 * wd
    loss = a_w * (wd - wg) ** 2 + a_l * (ln - lg) ** 2
    grad[:] = 0.0
    grad[3] = 2.0 * a_l * (ln - lg)
    grad[4] = 2.0 * a_w * (wd - wg)
    n = vx.size
    if n > 0:
        k = a_p / n
        for i in range(n):
            d, g0, g1, g2, g3, g4 = _outline_distance(vx[i], vy[i], cx, cy, c, s, hl, hw)
            loss += k * d * d
            f = 2.0 * k * d
            grad[0] += f * g0
            grad[1] += f * g1
            grad[2] += f * g2
            grad[3] += f * g3 * 0.5
            grad[4] += f * g4 * 0.5
    d, g0, g1, g2, g3, g4 = _outline_distance(ox, oy, cx, cy, c, s, hl, hw)
    r = dcvh - d
    loss += a_cvh * r * r
    f = -2.0 * a_cvh * r
    grad[0] += f * g0
    grad[1] += f * g1
    grad[2] += f * g2
    grad[3] += f * g3 * 0.5
    grad[4] += f * g4 * 0.5
    return loss


@njit(cache=True)
def _l_shape_rectangle(hx, hy, valid, ox, oy, n_angles):
    """(cx, cy, yaw, extent along yaw, extent across) of the hull's best-fitting bounding rectangle.

    Candidates are the bounding rectangles aligned with each hull edge (rotating calipers) and
    with ``n_angles`` headings evenly spaced over 90 degrees; the
    chosen one has the smallest mean squared distance of the valid vertices to its outline (the
    L-shape criterion: the seen faces lie on two sides), ties broken by area. The plain minimum
    area rectangle would align an L-shaped hull with its hypotenuse.
    """
    n = hx.size
    if n == 1:
        return hx[0], hy[0], math.atan2(hy[0] - oy, hx[0] - ox) + 0.5 * math.pi, 0.0, 0.0
    best = np.inf
    best_area = np.inf
    out = (hx.mean(), hy.mean(), 0.0, 0.0, 0.0)
    edges = n if n > 2 else 1
    for e in range(edges + n_angles):
        if e < edges:
            j = (e + 1) % n
            ex = hx[j] - hx[e]
            ey = hy[j] - hy[e]
        else:
            ex = math.cos(0.5 * math.pi * (e - edges) / n_angles)
            ey = math.sin(0.5 * math.pi * (e - edges) / n_angles)
        norm = math.sqrt(ex * ex + ey * ey)
        if norm <= 0.0:
            continue
        ux = ex / norm
        uy = ey / norm
        a_lo = np.inf
        a_hi = -np.inf
        b_lo = np.inf
        b_hi = -np.inf
        for i in range(n):
            a = hx[i] * ux + hy[i] * uy
            b = -hx[i] * uy + hy[i] * ux
            a_lo = min(a_lo, a)
            a_hi = max(a_hi, a)
            b_lo = min(b_lo, b)
            b_hi = max(b_hi, b)
        residual = 0.0
        for i in range(n):
            if valid[i]:
                a = hx[i] * ux + hy[i] * uy
                b = -hx[i] * uy + hy[i] * ux
                d = min(min(a - a_lo, a_hi - a), min(b - b_lo, b_hi - b))
                residual += d * d
        area = (a_hi - a_lo) * (b_hi - b_lo)
        if residual < best - 1e-12 or (residual <= best + 1e-12 and area < best_area):
            best = residual
            best_area = area
            am = 0.5 * (a_lo + a_hi)
            bm = 0.5 * (b_lo + b_hi)
            out = (am * ux - bm * uy, am * uy + bm * ux, math.atan2(uy, ux), a_hi - a_lo, b_hi - b_lo)
    return out


@njit(cache=True)
def _initial_box(hx, hy, valid, ox, oy, exp_l, exp_w, max_face, thin):
    """Initial (cx, cy, yaw, l, w); l and w are the expected size (l_g, w_g)."""
    cx, cy, yaw, ea, eb = _l_shape_rectangle(hx, hy, valid, ox, oy, 90)
    if eb > ea:  # put the longer extent along yaw
        yaw += 0.5 * math.pi
        ea, eb = eb, ea
    c = math.cos(yaw)
    s = math.sin(yaw)
    tx = cx - ox
    ty = cy - oy
    if eb >= thin and ea < max_face and abs(tx * c + ty * s) < abs(-tx * s + ty * c):
        # two short faces: the hidden length runs away from the origin (the more radial axis)
        yaw += 0.5 * math.pi
        c, s = -s, c
        ea, eb = eb, ea
    if eb < thin and ea < max_face:
        # one short face seen: it is a width face; the length runs away from the origin
        yaw += 0.5 * math.pi
        c, s = -s, c
        lg = exp_l
        wg = max(ea, exp_w)
        obs_l, obs_w = eb, ea
    else:
        lg = max(ea, exp_l)
        wg = max(eb, exp_w)
        obs_l, obs_w = ea, eb
    # grow towards the far side of each axis
    along = 1.0 if tx * c + ty * s >= 0 else -1.0
    across = 1.0 if -tx * s + ty * c >= 0 else -1.0
    gl = 0.5 * (lg - obs_l) * along
    gw = 0.5 * (wg - obs_w) * across
    cx += gl * c - gw * s
    cy += gl * s + gw * c
    return cx, cy, yaw, lg, wg


@njit(cache=True)
def _fit_kernel(start, xy, ox, oy, weights, exp_l, exp_w, max_face, thin,
                step0, min_step, tol, max_iter, history):
    k = start.size - 1
    out = np.empty((k, 5))
    loss_out = np.empty(k)
    iters = np.zeros(k, np.int64)
    rms = np.empty(k)
    nvalid = np.empty(k, np.int64)
    grad = np.empty(5)
    gtrial = np.empty(5)
    origin = np.empty((1, 2))
    origin[0, 0] = ox
    origin[0, 1] = oy
    keep_history = history.shape[0] == k
    for j in range(k):
        hx = xy[start[j]: start[j + 1], 0].copy()
        hy = xy[start[j]: start[j + 1], 1].copy()
        valid = _valid_vertices(hx, hy, ox, oy)
        vx = hx[valid]
        vy = hy[valid]
        nvalid[j] = vx.size
        dcvh = _polygon_distance(xy[start[j]: start[j + 1]], origin)
        cx, cy, yaw, lg, wg = _initial_box(hx, hy, valid, ox, oy, exp_l, exp_w, max_face, thin)
        p = np.array([cx, cy, yaw, lg, wg])
        scale = 1.0 / max(0.25 * max(lg, wg) ** 2, 0.25)
        loss = _loss(p, vx, vy, lg, wg, dcvh, ox, oy, weights, grad)
        if keep_history:
            history[j, 0] = loss
        step = step0
        it = 0
        trial = np.empty(5)
        while it < max_iter:
            it += 1
            for q in range(5):
                trial[q] = p[q] - step * grad[q] * (scale if q == 2 else 1.0)
            trial[3] = max(trial[3], 0.1)
            trial[4] = max(trial[4], 0.1)
            new = _loss(trial, vx, vy, lg, wg, dcvh, ox, oy, weights, gtrial)
            if new < loss:
                decrease = loss - new
                p[:] = trial
                grad[:] = gtrial
                loss = new
                step *= 1.25
                if keep_history:
                    history[j, it] = loss
                if decrease < tol:
                    break
            else:
                step *= 0.5
                if keep_history:
                    history[j, it] = loss
                if step < min_step:
                    break
        if keep_history:
            for t in range(it + 1, history.shape[1]):
                history[j, t] = np.nan
        c = math.cos(p[2])
        s = math.sin(p[2])
        acc = 0.0
        for i in range(vx.size):
            d = _outline_distance(vx[i], vy[i], p[0], p[1], c, s, 0.5 * p[3], 0.5 * p[4])[0]
            acc += d * d
        rms[j] = math.sqrt(acc / vx.size) if vx.size else 0.0
        yaw = p[2]
        ln = p[3]
        wd = p[4]
        if wd > ln:
            ln, wd = wd, ln
            yaw += 0.5 * math.pi
        yaw = (yaw + 0.5 * math.pi) % math.pi - 0.5 * math.pi
        out[j, 0] = p[0]
        out[j, 1] = p[1]
        out[j, 2] = yaw
        out[j, 3] = ln
        out[j, 4] = wd
        loss_out[j] = loss
        iters[j] = it
    return out, loss_out, iters, rms, nvalid


def fit_boxes(start: np.ndarray, xy: np.ndarray, config: BoxFitConfig,
              origin: tuple[float, float] = (0.0, 0.0),
              history: np.ndarray | None = None) -> BoxFit:
    """Fit one box to each of the K hulls ``xy[start[k]:start[k + 1]]`` (counter-clockwise, m).

    ``origin``: the ego origin O in the hulls' frame, m. ``history``: optional (K, max_iterations
    + 1) float64 array receiving the loss before the first step and after every step (NaN after
    the last), for inspecting convergence.
    """
    start = np.ascontiguousarray(start, dtype=np.int64)
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    k = start.size - 1
    if history is None:
        history = np.empty((0, 0))
    elif history.shape != (k, config.max_iterations + 1):
        raise ValueError(f"fit_boxes: history must have shape {(k, config.max_iterations + 1)}, "
                         f"got {history.shape}")
    if k and np.any(np.diff(start) < 1):
        raise ValueError("fit_boxes: every hull needs at least one vertex")
    weights = np.array([config.weight_width, config.weight_length, config.weight_points,
                        config.weight_hull])
    box, loss, iters, rms, nvalid = _fit_kernel(
        start, xy, float(origin[0]), float(origin[1]), weights, config.expected_length_m,
        config.expected_width_m, config.max_face_width_m, config.thin_m, config.initial_step_m,
        config.min_step_m, config.tolerance, int(config.max_iterations), history)
    return BoxFit(box[:, 0], box[:, 1], box[:, 2], box[:, 3], box[:, 4], loss, iters, rms, nvalid)
