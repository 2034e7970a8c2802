"""Tests of the simulator: physics truth, the recorded MCAP sessions and the calibration report."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hapticguide.cli import main
from hapticguide.config import Params
from hapticguide.geometry import quaternion_to_yaw, relative_pose
from hapticguide.sim.calibration import calibration_markdown
from hapticguide.sim.intent import PersonNoise
from hapticguide.sim.participants import draw_participant, seed_sequence, session_traits
from hapticguide.sim.physics import MIN_SEPARATION_M, Truth, physics_steps, simulate_truth
from hapticguide.sim.recorder import TOPICS, session_start_ns
from hapticguide.sim.simulate import SessionResult, session_name, simulate_session
from hapticguide.sim.truth import read_truth

POSE_TOPICS = (TOPICS["robot_pose"][0], TOPICS["human_pose"][0])
HAPTIC, FORCE = TOPICS["haptic"][0], TOPICS["force"][0]
CMD, DEPTH = TOPICS["cmd"][0], TOPICS["depth"][0]
STAMPED = (*POSE_TOPICS, HAPTIC, FORCE, DEPTH)
NS = 1_000_000_000
CALIBRATION_TARGETS = {"best_n": (6, 10), "sway_pp_m": (0.04, 0.08), "speed_m_s": (0.3, 0.6),
                       "intrinsic_spread_m": (0.02, 0.06)}


# --------------------------------------------------------------------------- helpers
def raw_messages(path: Path | str) -> list[tuple[str, int, int, bytes]]:
    """(topic, log_time, publish_time, payload bytes) of every message, in log-time order."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        return [(ch.topic, m.log_time, m.publish_time, bytes(m.data))
                for _, ch, m in reader.iter_messages()]


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


@dataclasses.dataclass
class Topic:
    """Decoded messages of one topic, in log-time order."""

    log_time: np.ndarray  # int64 ns
    stamp: np.ndarray | None  # int64 ns header stamps (None for unstamped topics)
    msgs: list


def decode(path: Path | str) -> dict[str, Topic]:
    """Decode every message of a session (CRCs validated) into per-topic arrays."""
    by_topic: dict[str, list[tuple[int, object]]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    out = {}
    for topic, items in by_topic.items():
        msgs = [d for _, d in items]
        stamps = np.array([stamp_ns(d) for d in msgs], np.int64) if topic in STAMPED else None
        out[topic] = Topic(np.array([t for t, _ in items], np.int64), stamps, msgs)
    return out


def pose_array(topic: Topic) -> np.ndarray:
    """(N, 3) x, y, yaw of a PoseStamped topic."""
    pos = np.array([(m.pose.position.x, m.pose.position.y) for m in topic.msgs])
    q = np.array([(m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                   m.pose.orientation.w) for m in topic.msgs])
    return np.column_stack([pos, quaternion_to_yaw(q)])


def nearest(t_ref: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into sorted ``t_ref`` of the sample nearest each ``t``, and the time gap."""
    i = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    left_closer = (t - t_ref[i - 1]) < (t_ref[i] - t)
    i = np.where(left_closer, i - 1, i)
    return i, np.abs(t_ref[i] - t)


def truth_session(sim, participant: str, index: int, duration: float,
                  person=None, noise_seed: int = 0) -> Truth:
    """Physics truth of one session, seeded the way ``simulate_session`` seeds the robot."""
    person = person or draw_participant(participant, sim.population, sim.seed)
    rng = np.random.default_rng(seed_sequence(sim.seed, participant, 1, index))
    noise = PersonNoise.draw(np.random.default_rng(seed_sequence(noise_seed, participant, 2)),
                             physics_steps(sim, duration))
    return simulate_truth(sim, person, duration, rng, noise)


def with_seed(params: Params, out_dir: Path, seed: int | None = None) -> Params:
    update: dict[str, object] = {"out_dir": str(out_dir)}
    if seed is not None:
        update["seed"] = seed
    return params.model_copy(update={"sim": params.sim.model_copy(update=update)})


@pytest.fixture(scope="module")
def decoded(tiny_run) -> list[tuple[SessionResult, dict[str, Topic]]]:
    _, results = tiny_run
    return [(r, decode(r.path)) for r in results]


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_session_is_bit_identical(tiny_params: Params, tmp_path: Path) -> None:
    a = simulate_session(with_seed(tiny_params, tmp_path / "a"), "p02", 1, 3)
    b = simulate_session(with_seed(tiny_params, tmp_path / "b"), "p02", 1, 3)
    assert a.path != b.path
    msgs_a, msgs_b = raw_messages(a.path), raw_messages(b.path)
    assert len(msgs_a) > 1000
    assert msgs_a == msgs_b
    assert a.messages == b.messages
    assert a.duration_s == b.duration_s


def test_session_independent_of_run_order(tiny_run, tmp_path: Path) -> None:
    """A session simulated alone equals the same session produced inside the full run."""
    params, results = tiny_run
    order = next(i for i, r in enumerate(results) if (r.participant, r.session) == ("p02", "s002"))
    alone = simulate_session(with_seed(params, tmp_path), "p02", 1, order)
    assert raw_messages(alone.path) == raw_messages(results[order].path)


def test_different_seed_gives_different_data(tiny_params: Params, tmp_path: Path) -> None:
    a = simulate_session(with_seed(tiny_params, tmp_path / "a"), "p01", 0, 0)
    b = simulate_session(with_seed(tiny_params, tmp_path / "b", tiny_params.sim.seed + 1),
                         "p01", 0, 0)
    payload_a = {(t, d) for t, _, _, d in raw_messages(a.path)}
    payload_b = {(t, d) for t, _, _, d in raw_messages(b.path)}
    assert payload_a != payload_b
    # not merely a shifted clock: the content of the haptic stream itself differs
    hap_a = [d for t, _, _, d in raw_messages(a.path) if t == HAPTIC]
    hap_b = [d for t, _, _, d in raw_messages(b.path) if t == HAPTIC]
    assert hap_a[: min(len(hap_a), len(hap_b))] != hap_b[: min(len(hap_a), len(hap_b))]
    with open(b.path, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta["session"]["seed"] == str(tiny_params.sim.seed + 1)
    # the participant's traits come from the seed too
    pop = tiny_params.sim.population
    assert draw_participant("p01", pop, 1) != draw_participant("p01", pop, 2)
    assert draw_participant("p01", pop, 1) == draw_participant("p01", pop, 1)


# --------------------------------------------------------------------------- file format
def test_files_on_disk_match_the_profile(tiny_run) -> None:
    params, results = tiny_run
    out = Path(params.sim.out_dir)
    on_disk = sorted(str(p) for p in out.glob("*/*.mcap"))
    assert on_disk == sorted(r.path for r in results)
    assert not list(out.glob("**/*.tmp"))
    expected = {(p, session_name(i)) for p in params.sim.participants
                for i in range(params.sim.sessions_per_participant)}
    assert {(r.participant, r.session) for r in results} == expected
    for r in results:
        assert Path(r.path) == out / r.participant / f"{r.session}.mcap"
        assert Path(r.path).stat().st_size == r.bytes
        lo, hi = params.sim.duration_s
        assert lo <= r.duration_s <= hi


def test_every_file_is_ros2_mcap_with_zstd_chunks(tiny_run) -> None:
    params, results = tiny_run
    topics = {name: ty for name, ty in TOPICS.values()}
    for r in results:
        with open(r.path, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            summary = reader.get_summary()
            assert summary is not None
            assert summary.chunk_indexes
            assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
            assert {ch.topic for ch in summary.channels.values()} == set(topics)
            for ch in summary.channels.values():
                assert ch.message_encoding == "cdr"
                schema = summary.schemas[ch.schema_id]
                assert schema.encoding == "ros2msg"
                assert schema.name == topics[ch.topic]
            counts = Counter(ch.topic for _, ch, _, _ in reader.iter_decoded_messages())
            assert counts == Counter({TOPICS[k][0]: n for k, n in r.messages.items()})
            assert summary.statistics.message_count == sum(r.messages.values())
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["session"] == {"participant": r.participant, "session": r.session,
                                   "source": "sim", "seed": str(params.sim.seed)}
        traits = draw_participant(r.participant, params.sim.population, params.sim.seed)
        assert meta["participant_traits"] == {k: str(v) for k, v in traits.as_dict().items()}


def test_messages_written_in_log_time_order(tiny_run) -> None:
    _, results = tiny_run
    for r in results:
        with open(r.path, "rb") as fh:
            log = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
        assert log == sorted(log)


def test_session_clock(tiny_run, decoded) -> None:
    """Stamps lie inside the session's own window: start + order hours, for its duration."""
    params, _ = tiny_run
    for order, (r, topics) in enumerate(decoded):
        t0 = session_start_ns(params.sim, order)
        assert t0 == params.sim.start_time_ns + order * 3600 * NS
        for name, tp in topics.items():
            t = tp.stamp if tp.stamp is not None else tp.log_time
            assert t.min() >= t0, name
            assert t.max() <= t0 + (r.duration_s + 0.1) * NS, name


# --------------------------------------------------------------------------- sensor streams
@pytest.mark.parametrize(
    ("key", "hz_attr", "rel_tol"),
    [("robot_pose", "mocap_hz", 0.05), ("human_pose", "mocap_hz", 0.05),
     ("haptic", "haptic_hz", 0.05), ("force", "haptic_hz", 0.05),
     ("cmd", "cmd_hz", 0.05), ("depth", "depth_hz", 0.10)],
)
def test_native_rates(tiny_run, decoded, key: str, hz_attr: str, rel_tol: float) -> None:
    params, _ = tiny_run
    period = 1.0 / getattr(params.sim.sensors, hz_attr)
    for r, topics in decoded:
        tp = topics[TOPICS[key][0]]
        t = (tp.stamp if tp.stamp is not None else tp.log_time) / NS
        assert len(t) >= 0.8 * r.duration_s / period
        assert np.median(np.diff(t)) == pytest.approx(period, rel=rel_tol)


@pytest.mark.parametrize(
    ("key", "latency_attr"),
    [("robot_pose", "mocap_latency_ms"), ("human_pose", "mocap_latency_ms"),
     ("haptic", "haptic_latency_ms"), ("force", "haptic_latency_ms"),
     ("depth", "depth_latency_ms")],
)
def test_stamps_and_positive_latency(tiny_run, decoded, key: str, latency_attr: str) -> None:
    params, _ = tiny_run
    lo, hi = getattr(params.sim.sensors, latency_attr)
    frames = {"robot_pose": "world", "human_pose": "world", "haptic": "haptic_base",
              "force": "haptic_base", "depth": "camera_depth_optical_frame"}
    for _, topics in decoded:
        tp = topics[TOPICS[key][0]]
        assert tp.stamp is not None
        assert np.all(tp.stamp > 0)
        assert np.all(np.diff(tp.stamp) > 0), "header stamps must increase"
        latency_ms = (tp.log_time - tp.stamp) / 1e6
        assert np.all(latency_ms > 0)
        assert latency_ms.min() >= lo - 1e-3
        assert latency_ms.max() <= hi + 1e-3
        assert {m.header.frame_id for m in tp.msgs} == {frames[key]}


def test_haptic_position_and_force_share_stamps(decoded) -> None:
    for _, topics in decoded:
        assert np.array_equal(topics[HAPTIC].stamp, topics[FORCE].stamp)


def test_cmd_vel_is_planar(tiny_run, decoded) -> None:
    params, _ = tiny_run
    rp = params.sim.robot
    for _, topics in decoded:
        for m in topics[CMD].msgs:
            assert m.linear.y == m.linear.z == m.angular.x == m.angular.y == 0.0
            assert 0.0 <= m.linear.x <= rp.speed_m_s[1] + 1e-9
            assert abs(m.angular.z) <= rp.max_turn_rate_rad_s + 1e-9
        assert max(m.linear.x for m in topics[CMD].msgs) > 0.1  # the guide does move


def test_depth_images(decoded) -> None:
    for _, topics in decoded:
        frames = topics[DEPTH].msgs
        assert frames
        for m in frames:
            assert (m.width, m.height) == (640, 480)
            assert m.encoding == "16UC1"
            assert m.step == 1280
            assert m.is_bigendian == 0
            assert len(m.data) == m.step * m.height
            img = np.frombuffer(bytes(m.data), dtype="<u2").reshape(m.height, m.width)
            valid = img > 0
            assert (~valid).any(), "a real depth sensor always has invalid (0) pixels"
            assert valid.mean() > 0.5
            assert img[valid].min() >= 300
            assert img[valid].max() <= 4500


# --------------------------------------------------------------------------- haptic law
def test_force_law_on_logged_signals(tiny_run, decoded) -> None:
    """F = -k r - b dr/dt, with dr/dt from central differences of the logged positions."""
    params, _ = tiny_run
    hp = params.sim.haptic
    rows, forces, at_stop = [], [], []
    for _, topics in decoded:
        t = topics[HAPTIC].stamp / NS
        r = np.array([(m.point.x, m.point.y) for m in topics[HAPTIC].msgs])
        f = np.array([(m.wrench.force.x, m.wrench.force.y) for m in topics[FORCE].msgs])
        assert np.array_equal(topics[HAPTIC].stamp, topics[FORCE].stamp)
        v = (r[2:] - r[:-2]) / (t[2:] - t[:-2])[:, None]
        # the central difference straddles an arrival at (or departure from) the stop
        stop = np.hypot(*r.T) > hp.workspace_radius_m - 1e-4
        near = stop[:-2] | stop[1:-1] | stop[2:]
        for axis in (0, 1):
            rows.append(np.column_stack([r[1:-1, axis], v[:, axis]]))
            forces.append(f[1:-1, axis])
            at_stop.append(near & ~(stop[:-2] & stop[1:-1] & stop[2:]))
    A, y = np.concatenate(rows), np.concatenate(forces)
    assert np.std(y) > 1.0, "the hand must actually load the device"
    (neg_k, neg_b), *_ = np.linalg.lstsq(A, y, rcond=None)
    assert -neg_k == pytest.approx(hp.stiffness_n_m, rel=0.05)
    assert -neg_b == pytest.approx(hp.damping_ns_m, rel=0.15)
    resid = np.abs(y - A @ np.array([-hp.stiffness_n_m, -hp.damping_ns_m]))
    # What is left is sensor noise (1e-5 m -> ~0.02 N through the differentiated damping
    # term) plus the error of differentiating on the 100 Hz grid, which is large only where
    # the difference straddles the handle hitting or leaving the workspace stop (a step).
    median = float(np.median(resid))
    assert median < 0.04, f"median force law residual {median:.3f} N"
    assert np.mean(resid[~np.concatenate(at_stop)] > 0.5) < 0.002


def test_handle_stays_inside_workspace(tiny_run, decoded) -> None:
    params, _ = tiny_run
    radius = params.sim.haptic.workspace_radius_m
    for _, topics in decoded:
        msgs = topics[HAPTIC].msgs
        r = np.hypot([m.point.x for m in msgs], [m.point.y for m in msgs])
        assert r.max() <= radius + 1e-4
        assert all(m.point.z == 0.0 for m in msgs)


def test_force_law_on_truth(real_params: Params) -> None:
    sim = real_params.sim
    hp = sim.haptic
    tr = truth_session(sim, "p03", 0, 10.0)
    np.testing.assert_allclose(tr.force, -hp.stiffness_n_m * tr.r - hp.damping_ns_m * tr.r_dot,
                               atol=1e-9)
    assert np.hypot(*tr.r.T).max() <= hp.workspace_radius_m + 1e-12
    assert np.allclose(np.diff(tr.t), 1 / sim.physics_hz)


# --------------------------------------------------------------------------- bodies
def test_logged_person_never_inside_robot_and_always_behind(decoded) -> None:
    for _, topics in decoded:
        robot, human = topics[POSE_TOPICS[0]], topics[POSE_TOPICS[1]]
        rp, hp = pose_array(robot), pose_array(human)
        i, gap = nearest(robot.stamp, human.stamp)
        close = gap <= 15_000_000  # skip samples next to a robot marker occlusion
        assert close.mean() > 0.8
        dist = np.hypot(*(hp[close, :2] - rp[i[close], :2]).T)
        assert dist.min() >= MIN_SEPARATION_M - 0.01
        rel = relative_pose(rp[i[close]], hp[close])
        assert rel[:, 0].max() < 0, "the follower walks behind the robot"


def stressed(sim):
    """A guide that brakes hard at every waypoint, followed by a person with a short arm."""
    return sim.model_copy(update={
        "robot": sim.robot.model_copy(update={"max_accel_m_s2": 5.0, "stop_probability": 1.0,
                                              "waypoint_spacing_m": (0.8, 1.5)}),
        "population": sim.population.model_copy(update={"arm_reach_m": (0.2, 0.2),
                                                        "force_gain_m_s_per_n": (0.05, 0.05)}),
    })


@pytest.mark.parametrize("profile", ["real", "stressed"])
def test_truth_person_never_passes_through_robot(real_params: Params, profile: str) -> None:
    sim = real_params.sim if profile == "real" else stressed(real_params.sim)
    closest = math.inf
    for participant in ("p01", "p02", "p03"):
        for index in range(2):
            tr = truth_session(sim, participant, index, 15.0)
            d = np.hypot(*(tr.walk[:, :2] - tr.robot[:, :2]).T)
            closest = min(closest, d.min())
            assert d.min() >= MIN_SEPARATION_M - 1e-9
            for body in (tr.walk, tr.torso):
                assert relative_pose(tr.robot, body)[:, 0].max() < 0
    if profile == "stressed":
        # the stress case must actually push the person against the robot
        assert closest == pytest.approx(MIN_SEPARATION_M, abs=0.01)


# --------------------------------------------------------------------------- participants
def test_participant_traits_differ_and_are_stable(real_params: Params) -> None:
    sim = real_params.sim
    people = {p: draw_participant(p, sim.population, sim.seed) for p in sim.participants}
    assert people["p01"] == draw_participant("p01", sim.population, sim.seed)
    traits = [{k: v for k, v in p.as_dict().items() if k != "id"} for p in people.values()]
    for k in traits[0]:
        values = [t[k] for t in traits]
        assert len(set(values)) == len(values), f"{k} repeated across participants"
    pop = sim.population.model_dump()
    del pop["session_variation"]  # a scalar: how sessions differ, not a trait
    for person in people.values():
        d = person.as_dict()
        for k, (lo, hi) in pop.items():
            name = k.replace("_deg_s", "_rad_s").replace("yaw_osc_deg", "yaw_osc_rad")
            value = math.degrees(d[name]) if name != k else d[name]
            assert lo - 1e-9 <= value <= hi + 1e-9, k


def mean_standoff(sim, participant: str, index: int, person=None) -> float:
    """Mean torso-to-robot distance of one 10 s session, once the walk is under way."""
    tr = truth_session(sim, participant, index, 10.0, person=person)
    walking = tr.t > 3.0
    return float(np.hypot(*(tr.torso[walking, :2] - tr.robot[walking, :2]).T).mean())


def test_walking_statistics_differ_between_participants(real_params: Params) -> None:
    """p01 and p02 of params.yaml keep measurably different distances to the robot (beyond
    session-to-session noise), ordered as their arms predict.

    Specific to the traits params.yaml's seed draws for them (arm geometry ~8 cm apart); two
    random participants can be alike, which the precondition below reports.
    """
    sim = real_params.sim

    def predicted(p: str) -> float:  # torso behind the device origin by the arm's reach
        person = draw_participant(p, sim.population, sim.seed)
        return math.hypot(sim.robot.device_offset_m + person.arm_reach_m, person.hand_lateral_m)

    expected = predicted("p01") - predicted("p02")
    assert abs(expected) > 0.05, "precondition: p01 and p02 drawn with similar arms"
    means = {p: np.array([mean_standoff(sim, p, i) for i in range(4)]) for p in ("p01", "p02")}
    m1, m2 = means["p01"].mean(), means["p02"].mean()
    se = math.sqrt(sum(np.var(m, ddof=1) / len(m) for m in means.values()))
    assert abs(m1 - m2) > 4 * se, (means, se)
    assert np.sign(m1 - m2) == np.sign(expected)


def test_longer_arm_walks_farther_behind(real_params: Params) -> None:
    """Controlled: the same person with the shortest and the longest arm of the population."""
    sim = real_params.sim
    base = draw_participant("p01", sim.population, sim.seed)
    lo, hi = sim.population.arm_reach_m
    short = [mean_standoff(sim, "p01", i, dataclasses.replace(base, arm_reach_m=lo))
             for i in range(2)]
    long = [mean_standoff(sim, "p01", i, dataclasses.replace(base, arm_reach_m=hi))
            for i in range(2)]
    gain = np.mean(long) - np.mean(short)
    assert gain == pytest.approx(hi - lo, rel=0.5)


def test_sway_follows_the_step_width(real_params: Params) -> None:
    """The inverted pendulum sways in proportion to how far apart the feet land."""
    sim = real_params.sim
    base = draw_participant("p01", sim.population, sim.seed)
    sway = {}
    for width in (0.10, 0.15):
        person = dataclasses.replace(base, step_width_m=width)
        tr = truth_session(sim, "p01", 0, 12.0, person=person)
        walking = relative_pose(tr.walk, tr.torso)[tr.t > 3.0, 1]
        sway[width] = np.percentile(walking, 95) - np.percentile(walking, 5)
    assert sway[0.10] > 0.02
    assert sway[0.15] / sway[0.10] == pytest.approx(1.5, rel=0.15)


def test_where_the_foot_lands_tells_the_next_sway(real_params: Params) -> None:
    """At each landing, the new stance foot's lateral offset from the path predicts how far
    the torso sways toward it over the step that follows, better than the torso's own state."""
    sim = real_params.sim
    feet_lat, torso_now, sway_next = [], [], []
    for index in range(3):
        tr = truth_session(sim, "p02", index, 20.0)
        lateral = relative_pose(tr.walk, tr.torso)[:, 1]
        for side in (0, 1):
            z = tr.feet[:, side, 2]
            landings = np.flatnonzero((z[:-1] > 0) & (z[1:] == 0)) + 1
            for i, j in itertools.pairwise(landings):
                # the other foot lands halfway in between: this foot's stance is [i, mid)
                mid = (i + j) // 2
                if tr.t[i] < 3.0 or mid - i < 20:
                    continue
                foot = relative_pose(tr.walk[i : i + 1], np.r_[tr.feet[i, side, :2], 0][None])
                feet_lat.append(foot[0, 1])
                torso_now.append(lateral[i])
                sway_next.append(lateral[i:mid].max() if foot[0, 1] > 0 else lateral[i:mid].min())
    foot_x, now_x, y = map(np.asarray, (feet_lat, torso_now, sway_next))
    assert len(y) > 40
    r_foot = np.corrcoef(foot_x, y)[0, 1]
    r_now = np.corrcoef(now_x, y)[0, 1]
    # 0.79 here (0.75 over 10 sessions; before the walls' rules 0.82 and 0.79): the tight
    # turns at the walls weaken it a little, the torso's own state stays far behind
    assert r_foot > 0.7 and r_foot > abs(r_now) + 0.3, (r_foot, r_now)


def test_feet_step_and_swing(real_params: Params) -> None:
    sim = real_params.sim
    tr = truth_session(sim, "p01", 0, 15.0)
    walking = tr.t > 3.0
    lift = tr.feet[walking, :, 2]
    assert lift.max() == pytest.approx(0.06, abs=0.005)  # mid-swing clearance
    assert np.all((lift[:, 0] == 0) | (lift[:, 1] == 0))  # never both feet in the air
    gap = np.hypot(*(tr.feet[walking, 0, :2] - tr.feet[walking, 1, :2]).T)
    assert 0.05 < np.median(gap) < 0.6


def test_person_noise_branch_keeps_the_past_and_changes_the_future(real_params: Params) -> None:
    sim = real_params.sim
    person = draw_participant("p01", sim.population, sim.seed)
    duration = 12.0
    noise = PersonNoise.draw(np.random.default_rng(0), physics_steps(sim, duration))
    i = physics_steps(sim, 6.0)
    fork = noise.branch(i, np.random.default_rng(1))

    def run(n: PersonNoise) -> Truth:
        return simulate_truth(sim, person, duration,
                              np.random.default_rng(seed_sequence(sim.seed, "p01", 1, 0)), n)

    a, b = run(noise), run(fork)
    np.testing.assert_array_equal(a.robot, b.robot)  # the guide does not depend on the person
    np.testing.assert_array_equal(a.torso[:i], b.torso[:i])
    assert np.hypot(*(a.torso[-1, :2] - b.torso[-1, :2])) > 0.005
    with pytest.raises(ValueError, match="person noise has"):
        simulate_truth(sim, person, duration + 1, np.random.default_rng(0), noise)


def test_intent_noise_makes_the_future_uncertain(real_params: Params) -> None:
    """Same robot path, different person noise: the walks part (by cm, not m)."""
    sim = real_params.sim
    ends = np.array([truth_session(sim, "p01", 0, 15.0, noise_seed=k).torso[-1, :2]
                     for k in range(4)])
    spread = np.sqrt(np.mean(np.sum((ends - ends.mean(0)) ** 2, axis=1)))
    assert 0.01 < spread < 0.5


def test_hesitations_slow_the_person(real_params: Params) -> None:
    sim = real_params.sim
    base = draw_participant("p01", sim.population, sim.seed)
    never = dataclasses.replace(base, hesitation_probability=0.0)
    always = dataclasses.replace(base, hesitation_probability=1.0, hesitation_s=1.0)
    a = truth_session(sim, "p01", 0, 20.0, person=never)
    b = truth_session(sim, "p01", 0, 20.0, person=always)
    assert not a.hesitating.any()
    assert b.hesitating.mean() > 0.03

    def speed(tr: Truth) -> np.ndarray:
        return np.hypot(*np.diff(tr.walk[:, :2], axis=0).T) * sim.physics_hz

    assert speed(b)[b.hesitating[1:]].mean() < speed(b)[~b.hesitating[1:]].mean()


def test_session_traits_vary_around_the_person(real_params: Params) -> None:
    sim = real_params.sim
    base = draw_participant("p01", sim.population, sim.seed)
    days = [session_traits(base, 0.06, np.random.default_rng(k)) for k in range(20)]
    assert all(d.body_scale == base.body_scale and d.id == base.id for d in days)
    delays = np.array([d.reaction_delay_s for d in days]) / base.reaction_delay_s
    assert 0.02 < delays.std() < 0.1 and abs(delays.mean() - 1) < 0.05
    assert session_traits(base, 0.0, np.random.default_rng(0)) == base


def test_calibration_figures_differ_between_participants(tiny_run) -> None:
    params, _ = tiny_run
    report = json.loads(Path(params.calibration.report_json).read_text())
    p1, p2 = report["participants"]["p01"], report["participants"]["p02"]
    assert p1["delay_distance_m"] != p2["delay_distance_m"]
    assert p1["speed_m_s"] != p2["speed_m_s"]
    assert p1["sway_pp_m"] != p2["sway_pp_m"]


# --------------------------------------------------------------------------- calibration
def test_calibration_report(tiny_run) -> None:
    params, results = tiny_run
    js = Path(params.calibration.report_json)
    assert js.is_file()
    report = json.loads(js.read_text())
    assert {"overall", "participants", "profile"} <= report.keys()
    # the paper's Table I baseline and the targets of the simulator issue, written out here
    # so that a changed constant in the code fails this test
    assert report["paper_baseline"] == {"MDE": 0.0813, "FDE": 0.0963, "MAE": 7.543,
                                        "FAE": 8.978}
    assert report["tolerance"] == 0.35
    assert set(report["participants"]) == set(params.sim.participants)
    files = list(Path(params.sim.out_dir).glob("*/*.mcap"))
    profile = report["profile"]
    assert profile["sessions"] == len(files) == len(results)
    assert profile["participants"] == len(params.sim.participants)
    assert profile["disk_bytes"] == sum(f.stat().st_size for f in files)
    assert profile["recorded_s"] == pytest.approx(sum(r.duration_s for r in results), abs=0.06)
    groups = {"overall": report["overall"], **report["participants"]}
    for name, g in groups.items():
        assert {"best_n", "baseline", "sway_pp_m", "speed_m_s", "intrinsic_spread_m",
                "hesitations_per_min", "meets"} <= g.keys(), name
        assert set(g["baseline"]) == {"MDE", "FDE", "MAE", "FAE"}
        assert all(math.isfinite(v) and v > 0 for v in g["baseline"].values())
        assert 0 <= g["best_n"] <= params.calibration.max_delay_steps
        assert g["windows"] > 0
        assert 0 < g["sway_pp_m"] < 0.2
        assert 0.1 < g["speed_m_s"] < 1.5
        assert 0.002 < g["intrinsic_spread_m"] < 0.3  # the future is uncertain, not chaotic
        assert g["spread_branches"] == g["sessions"] * params.calibration.spread_points
        meets = g["meets"]
        assert set(meets) == {"best_n", "sway_pp_m", "speed_m_s", "intrinsic_spread_m",
                              "MDE", "FDE", "MAE", "FAE"}
        for k in ("best_n", "sway_pp_m", "speed_m_s", "intrinsic_spread_m"):
            lo, hi = CALIBRATION_TARGETS[k]
            assert meets[k] == (lo <= g[k] <= hi), (name, k)
        for k, paper in report["paper_baseline"].items():
            assert meets[k] == (abs(g["baseline"][k] - paper) <= 0.35 * paper), (name, k)
    sessions = Counter(r.participant for r in results)
    for p, g in report["participants"].items():
        assert g["sessions"] == sessions[p] == params.sim.sessions_per_participant
    assert report["overall"]["sessions"] == sum(g["sessions"] for g in
                                                report["participants"].values())
    text = calibration_markdown(report, {})
    for p in ("all", *params.sim.participants):
        assert f"| {p} |" in text
    assert "no ridge predictions" in text


# --------------------------------------------------------------------------- CLI
def test_cli_rejects_unknown_key(real_params: Params, tmp_path: Path, capsys) -> None:
    data = real_params.model_dump(mode="json")
    data["sim"]["out_dir"] = str(tmp_path / "out")
    data["sim"]["robot"]["wheel_bas_m"] = 0.3  # typo
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert main(["--params", str(bad), "simulate", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "sim.robot.wheel_bas_m" in err
    assert "unknown key" in err
    assert str(bad) in err
    assert not (tmp_path / "out").exists()


def test_cli_rejects_missing_file(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nope.yaml"
    assert main(["--params", str(missing), "simulate"]) == 2
    assert str(missing) in capsys.readouterr().err


def test_cli_simulates(tiny_params: Params, tmp_path: Path, capsys) -> None:
    data = tiny_params.model_dump(mode="json")
    data["sim"]["participants"] = ["p01"]
    data["calibration"].update(report_json=str(tmp_path / "cal.json"),
                               truth_file=str(tmp_path / "truth.parquet"))
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "cli_out"
    assert main(["--params", str(path), "simulate", "--quiet", "--out-dir", str(out),
                 "--sessions", "1"]) == 0
    assert "wrote 1 sessions" in capsys.readouterr().out
    assert [p.name for p in out.glob("*/*.mcap")] == ["s001.mcap"]
    sessions, meta = read_truth(tmp_path / "truth.parquet")
    assert [(s.participant, s.session) for s in sessions] == [("p01", "s001")]
    assert float(meta["tick_hz"]) == tiny_params.ingest.tick_hz
    assert not (tmp_path / "cal.json").exists()  # the calibrate stage's, from the truth
    assert main(["--params", str(path), "calibrate"]) == 0
    assert json.loads((tmp_path / "cal.json").read_text())["profile"]["sessions"] == 1


@pytest.mark.parametrize(("flag", "value", "key"), [
    ("--sessions", "-1", "sim.sessions_per_participant"),
    ("--workers", "-2", "sim.workers"),
    ("--workers", "0", "sim.workers"),
])
def test_cli_rejects_invalid_overrides(tiny_params: Params, tmp_path: Path, capsys,
                                       flag: str, value: str, key: str) -> None:
    """An invalid override must fail like an invalid params.yaml: exit 2, naming the key,
    before anything is simulated or cleaned."""
    data = tiny_params.model_dump(mode="json")
    data["sim"].update(participants=["p01"], sessions_per_participant=1, duration_s=[6.0, 6.0],
                       out_dir=str(tmp_path / "out"))
    data["calibration"].update(report_json=str(tmp_path / "c.json"),
                               truth_file=str(tmp_path / "t.parquet"))
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    keep = tmp_path / "out" / "p01" / "s001.mcap"
    keep.parent.mkdir(parents=True)
    keep.write_bytes(b"earlier run")
    assert main(["--params", str(path), "simulate", "--quiet", flag, value]) == 2
    assert key in capsys.readouterr().err
    assert keep.read_bytes() == b"earlier run"


def test_branch_futures_sample_the_true_future(tiny_run) -> None:
    """Each branch tick's futures: the recorded session first, then replays that start from
    the same state and part (by cm, not m, and more with the horizon); keyed by the stamp of
    the synced tick after the branch, whose recorded pose is the first future's."""
    from hapticguide.serving.replay import synced_ticks
    from hapticguide.sim.truth import futures_by_window

    params, results = tiny_run
    sessions, meta = read_truth(params.calibration.truth_file)
    cal = params.calibration
    horizon = round(cal.spread_horizon_s * params.ingest.tick_hz)
    assert int(meta["spread_ticks"]) == horizon
    for s in sessions:
        assert s.branches.futures.shape == (cal.spread_points, cal.spread_replicas, horizon, 3)
        for k, f in zip(s.branches.ticks, s.branches.futures, strict=True):
            np.testing.assert_array_equal(f[0], s.ticks.torso[k + 1:k + 1 + horizon])
            near = np.hypot(*(f[:, 0, :2] - f[0, 0, :2]).T)
            far = np.hypot(*(f[:, -1, :2] - f[:, -1, :2].mean(0)).T)
            assert near.max() < 0.03 and 0.005 < np.sqrt(np.mean(far ** 2)) < 0.3
            assert np.sqrt(np.mean(far ** 2)) > np.sqrt(np.mean(near ** 2))
        np.testing.assert_allclose(s.branches.spread_m, [
            np.sqrt(np.mean(np.sum((f[:, -1, :2] - f[:, -1, :2].mean(0)) ** 2, -1)))
            for f in s.branches.futures])
    futures = futures_by_window(sessions, float(meta["tick_hz"]))
    _, table = synced_ticks(Path(results[0].path), params.ingest)
    t_ns = table["t_ns"].to_numpy()
    first = sessions[0]
    (key, f), = [(k, v) for k, v in futures.items() if k[:2] == (first.participant,
                                                                 first.session)]
    row = int(np.flatnonzero(t_ns == key[2])[0])
    recorded = np.array([table["human_x"][row].as_py(), table["human_y"][row].as_py()])
    assert np.hypot(*(recorded - f[0, 0])) < 0.01  # mocap noise and latency only
