"""The policy node over DDS on loopback: a /goal is reached as in process, a PolicyParameters update
changes the commands and the version, bad goals and bad updates are refused, a newer goal pre-empts."""

import math
import time
from pathlib import Path

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout
from helpers import ROOT, Spinner, make_sim, needs_ros

pytestmark = [needs_ros, pytest.mark.ros]
POLICY = ROOT / "policies" / "pi0.npz"


@pytest.fixture
def system(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from reach_cli.ros_client import RosClient
    from xcsf_policy.node import XCSFPolicyNode
    sim = make_sim(tmp_path, mode="lockstep")
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                              Parameter("save_dir", value=str(tmp_path / "saved"))])
    spin = Spinner(sim, pol)
    client = RosClient("test_policy_client")
    assert client.wait_for_simulator(10.0)
    yield sim, pol, client
    client.close()
    spin.stop()
    sim.shutdown()
    for n in (sim, pol):
        n.destroy_node()


def reached_target():
    """An L target the shipped policy reaches in process (the node must do the same over ROS)."""
    from xcsf_policy.policy import XCSFPolicy
    policy = XCSFPolicy.load(POLICY)
    L = make_target_sets(policy.params)["L"]
    res = rollout(policy.params, policy, L)
    assert res.reached.any(), "the shipped policy reaches no L target"
    b = int(np.flatnonzero(res.reached)[0])
    return L[b], float(res.J[b]), policy


def test_goal_topic_episode_is_reached_as_in_process(system):
    from geometry_msgs.msg import PointStamped
    sim, pol, client = system
    target, J, _ = reached_target()
    relayed = []
    client.node.create_subscription(PointStamped, "xcsf_policy/goal_accepted", relayed.append, 10)
    time.sleep(0.5)
    n = len(client.results)
    client.publish_goal(target)
    assert client.wait(lambda: len(client.results) > n, 20.0)
    r = client.results[-1]
    assert r.controller == "policy" and r.reached
    assert r.cost == pytest.approx(J, abs=1e-9)
    assert bags.read_episodes(r.bag_path)[0].complete
    # the goal the node drove is relayed as received (the tuner listens there too)
    assert client.wait(lambda: relayed, 5.0)
    assert (relayed[0].point.x, relayed[0].point.y) == (target[0], target[1])


@pytest.mark.slow
def test_reach_action_and_parameter_update_change_commands_and_version(system):
    from adaptive_reach.msg import PolicyParameters
    from arm_sim import convert
    sim, pol, client = system
    target, J, policy = reached_target()
    ok, res = client.reach(target, controller="policy")
    assert ok and res.success and res.result.policy_version == policy.version
    e0 = bags.read_episodes(res.result.bag_path)[0]
    pub = client.node.create_publisher(PolicyParameters, "policy/parameters", convert.RELIABLE)
    assert client.wait(lambda: pub.get_subscription_count() > 0, 10.0)
    msg = PolicyParameters()
    msg.policy_version = policy.version + 1
    msg.base_version = policy.version
    msg.sparse = False
    msg.theta = (policy.get_param_vector() * 0.5).tolist()
    msg.source = "test"
    pub.publish(msg)
    assert client.wait(lambda: pol.runtime.version == policy.version + 1, 10.0)
    ok, res2 = client.reach(target, controller="policy")
    assert ok and res2.result.policy_version == policy.version + 1
    e1 = bags.read_episodes(res2.result.bag_path)[0]
    assert not np.allclose(e0.u[:5], e1.u[:5])     # halved weights, other commands
    # A wrong-sized or NaN update is refused and changes nothing.
    bad = PolicyParameters()
    bad.policy_version = policy.version + 2
    bad.theta = [0.0] * 5
    pub.publish(bad)
    nan = PolicyParameters()
    nan.policy_version = policy.version + 3
    nan.theta = [math.nan] * policy.n_params
    pub.publish(nan)
    client.wait(lambda: False, 0.5)
    assert pol.runtime.version == policy.version + 1


def test_bad_goals_refused_and_a_newer_goal_preempts(system):
    sim, pol, client = system
    ok, why = client.reach((2.0, 2.0), controller="policy")
    assert not ok
    client.publish_goal((math.nan, 0.3))
    client.wait(lambda: False, 0.3)
    assert sim.sim.episode_id == 0
    L = make_target_sets(ArmParams())["L"]
    client.publish_goal(L[0])
    client.publish_goal(L[1])
    assert client.wait(lambda: len(client.results) >= 2, 30.0)
    first, second = client.results[0], client.results[1]
    assert first.outcome == "preempted" and first.episode_id < second.episode_id
    np.testing.assert_allclose([second.target.x, second.target.y], L[1])


def test_save_service_writes_the_running_policy(system, tmp_path):
    from adaptive_reach.srv import SavePolicy
    from xcsf_policy.policy import XCSFPolicy
    sim, pol, client = system
    cli = client.node.create_client(SavePolicy, "xcsf_policy/save")
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(SavePolicy.Request(path=str(tmp_path / "saved.npz")))
    assert client.wait(fut.done, 10.0)
    r = fut.result()
    assert r.success and Path(r.path).exists()
    back = XCSFPolicy.load(r.path)
    np.testing.assert_array_equal(back.get_param_vector(), pol.runtime.policy.get_param_vector())


def test_reach_time_limit_ends_the_episode_after_that_much_simulated_time(system):
    sim, pol, client = system
    B = make_target_sets()["B"]                # pi0 does not reach B: it would run T_max
    ok, res = client.reach(B, controller="policy", time_limit=0.1)
    assert ok, res
    r = res.result
    assert r.outcome == "time_limit" and not r.reached and "time limit" in res.message
    assert r.steps == round(0.1 / ArmParams().dt_control)
    assert not res.success


def test_malformed_state_bytes_are_ignored_and_the_episode_goes_on(system):
    """The controllers take /arm/state as raw CDR (arm_sim.cdr): bytes that are no ArmState are logged
    and dropped, nothing is commanded from them, and the next real state is answered as usual."""
    from adaptive_reach.msg import ArmState
    from arm_sim import convert
    sim, pol, client = system
    target, J, _ = reached_target()
    junk = client.node.create_publisher(ArmState, "arm/state", convert.STATE_QOS)
    assert client.wait(lambda: junk.get_subscription_count() >= 1, 5.0)
    commands = []
    pol.reach.command_pub.publish = lambda data, _p=pol.reach.command_pub.publish: (commands.append(data),
                                                                                   _p(data))
    for data in (b"", b"\x00\x01\x00\x00garbage", b"\x01\x00\x00\x00" + bytes(200)):
        junk.publish(data)
    time.sleep(0.3)
    assert commands == [] and pol.reach.active is None
    n = len(client.results)
    client.publish_goal(target)
    assert client.wait(lambda: len(client.results) > n, 20.0)
    assert client.results[-1].reached and client.results[-1].cost == pytest.approx(J, abs=1e-9)
    assert len(commands) == client.results[-1].steps


def test_finished_goals_are_dropped_after_the_result_timeout(system):
    """The Reach server keeps a finished goal (in the status array every client parses at every goal
    change) for RESULT_TIMEOUT s, not rclpy's 15 minutes: back-to-back goals stay as cheap as the first."""
    from arm_sim.reach_server import RESULT_TIMEOUT
    sim, pol, client = system
    target, _, _ = reached_target()
    t0 = time.monotonic()       # before the goal: it ends later, and is kept RESULT_TIMEOUT s from there
    ok, res = client.reach(target, controller="policy")
    assert ok and res.success
    assert len(pol.reach.action._goal_handles) == 1         # still there for a late result request
    assert client.wait(lambda: not pol.reach.action._goal_handles, RESULT_TIMEOUT + 5.0)
    assert time.monotonic() - t0 >= RESULT_TIMEOUT


def test_the_workspace_policy_reaches_a_T_target_over_ROS_as_in_process(ros_context, tmp_path):
    """policies/pi_workspace.npz (relative inputs) in the node: a T target its in-process rollout
    reaches is reached over ROS with the same J."""
    from rclpy.parameter import Parameter
    from reach_cli.ros_client import RosClient
    from xcsf_policy.node import XCSFPolicyNode
    from xcsf_policy.policy import XCSFPolicy
    path = ROOT / "policies" / "pi_workspace.npz"
    policy = XCSFPolicy.load(path)
    assert policy.settings.relative
    T = make_target_sets(policy.params)["T"]
    res = rollout(policy.params, policy, T)
    b = int(np.flatnonzero(res.reached)[len(np.flatnonzero(res.reached)) // 2])
    sim = make_sim(tmp_path, mode="lockstep")
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(path))])
    spin = Spinner(sim, pol)
    client = RosClient("test_workspace_client")
    try:
        assert client.wait_for_simulator(10.0)
        time.sleep(0.5)
        n = len(client.results)
        client.publish_goal(T[b])
        assert client.wait(lambda: len(client.results) > n, 20.0)
        r = client.results[-1]
        assert r.controller == "policy" and r.reached
        assert r.cost == pytest.approx(float(res.J[b]), abs=1e-9)
    finally:
        client.close()
        spin.stop()
        sim.shutdown()
        for node in (sim, pol):
            node.destroy_node()


def test_reach_feedback_comes_one_period_into_the_episode_then_once_a_period(ros_context, monkeypatch):
    """ReachServer's feedback: none with the step-0 command, then at most one per FEEDBACK_PERIOD of
    wall time (each wakes every action client's process), with the step's distance and time."""
    import types
    from rclpy.task import Future
    from arm_sim import reach_server
    node = ros_context.create_node("feedback_test")
    clock = {"t": 100.0}
    monkeypatch.setattr(reach_server, "time", types.SimpleNamespace(monotonic=lambda: clock["t"]))
    sent = []

    class Handle:
        def publish_feedback(self, fb):
            sent.append((fb.step, fb.distance, fb.elapsed))
    try:
        server = reach_server.ReachServer(node, ArmParams(), "policy", start=lambda t: None,
                                          command=lambda s: np.full(6, 0.5), action=False, goal_topic=False)
        target = np.array([0.0, 0.4])
        server.active = reach_server._Active(episode_id=3, target=target, done=Future(),
                                             command=lambda s: np.full(6, 2.0), controller="policy",
                                             goal_handle=Handle())
        period = reach_server.FEEDBACK_PERIOD
        for step in range(12):
            server._send({"step": step, "hand": np.array([0.0, 0.3])})
            clock["t"] += period / 4
        # steps 0..11 at t = 100 + step * period / 4: feedback at steps 4 and 8 only
        assert [s for s, _, _ in sent] == [4, 8]
        assert sent[0][1] == pytest.approx(0.1) and sent[0][2] == pytest.approx(4 * ArmParams().dt_control)
    finally:
        node.destroy_node()


class _ResetClient:
    """A stand-in for ReachServer.reset_cli: replies (success, episode 7 + its request number, a
    step-0 ArmState) from request number answer_from on; earlier requests never get a reply."""

    def __init__(self, answer_from: int = 10 ** 9):
        self.requests, self.removed, self.answer_from = [], [], answer_from

    def service_is_ready(self):
        return True

    def call_async(self, req):
        from rclpy.task import Future
        from adaptive_reach.msg import ArmState
        from adaptive_reach.srv import ResetArm
        fut = Future()
        self.requests.append(fut)
        if len(self.requests) >= self.answer_from:
            resp = ResetArm.Response(success=True, episode_id=7 + len(self.requests), state=ArmState())
            resp.state.episode_id, resp.state.step = resp.episode_id, 0
            fut.set_result(resp)
        return fut

    def remove_pending_request(self, fut):
        self.removed.append(fut)


def _bare_reach_server(node, client):
    """A ReachServer on node (no action, no /goal) whose reset client is client and whose published
    commands are collected, decoded, in the returned list."""
    from arm_sim import cdr, reach_server
    server = reach_server.ReachServer(node, ArmParams(), "policy", start=lambda t: None,
                                      command=lambda s: np.full(6, 0.25), action=False, goal_topic=False)
    sent = []
    server.command_pub.publish = lambda data: sent.append(cdr.decode_muscle_command(data))
    server.reset_cli = client
    return server, sent


def test_a_lost_reset_reply_is_asked_for_again(ros_context, monkeypatch):
    """rmw_fastrtps may drop the simulator's /arm/reset reply to a client it has not matched yet: the
    ReachServer sends the reset again after RESET_REPLY_TIMEOUT (that episode is pre-empted by the new
    one), ignores a late reply to the first request, and ends the goal after RESET_ATTEMPTS."""
    from rclpy.executors import SingleThreadedExecutor
    from adaptive_reach.msg import ArmState
    from adaptive_reach.srv import ResetArm
    from arm_sim import reach_server
    monkeypatch.setattr(reach_server, "RESET_REPLY_TIMEOUT", 0.1)
    node = ros_context.create_node("reset_retry_test")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        client = _ResetClient(answer_from=2)                  # the first reply is lost
        server, sent = _bare_reach_server(node, client)
        done = server.start_episode(np.array([0.0, 0.4]))
        end = time.monotonic() + 5.0
        while not sent and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert len(client.requests) == 2 and client.removed == [client.requests[0]]
        assert server.active is not None and server.active.episode_id == 9 and len(sent) == 1
        # The first request's reply arriving late changes nothing.
        first = ResetArm.Response(success=True, episode_id=8, state=ArmState())
        client.requests[0].set_result(first)
        assert server.active.episode_id == 9 and len(sent) == 1 and not done.done()
        # No reply at all: the goal ends after RESET_ATTEMPTS requests, with a reason.
        server.active = None
        server.reset_cli = client = _ResetClient()            # no reply at all
        done = server.start_episode(np.array([0.0, 0.4]))
        end = time.monotonic() + 5.0
        while not done.done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert done.done() and done.result()[0] is None and "no /arm/reset reply" in done.result()[1]
        assert len(client.requests) == reach_server.RESET_ATTEMPTS and server.active is None
    finally:
        ex.shutdown(timeout_sec=5)
        node.destroy_node()


def test_an_episode_starts_from_its_first_state_before_the_reset_reply(ros_context, monkeypatch):
    """The simulator publishes an episode's step-0 state before its /arm/reset reply: with one reset
    in flight, a step-0 state of a new episode at the goal's target is answered at once (no round
    trip through the reply); a lost reply is then not sent again; a reply naming another episode
    wins, and a state at another target is not taken."""
    from rclpy.executors import SingleThreadedExecutor
    from arm_sim import cdr, reach_server
    monkeypatch.setattr(reach_server, "RESET_REPLY_TIMEOUT", 0.1)
    node = ros_context.create_node("first_state_test")

    def state(episode, step, target):
        return cdr.encode_arm_state(1, np.zeros(2), np.zeros(2), np.zeros(6), np.array([0.0, 0.3]),
                                    np.zeros(2), np.asarray(target, dtype=float), episode, step, False)

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        client = _ResetClient()                               # no reply unless given below
        server, sent = _bare_reach_server(node, client)
        target = np.array([0.05, 0.42])
        done = server.start_episode(target)
        server.state_callback(state(4, 0, [0.1, 0.4]))          # another target: not ours
        assert not sent and server.active.episode_id < 0
        server.state_callback(state(5, 0, target))
        assert server.active.episode_id == 5 and [(c.episode_id, c.step) for c in sent] == [(5, 0)]
        server.state_callback(state(5, 1, target))
        assert [(c.episode_id, c.step) for c in sent][-1] == (5, 1)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert len(client.requests) == 1 and client.removed == client.requests    # not sent again
        assert not done.done() and server.active.episode_id == 5
        # A reply that names another episode is followed (its first state answered again).
        from adaptive_reach.msg import ArmState
        from adaptive_reach.srv import ResetArm
        resp = ResetArm.Response(success=True, episode_id=6, state=ArmState())
        resp.state.episode_id = 6
        client.requests[0].set_result(resp)                   # the reply came after all
        assert server.active.episode_id == 6 and [(c.episode_id, c.step) for c in sent][-1] == (6, 0)
    finally:
        ex.shutdown(timeout_sec=5)
        node.destroy_node()


def test_a_pre_empted_goal_s_lost_reset_reply_is_dropped(ros_context, monkeypatch):
    """A goal pre-empted while its reset's reply is lost: the request is dropped after
    RESET_REPLY_TIMEOUT and not sent again, and the next goal's episode starts from its first state
    (only its own reset is in flight)."""
    from rclpy.executors import SingleThreadedExecutor
    from arm_sim import cdr, reach_server
    monkeypatch.setattr(reach_server, "RESET_REPLY_TIMEOUT", 0.1)
    node = ros_context.create_node("preempted_reset_test")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        client = _ResetClient()
        server, sent = _bare_reach_server(node, client)
        first = server.start_episode(np.array([0.0, 0.4]))
        second = server.start_episode(np.array([0.05, 0.42]))
        assert first.done() and "preempted" in first.result()[1]
        end = time.monotonic() + 5.0
        while len(client.requests) < 3 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)
        # Both requests dropped; only the running goal's was sent again (it had no reply either).
        assert client.removed == client.requests[:2] and len(client.requests) == 3
        data = cdr.encode_arm_state(1, np.zeros(2), np.zeros(2), np.zeros(6), np.array([0.0, 0.3]),
                                    np.zeros(2), np.array([0.05, 0.42]), 12, 0, False)
        server.state_callback(data)
        assert server.active.episode_id == 12 and [(c.episode_id, c.step) for c in sent] == [(12, 0)]
        assert not second.done()
    finally:
        ex.shutdown(timeout_sec=5)
        node.destroy_node()
