"""The simulator node over real DDS topics on loopback: reset, lockstep, realtime, bad commands, bags."""

import math
import time

import numpy as np
import pytest

from arm_sim import ArmParams, control_step, start_state
from arm_sim import bags
from helpers import ROS, Spinner, make_sim, needs_ros, wait_for

if ROS:
    from reach_cli.ros_client import RosClient
else:
    RosClient = object

pytestmark = [needs_ros, pytest.mark.ros]


class Client(RosClient):
    """The command line's ROS client, its commands and resets signed by this test."""

    def reset(self, target=(math.nan, math.nan), controller="test"):
        return super().reset(target, controller=controller)

    def command(self, u, episode_id=0, step=0):
        super().command(u, "test", 3, episode_id, step)


@pytest.fixture
def lockstep(ros_context, tmp_path):
    sim = make_sim(tmp_path)
    spin = Spinner(sim)
    client = Client("test_client")
    assert client.wait_for_simulator(10.0)
    yield sim, client
    client.close()
    spin.stop()
    sim.shutdown()
    sim.destroy_node()


def test_reset_gives_the_default_start_and_refuses_unreachable_targets(lockstep):
    sim, client = lockstep
    p = ArmParams()
    res = client.reset((0.2, 0.5))
    assert res.success and res.episode_id == 1
    np.testing.assert_allclose(res.state.q, start_state(p).q[0], atol=1e-12)
    np.testing.assert_allclose([res.state.hand.x, res.state.hand.y], p.start_xy, atol=1e-12)
    assert res.state.step == 0 and res.state.episode_id == 1
    bad = client.reset((1.5, 1.5))
    assert not bad.success and "reachable" in bad.message
    assert sim.sim.episode_id == 1 and sim.sim.running   # the running episode is untouched


def test_lockstep_command_advances_exactly_one_period(lockstep):
    sim, client = lockstep
    p = ArmParams()
    res = client.reset((-0.1, 0.45))
    eid = res.episode_id
    rng = np.random.default_rng(0)
    ref = start_state(p)
    for k in range(20):
        u = rng.uniform(0, 0.3, size=6)
        n = len(client.states)
        client.command(u, eid, k)
        assert wait_for(lambda: len(client.states) > n and client.states[-1].step == k + 1, 5.0)
        ref = control_step(p, ref, u[None, :])
        st = client.states[-1]
        np.testing.assert_allclose(st.q, ref.q[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(st.qd, ref.qd[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(st.activation, u, atol=0)
    # A stale command (wrong step) is refused and changes nothing.
    n = len(client.refusals)
    client.command(np.zeros(6), eid, 3)
    assert wait_for(lambda: len(client.refusals) > n, 5.0)
    assert "stale" in client.refusals[-1] and sim.sim.step == 20


@pytest.mark.parametrize("u,why", [([0.1] * 5, "5 values"), ([0.1] * 7, "7 values"),
                                   ([0.1, math.nan, 0, 0, 0, 0], "NaN"), ([0, 0, 1.5, 0, 0, 0], "outside"),
                                   ([0, -0.2, 0, 0, 0, 0], "outside")])
def test_bad_commands_are_refused_with_a_reason_and_never_applied(lockstep, u, why):
    sim, client = lockstep
    client.reset((0.0, 0.44))
    q_before = sim.sim.state.q.copy()
    client.command(u, sim.sim.episode_id, 0)
    assert wait_for(lambda: client.refusals, 5.0)
    assert why in client.refusals[-1]
    assert sim.sim.refused == 1 and sim.sim.step == 0
    np.testing.assert_array_equal(sim.sim.state.q, q_before)


@pytest.mark.parametrize("data,why", [(b"\x00\x01\x00\x00\x01", "truncated"), (b"\x01\x00\x00\x00" + bytes(60), "CDR"),
                                      (b"\x00\x01\x00\x00" + bytes(12) + b"\xff\xff\x00\x00", "excitations")])
def test_malformed_command_bytes_are_refused_and_never_applied(lockstep, data, why):
    """The simulator takes /arm/command as raw CDR (arm_sim.cdr): bytes no MuscleCommand decodes to
    are refused with the reason, like a wrong-sized command."""
    sim, client = lockstep
    client.reset((0.0, 0.44))
    q_before = sim.sim.state.q.copy()
    client.command_pub.publish(data)
    assert wait_for(lambda: client.refusals, 5.0)
    assert "malformed MuscleCommand" in client.refusals[-1] and why in client.refusals[-1]
    assert sim.sim.refused == 1 and sim.sim.step == 0
    np.testing.assert_array_equal(sim.sim.state.q, q_before)


def test_episode_ends_in_the_goal_with_a_result_and_a_readable_bag(lockstep, tmp_path):
    sim, client = lockstep
    p = ArmParams()
    # A target at the start: the first (zero) command's state is in the goal set.
    res = client.reset(p.start_xy)
    eid = res.episode_id
    client.command(np.zeros(6), eid, 0)
    assert wait_for(lambda: client.results, 5.0)
    r = client.results[-1]
    assert r.reached and r.outcome == "reached" and r.steps == 1 and r.episode_id == eid
    assert r.cost == pytest.approx(-p.beta, abs=1e-15)
    episodes = bags.read_episodes(r.bag_path)
    assert len(episodes) == 1
    e = episodes[0]
    assert e.complete and e.steps == 1 and e.q.shape == (2, 2)
    assert e.result.cost == r.cost and e.result.reached and e.controller == "test"
    assert e.params() == p


def test_preempting_reset_ends_the_running_episode(lockstep):
    sim, client = lockstep
    first = client.reset((0.0, 0.44))
    client.command(np.full(6, 0.05), first.episode_id, 0)
    assert wait_for(lambda: sim.sim.step == 1, 5.0)
    second = client.reset((0.2, 0.5))
    assert second.episode_id == first.episode_id + 1
    assert wait_for(lambda: client.results, 5.0)
    r = client.results[-1]
    assert r.episode_id == first.episode_id and r.outcome == "preempted" and not r.reached
    e = bags.read_episodes(r.bag_path)[0]
    assert e.steps == 1 and e.result.outcome == "preempted"


def test_realtime_mode_steps_at_the_control_rate(ros_context, tmp_path):
    sim = make_sim(tmp_path, mode="realtime", control_rate=100.0)
    spin = Spinner(sim)
    client = Client("test_client")
    try:
        assert client.wait_for_simulator(10.0)
        res = client.reset((-0.3, 0.5))
        client.command(np.full(6, 0.02), res.episode_id)
        assert wait_for(lambda: len(client.states) > 5, 5.0)
        n0, t0 = len(client.states), time.monotonic()
        time.sleep(1.0)
        got = [m for m in client.states[n0:] if m.episode_id == res.episode_id]
        # The timer's period from the states' stamps: a loaded machine delays or skips some ticks (a
        # suite run here once saw 71 states in the second), but most come 10 ms apart.  The rate itself
        # is the benchmark's (benchmarks/bench_ros_loop.py), not a unit test's.
        stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in got])
        period_ms = float(np.median(np.diff(stamps))) / 1e6
        assert 8.0 <= period_ms <= 12.5, period_ms
        assert len(got) / (time.monotonic() - t0) <= 115.0 and len(got) >= 40, len(got)
        assert all(b.step > a.step for a, b in zip(got, got[1:]))
        # The one command is held: every step after the first counts as a missed deadline.
        assert sim.sim.missed_deadlines > 50
    finally:
        spin.stop()
        sim.shutdown()
        sim.destroy_node()
        client.close()


def test_published_states_are_the_bytes_and_stamps_the_bag_records(lockstep):
    """A running episode's ArmState is encoded once: what goes out on /arm/state is what its bag holds
    (stamp and bytes); only the last state, published after the episode ended, says episode 0."""
    from adaptive_reach.msg import ArmState
    from arm_sim import cdr, convert
    sim, client = lockstep
    raw = []
    client.node.create_subscription(ArmState, "arm/state", lambda data: raw.append(bytes(data)),
                                    convert.STATE_QOS, raw=True)
    time.sleep(0.5)          # the new reader matched
    res = client.reset((-0.1, 0.45))
    eid = res.episode_id
    for k in range(5):
        client.command(np.full(6, 0.1), eid, k)
        assert wait_for(lambda: any(cdr.decode_arm_state(d)["step"] == k + 1 for d in raw), 5.0)
    client.reset()           # ends it (cancelled): the bag closes
    assert wait_for(lambda: client.results and client.results[-1].episode_id == eid, 5.0)
    path = client.results[-1].bag_path
    bag = bags.read_bag_file(next(__import__("pathlib").Path(path).glob("*.mcap")), keep_raw=True)
    recorded = [(t, d) for topic, _, t, d in bag.raw if topic == "/arm/state"]
    published = {cdr.decode_arm_state(d)["step"]: d for d in raw if cdr.decode_arm_state(d)["episode_id"] == eid}
    assert len(recorded) == 6 and sorted(published) == list(range(6))
    for t, d in recorded:
        s = cdr.decode_arm_state(d)
        assert published[s["step"]] == d and s["stamp_ns"] == t
    assert res.state.header.stamp.sec * 1_000_000_000 + res.state.header.stamp.nanosec == recorded[0][0]


def test_startup_objects_are_frozen_out_of_the_collectors_reach():
    """run_node freezes what start-up created, so a full collection in the control loop walks only
    the loop's own objects (the 10-20 ms walk over ~40k start-up objects was a missed deadline)."""
    import gc
    from arm_sim import convert
    keep = [[i] for i in range(1000)]          # tracked objects alive "at start-up"
    try:
        frozen = convert.freeze_startup_objects()
        assert frozen == gc.get_freeze_count() and frozen >= len(keep)
        assert all(not any(o is k for o in gc.get_objects(generation=2)) for k in keep[:5])
    finally:
        gc.unfreeze()


def test_the_hot_path_clock_is_the_node_s_clock(ros_context):
    """convert.now_ns_function reads the node's ROS clock: system time while no /clock override is
    active (time.time_ns, between two get_clock().now() calls), the override's time (0 until a /clock
    message) with use_sim_time."""
    import rclpy
    from rclpy.parameter import Parameter
    from arm_sim import convert
    wall = rclpy.create_node("clock_test_wall")
    sim_time = rclpy.create_node("clock_test_sim", parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        now_ns = convert.now_ns_function(wall)
        for _ in range(100):
            a = wall.get_clock().now().nanoseconds
            b = now_ns()
            c = wall.get_clock().now().nanoseconds
            assert a <= b <= c
        assert sim_time.get_clock().ros_time_is_active
        assert convert.now_ns_function(sim_time)() == sim_time.get_clock().now().nanoseconds == 0
        # A switch after the function was made (use_sim_time set at run time) is followed at once.
        wall.set_parameters([Parameter("use_sim_time", value=True)])
        assert now_ns() == wall.get_clock().now().nanoseconds == 0
        wall.set_parameters([Parameter("use_sim_time", value=False)])
        a = time.time_ns()
        assert a <= now_ns() <= time.time_ns()
    finally:
        wall.destroy_node()
        sim_time.destroy_node()
