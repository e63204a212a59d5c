"""The driving simulator's logs (issue 2): format, rates, LiDAR physics, ground truth, determinism.

The ``tiny`` preset is simulated once per module (every partition, a few seconds each).
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from r3_ops.core.categories import ABNORMAL_KEYS, EXPERT_KEYS, PARTITION_KEYS, VEHICLE_CLASSES, partition_key
from r3_ops.sim.lidar import DEFAULT_RIG
from r3_ops.sim.presets import FMTC_HIGHWAY_FRAMES, PAPER_COUNTS, preset_scenarios
from r3_ops.sim.simulate import SIMULATOR, run_dynamics, simulate, simulate_dynamics

SEED = 7
LIDAR = ("/lidar/front_left/points", "/lidar/front_right/points", "/lidar/rear/points")
INS = ("/ins/fix", "/ins/imu", "/ins/odom")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, list[Path], list[str]]:
    out = tmp_path_factory.mktemp("tiny")
    lines: list[str] = []
    paths = simulate("tiny", SEED, out, progress=lines.append)
    return out, paths, lines


def _read(path: Path, topics=None):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
            yield channel.topic, message.log_time, decoded


def _summary(path: Path) -> dict:
    return json.loads(path.with_name(path.name.replace(".mcap", ".summary.json")).read_text())


def _cloud(msg) -> np.ndarray:
    dtype = np.dtype({"names": [f.name for f in msg.fields],
                      "formats": [{7: "<f4", 4: "<u2"}[f.datatype] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)


def test_every_partition_written_once_with_progress_line(tiny):
    out, paths, lines = tiny
    keys = [str(p.parent.relative_to(out)) for p in paths]
    assert sorted(keys) == sorted(PARTITION_KEYS)
    assert len(lines) == len(paths) == len(PARTITION_KEYS)
    for p in paths:
        s = _summary(p)
        assert partition_key(s) == str(p.parent.relative_to(out))
        assert p.name == f"{s['data_name']}.mcap"


def test_every_file_opens_with_crc_validation_and_has_scenario_metadata(tiny):
    _, paths, _ = tiny
    for p in paths:
        with open(p, "rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            n = sum(1 for _ in reader.iter_messages())
        summary = _summary(p)
        assert meta["r3.scenario"]["data_name"] == summary["data_name"]
        assert int(meta["r3.scenario"]["n_frames"]) == summary["n_frames"]
        assert n > 10 * summary["n_frames"]


def test_topics_at_spec_rates_and_time_ranges_match_n_frames(tiny):
    _, paths, _ = tiny
    for p in paths:
        n = _summary(p)["n_frames"]
        duration = n / SIMULATOR.frame_rate_hz
        counts: Counter = Counter()
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        with open(p, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _, channel, message in reader.iter_messages():
                counts[channel.topic] += 1
                first.setdefault(channel.topic, message.log_time)
                last[channel.topic] = message.log_time
        rates = {"/ins/fix": 50, "/ins/imu": 50, "/ins/odom": 50, "/mobileye/lanes": 15,
                 "/ground_truth/objects": 10, **{t: 10 for t in LIDAR}}
        for topic, hz in rates.items():
            assert abs(counts[topic] / duration - hz) <= 0.05 * hz, (p.name, topic, counts[topic])
        assert counts["/tf_static"] == 1
        assert counts["/ego/decision"] >= math.floor(duration)  # on change + 1 Hz heartbeat
        assert counts[LIDAR[0]] == n and counts["/ground_truth/objects"] == n
        t0 = first[LIDAR[0]]
        assert min(first.values()) == t0
        assert last[LIDAR[0]] - t0 == pytest.approx((n - 1) / SIMULATOR.frame_rate_hz * 1e9, abs=1e3)
        assert max(last.values()) - t0 < duration * 1e9
        for sensor, phase in zip(LIDAR[1:], SIMULATOR.lidar_phase_s[1:]):
            assert first[sensor] - t0 == pytest.approx(phase * 1e9, abs=1e3)
            assert 0 < first[sensor] - t0 < 50e6


def _base_from_sensor() -> dict[str, np.ndarray]:
    return {f"/lidar/{k}/points": np.asarray(v) for k, v in DEFAULT_RIG.mounts.items()}


def test_points_per_sweep_within_vlp16_limits_and_range(tiny):
    _, paths, _ = tiny
    fractions = []
    for p in paths[:: 3]:
        for topic, _, msg in _read(p, LIDAR):
            pts = _cloud(msg)
            assert 0 < len(pts) <= 28_800
            r = np.sqrt(pts["x"].astype(np.float64) ** 2 + pts["y"] ** 2 + pts["z"] ** 2)
            assert r.max() <= 100.0 + 0.1
            assert np.all((pts["ring"] < 16)) and np.all((pts["time"] >= 0) & (pts["time"] < 0.1))
            fractions.append(len(pts) / 28_800)
    # an open road returns roughly half of the rays (upward lasers see sky)
    assert 0.3 < float(np.median(fractions)) < 0.8


def test_ego_body_occludes_no_returns_inside_its_box(tiny):
    _, paths, _ = tiny
    x0, x1, y0, y1, z0, z1 = DEFAULT_RIG.body
    mounts = _base_from_sensor()
    checked = 0
    for p in paths[::2]:
        for topic, _, msg in _read(p, LIDAR):
            pts = _cloud(msg)
            xyz = np.column_stack([pts["x"], pts["y"], pts["z"], np.ones(len(pts))]).astype(np.float64)
            base = xyz @ mounts[topic].T
            # z > 0.1: the occluder is a yaw-only box (ego_body_box), so under roll the ground
            # just inside the body's side edge can return a few cm above base_link z = 0
            inside = ((base[:, 0] > x0 + 0.02) & (base[:, 0] < x1 - 0.02) & (base[:, 1] > y0 + 0.02)
                      & (base[:, 1] < y1 - 0.02) & (base[:, 2] > 0.1) & (base[:, 2] < z1 - 0.02))
            assert not inside.any(), (p.name, topic)
            checked += len(pts)
    assert checked > 1_000_000


def _segment_hits_box(p0, p1, box) -> bool:
    """2-D segment p0 -> p1 against an oriented rectangle (cx, cy, l, w, yaw)."""
    cx, cy, length, width, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    def local(p):
        dx, dy = p[0] - cx, p[1] - cy
        return np.array([dx * c + dy * s, -dx * s + dy * c])
    a, b = local(p0), local(p1)
    d = b - a
    t0, t1 = 0.0, 1.0
    for k, half in ((0, length / 2), (1, width / 2)):
        if abs(d[k]) < 1e-12:
            if abs(a[k]) > half:
                return False
            continue
        ta, tb = sorted(((-half - a[k]) / d[k], (half - a[k]) / d[k]))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def _blocking_boxes(network) -> np.ndarray:
    """The static boxes that block sight lines, less the parked vehicles' own parts (the parked
    vehicles block as ground-truth boxes, like the traffic)."""
    boxes, parked = network.boxes, network.parked
    if not len(parked):
        return boxes
    dx = boxes[:, None, 0] - parked[None, :, 0]
    dy = boxes[:, None, 1] - parked[None, :, 1]
    c, s = np.cos(parked[None, :, 6]), np.sin(parked[None, :, 6])
    inside = (np.abs(c * dx + s * dy) <= parked[None, :, 3] / 2 + 0.01) \
        & (np.abs(-s * dx + c * dy) <= parked[None, :, 4] / 2 + 0.01)
    return boxes[~inside.any(axis=1)]


def test_ground_truth_vehicles_in_line_of_sight_have_lidar_returns(tiny):
    """Of the GT vehicles within 30 m whose centre is visible from a sensor (no other vehicle,
    parked car or static box on the sight line), >= 90 % have >= 10 returns in their box."""
    _, paths, _ = tiny
    specs = {s.name: s for s in preset_scenarios("tiny")}
    mounts = _base_from_sensor()
    visible = hits = 0
    for p in paths:
        spec = specs[_summary(p)["data_name"]]
        world, dyn_frames = run_dynamics(spec, SEED)  # the same motion as the log: for the ego poses
        poses = [fs.ego_pose for fs in dyn_frames]
        static = _blocking_boxes(world.network)
        frames: dict[int, dict] = defaultdict(dict)
        stamps = []
        for topic, t, msg in _read(p, (*LIDAR, "/ground_truth/objects")):
            if topic == "/ground_truth/objects":
                stamps.append(t)
            frames[t][topic] = msg
        for k in range(0, len(stamps), 4):
            t = stamps[k]
            gt = frames[t]["/ground_truth/objects"].objects
            clouds = []
            for topic in LIDAR:
                stamp = min((s for s in frames if s >= t and topic in frames[s]), default=None)
                if stamp is None or stamp - t > 50e6:
                    continue
                pts = _cloud(frames[stamp][topic])
                xyz = np.column_stack([pts["x"], pts["y"], pts["z"], np.ones(len(pts))]).astype(np.float64)
                clouds.append(xyz @ mounts[topic].T)
            cloud = np.vstack(clouds)
            pose = poses[k]
            yaw = math.atan2(pose[1, 0], pose[0, 0])
            near = np.hypot(static[:, 0] - pose[0, 3], static[:, 1] - pose[1, 3]) < 60.0
            local = np.column_stack([static[near, 0] - pose[0, 3], static[near, 1] - pose[1, 3]])
            c0, s0 = math.cos(yaw), math.sin(yaw)
            walls = [(x * c0 + y * s0, -x * s0 + y * c0, b[3], b[4], b[6] - yaw)
                     for (x, y), b in zip(local, static[near])]
            gt = [o for o in gt if o.vehicle_class in VEHICLE_CLASSES]
            boxes = [(o.x, o.y, o.l, o.w, o.theta) for o in gt]
            sensors = [m[:2, 3] for m in mounts.values()]
            for i, o in enumerate(gt):
                if math.hypot(o.x, o.y) > 30.0:
                    continue
                blockers = [b for j, b in enumerate(boxes) if j != i] + walls
                if not any(not any(_segment_hits_box(sp, (o.x, o.y), b) for b in blockers) for sp in sensors):
                    continue
                visible += 1
                c, s = math.cos(o.theta), math.sin(o.theta)
                dx, dy = cloud[:, 0] - o.x, cloud[:, 1] - o.y
                lx, ly = dx * c + dy * s, -dx * s + dy * c
                inside = ((np.abs(lx) <= o.l / 2 + 0.1) & (np.abs(ly) <= o.w / 2 + 0.1)
                          & (np.abs(cloud[:, 2] - o.z) <= o.h / 2 + 0.1))
                hits += int(inside.sum() >= 10)
    out = Path(__file__).resolve().parents[1] / "test-output"
    out.mkdir(exist_ok=True)
    (out / "sim_lidar_ground_truth.md").write_text(
        f"Ground-truth vehicles within 30 m in line of sight (tiny preset, every 4th frame): {visible}; "
        f"with >= 10 LiDAR returns in their box: {hits} ({hits / max(visible, 1):.1%}).\n")
    assert visible >= 50
    assert hits / visible >= 0.9, (hits, visible)


def test_same_seed_gives_identical_bytes_for_one_partition_alone(tiny, tmp_path):
    out, paths, _ = tiny
    key = "fmtc/straight/near_collision"
    again = simulate("tiny", SEED, tmp_path, partition_keys=[key])
    assert len(again) == 1
    original = out / key / again[0].name
    assert again[0].read_bytes() == original.read_bytes()
    assert _summary(again[0]) == _summary(original)


def test_other_seed_gives_different_traffic():
    spec = next(s for s in preset_scenarios("tiny") if s.partition_key == "highway/any/expert")
    a = simulate_dynamics(spec, SEED)
    b = simulate_dynamics(spec, SEED + 1)
    c = simulate_dynamics(spec, SEED)
    assert np.array_equal(a.ground_truth["x"], c.ground_truth["x"])
    same_shape = a.ground_truth["x"].shape == b.ground_truth["x"].shape
    assert not same_shape or not np.allclose(a.ground_truth["x"], b.ground_truth["x"])


def test_summaries_are_release_style_and_numbered_over_the_preset(tiny):
    _, paths, _ = tiny
    release_keys = {"data_name", "data_type", "date", "author", "email", "copyright", "n_frames"}
    names = []
    for p in paths:
        s = _summary(p)
        assert release_keys <= set(s)
        if s["data_type"] == "expert":
            assert set(s["location"]) == {"highway", "urban", "FMTC"}
        else:
            assert set(s["road"]) == {"straight", "cross"} and sum(s["road"].values()) == 1
            assert any(s["hazard"].values())
        assert s["seed"] == SEED and s["preset"] == "tiny"
        names.append(s["data_name"])
    assert sorted(n for n in names if n.startswith("expert")) == [
        f"expert_scenario_{i:03d}" for i in range(1, len(EXPERT_KEYS) + 1)]
    assert sorted(n for n in names if n.startswith("abnormal")) == [
        f"abnormal_scenario_{i:03d}" for i in range(1, len(ABNORMAL_KEYS) + 1)]
    unknown = [_summary(p) for p in paths if "unknown" in str(p)]
    assert unknown and not any(unknown[0]["location"].values())


def test_paper_preset_reproduces_release_counts_and_small_keeps_proportions():
    paper = preset_scenarios("paper")
    per_key: dict[str, list[int]] = defaultdict(list)
    for s in paper:
        per_key[s.partition_key].append(s.n_frames)
    for key, (n, frames) in PAPER_COUNTS.items():
        assert (len(per_key[key]), sum(per_key[key])) == (n, frames), key
    expert = [s for s in paper if s.data_type == "expert"]
    abnormal = [s for s in paper if s.data_type == "abnormal"]
    assert (len(expert), sum(s.n_frames for s in expert)) == (13, 42_400)
    assert (len(abnormal), sum(s.n_frames for s in abnormal)) == (369, 20_355)
    both = [s for s in expert if s.location["FMTC"] and s.location["highway"]]
    assert len(both) == 1 and both[0].n_frames == FMTC_HIGHWAY_FRAMES
    assert sum(1 for s in expert if not any(s.location.values())) == 1
    small = preset_scenarios("small")
    small_frames = Counter()
    for s in small:
        small_frames[s.partition_key] += s.n_frames
    assert set(small_frames) == set(PARTITION_KEYS)
    total_small, total_paper = sum(small_frames.values()), sum(f for _, f in PAPER_COUNTS.values())
    assert abs(total_small / total_paper - 1 / 20) < 0.005
    for key, (_, frames) in PAPER_COUNTS.items():
        if frames >= 2_000:
            assert small_frames[key] / total_small == pytest.approx(frames / total_paper, rel=0.05)
