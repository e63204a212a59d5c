"""Box fitting by gradient descent on the box-fit loss of REFERENCE §5 (r3_ops.perception.boxfit)."""

from __future__ import annotations

import numpy as np
import pytest

from r3_ops.perception.boxfit import BoxFitConfig, fit_boxes
from r3_ops.perception.clustering import cluster_hulls


def scan_box(rng, cx, cy, yaw, length, width, step_deg=0.2, noise_m=0.015) -> np.ndarray:
    """Bird's-eye-view LiDAR scan of an oriented box from the origin: nearest hit per ray."""
    c, s = np.cos(yaw), np.sin(yaw)
    to_box = np.array([[c, -s], [s, c]])  # columns: box axes in the world
    corners = np.array([[length / 2, width / 2], [-length / 2, width / 2],
                        [-length / 2, -width / 2], [length / 2, -width / 2]]) @ to_box.T + [cx, cy]
    bearing = np.arctan2(corners[:, 1], corners[:, 0])
    mid = np.arctan2(cy, cx)
    rel = np.angle(np.exp(1j * (bearing - mid)))
    step = np.radians(step_deg)
    rays = mid + np.arange(np.ceil(rel.min() / step), np.floor(rel.max() / step) + 1) * step
    d = np.column_stack([np.cos(rays), np.sin(rays)])
    origin = -np.array([cx, cy]) @ to_box
    local = d @ to_box
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.array([-length / 2, -width / 2]) - origin) / local
        t2 = (np.array([length / 2, width / 2]) - origin) / local
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (near <= far) & (near > 0)
    r = near[hit] + rng.normal(0, noise_m, hit.sum())
    xy = d[hit] * r[:, None]
    return np.column_stack([xy, np.zeros(len(xy))])


def _hulls(clouds):
    xyz = np.concatenate(clouds)
    labels = np.repeat(np.arange(len(clouds)), [len(c) for c in clouds])
    return cluster_hulls(xyz, labels)


def _l_shaped_cases(rng, n):
    truth, clouds = [], []
    for _ in range(n):
        r, bearing = rng.uniform(8, 15), rng.uniform(-np.pi, np.pi)
        # both a side and an end face in view, at 30-60 degrees
        yaw = bearing + rng.choice([-1, 1]) * rng.uniform(np.radians(30), np.radians(60)) \
            + rng.choice([0.0, np.pi])
        box = (r * np.cos(bearing), r * np.sin(bearing), yaw, rng.uniform(4.0, 5.5), rng.uniform(1.7, 2.1))
        truth.append(box)
        clouds.append(scan_box(rng, *box))
    return np.array(truth), clouds


def _heading_error(a, b):
    return np.abs((a - b + np.pi / 2) % np.pi - np.pi / 2)


def test_box_fit_recovers_known_boxes_from_partial_l_shaped_hulls():
    rng = np.random.default_rng(11)
    truth, clouds = _l_shaped_cases(rng, 300)
    hulls = _hulls(clouds)
    fit = fit_boxes(hulls.start, hulls.xy, BoxFitConfig())
    centre = np.hypot(fit.cx - truth[:, 0], fit.cy - truth[:, 1])
    assert centre.max() < 0.1
    assert np.degrees(_heading_error(fit.yaw, truth[:, 2])).max() < 3.0
    # sizes: the scan's last return can sit up to one ray spacing (about 0.1 m at 15 m and 60
    # degrees incidence) short of a face's end, so the observed extent is that much short
    assert np.abs(fit.length - truth[:, 3]).max() < 0.15
    assert np.abs(fit.width - truth[:, 4]).max() < 0.15
    assert np.median(np.abs(fit.length - truth[:, 3])) < 0.05
    assert np.all(fit.length >= fit.width)
    assert np.all(np.abs(fit.yaw) <= np.pi / 2)


def test_descent_improves_on_a_perturbed_start_and_loss_never_increases():
    rng = np.random.default_rng(12)
    truth, clouds = _l_shaped_cases(rng, 100)
    hulls = _hulls(clouds)
    config = BoxFitConfig()
    history = np.empty((100, config.max_iterations + 1))
    fit = fit_boxes(hulls.start, hulls.xy, config, history=history)
    steps = np.diff(history, axis=1)
    assert np.nanmax(steps) <= 0.0
    assert np.all(fit.iterations >= 1)
    # the descent lowers the loss of the initial rectangle on the noisy hulls
    assert np.all(history[:, 0] >= fit.loss)
    assert (history[:, 0] > fit.loss * 1.5).mean() > 0.5
    assert np.allclose(fit.loss, [h[np.flatnonzero(~np.isnan(h))[-1]] for h in history])


def test_occluded_one_face_vehicle_gets_the_prior_size_behind_its_visible_face():
    """Seen from straight behind, a car shows only its rear: the box extends away from the ego."""
    rng = np.random.default_rng(13)
    config = BoxFitConfig()
    box = (12.0, 0.5, 0.0, 4.6, 1.8)
    hulls = _hulls([scan_box(rng, *box)])
    fit = fit_boxes(hulls.start, hulls.xy, config)
    near_face = fit.cx[0] - fit.length[0] / 2 * np.cos(fit.yaw[0])
    assert abs(near_face - (box[0] - box[3] / 2)) < 0.05
    assert abs(fit.length[0] - config.expected_length_m) < 0.05
    assert abs(fit.width[0] - box[4]) < 0.05
    assert np.degrees(_heading_error(fit.yaw[0], 0.0)) < 2.0


def test_occluded_vertices_are_left_out():
    """A full rectangle seen from outside: the two far corners are invalid (seen through the hull)."""
    corners = np.array([[10.0, -1.0], [14.0, -1.0], [14.0, 1.0], [10.0, 1.0]])
    hulls = _hulls([np.column_stack([corners, np.zeros(4)])])
    fit = fit_boxes(hulls.start, hulls.xy, BoxFitConfig())
    # seen from the origin, only the face x = 10 is in view: its two corners are valid
    assert fit.valid_count.tolist() == [2]


@pytest.mark.parametrize("bad", ["history", "empty"])
def test_fit_rejects_bad_input(bad):
    start = np.array([0, 0]) if bad == "empty" else np.array([0, 3])
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="fit_boxes"):
        fit_boxes(start, xy, BoxFitConfig(), history=np.empty((1, 3)) if bad == "history" else None)
