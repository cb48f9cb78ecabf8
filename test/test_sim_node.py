"""The simulator node over real DDS topics on loopback: reset, lockstep, realtime, bad commands, bags."""

import math
import time

import numpy as np
import pytest

from arm_sim import ArmParams, control_step, start_state
from arm_sim import bags
from conftest import Spinner, needs_ros, wait_for

pytestmark = [needs_ros, pytest.mark.ros]


def make_sim(rclpy, tmp_path, mode="lockstep", **extra):
    from rclpy.parameter import Parameter
    from arm_sim.node import ArmSimNode
    overrides = [Parameter("mode", value=mode), Parameter("bag_dir", value=str(tmp_path / "bags")),
                 Parameter("idle_rate", value=0.0)]
    overrides += [Parameter(k, value=v) for k, v in extra.items()]
    return ArmSimNode(parameter_overrides=overrides)


class Client:
    """A test-side node: reset service client, command publisher, state/result/refusal subscribers."""

    def __init__(self, rclpy):
        from std_msgs.msg import String
        from arm_sim import convert
        from adaptive_reach.msg import ArmState, EpisodeResult, MuscleCommand
        from adaptive_reach.srv import ResetArm
        self.node = rclpy.create_node("test_client")
        self.states, self.results, self.refusals = [], [], []
        self.node.create_subscription(ArmState, "arm/state", self.states.append, convert.STATE_QOS)
        self.node.create_subscription(EpisodeResult, "arm/episode_result", self.results.append,
                                      convert.RELIABLE)
        self.node.create_subscription(String, "arm/refused", lambda m: self.refusals.append(m.data),
                                      convert.RELIABLE)
        self.pub = self.node.create_publisher(MuscleCommand, "arm/command", convert.RELIABLE)
        self.reset_cli = self.node.create_client(ResetArm, "arm/reset")
        self.ResetArm = ResetArm
        self.convert = convert

    def wait_connected(self):
        assert self.reset_cli.wait_for_service(timeout_sec=10.0)
        assert wait_for(lambda: self.pub.get_subscription_count() > 0, 10.0)

    def reset(self, target=(math.nan, math.nan), controller="test"):
        req = self.ResetArm.Request()
        req.use_default_start = True
        req.target = self.convert.point(target)
        req.controller = controller
        fut = self.reset_cli.call_async(req)
        assert wait_for(fut.done, 10.0)
        return fut.result()

    def command(self, u, episode_id=0, step=0):
        self.pub.publish(self.convert.command_msg(self.node.get_clock().now().to_msg(), u, "test",
                                                  3, episode_id, step))


@pytest.fixture
def lockstep(ros_context, tmp_path):
    sim = make_sim(ros_context, tmp_path)
    client = Client(ros_context)
    spin = Spinner(sim, client.node)
    client.wait_connected()
    yield sim, client
    spin.stop()
    sim.shutdown()
    sim.destroy_node()
    client.node.destroy_node()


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
    sim = make_sim(ros_context, tmp_path, mode="realtime", control_rate=100.0)
    client = Client(ros_context)
    spin = Spinner(sim, client.node)
    try:
        client.wait_connected()
        res = client.reset((-0.3, 0.5))
        client.command(np.full(6, 0.02), res.episode_id)
        assert wait_for(lambda: len(client.states) > 5, 5.0)
        n0, t0 = len(client.states), time.monotonic()
        time.sleep(1.0)
        rate = (len(client.states) - n0) / (time.monotonic() - t0)
        assert 80.0 <= rate <= 115.0, rate
        # The one command is held: every step after the first counts as a missed deadline.
        assert sim.sim.missed_deadlines > 50
    finally:
        spin.stop()
        sim.shutdown()
        sim.destroy_node()
        client.node.destroy_node()
