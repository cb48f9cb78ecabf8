"""Every /goal ends where its senders look, on /arm/episode_result, on loopback: a /goal whose
episode never starts (the simulator does not answer /arm/reset, or is not there at all) gets an
EpisodeResult from the controller (episode 0, outcome aborted, nothing measured); a /goal whose
episode the simulator runs gets none from the controller (the simulator's own result ends it)."""

import math
import time

import numpy as np
import pytest

from arm_sim import ArmParams
from helpers import needs_ros

pytestmark = [needs_ros, pytest.mark.ros]

TARGET = (0.05, 0.42)


class _Loopback:
    """A ReachServer on its own node (the policy node's /goal handling), a sender node that
    publishes /goal and collects /arm/episode_result, and optionally a simulator stand-in node
    serving /arm/reset that is never spun (a frozen simulator: requests arrive, no reply goes)."""

    def __init__(self, rclpy, frozen_sim: bool):
        from rclpy.executors import SingleThreadedExecutor
        from geometry_msgs.msg import PointStamped
        from adaptive_reach.msg import EpisodeResult
        from adaptive_reach.srv import ResetArm
        from arm_sim import convert, reach_server

        self.node = rclpy.create_node("goal_endings_policy")
        self.sender = rclpy.create_node("goal_endings_sender")
        self.sim = rclpy.create_node("goal_endings_frozen_sim") if frozen_sim else None
        self.requests: list = []
        if self.sim is not None:
            def serve(req, resp):
                self.requests.append(req)
                resp.success, resp.message = False, "stand-in"
                return resp
            self.sim.create_service(ResetArm, "arm/reset", serve)
        self.server = reach_server.ReachServer(self.node, ArmParams(), "policy",
                                               start=lambda t: None,
                                               command=lambda s: np.full(6, 0.25), action=False)
        self.results: list = []
        self.result_sub = self.sender.create_subscription(EpisodeResult, "arm/episode_result",
                                                          self.results.append, convert.RELIABLE)
        self.goal_pub = self.sender.create_publisher(PointStamped, "goal", convert.RELIABLE)
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        self.ex.add_node(self.sender)
        assert self.spin_until(lambda: self.goal_pub.get_subscription_count() > 0, 10.0)
        # the controller's /arm/episode_result publisher matched (it had none before)
        self.spin_until(lambda: self.result_sub.get_publisher_count() > 0, 3.0)

    def spin_until(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not predicate() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
        return bool(predicate())

    def send_goal(self, xy=TARGET):
        from geometry_msgs.msg import PointStamped
        msg = PointStamped()
        msg.header.frame_id = "world"
        msg.point.x, msg.point.y = float(xy[0]), float(xy[1])
        self.goal_pub.publish(msg)

    def close(self):
        self.ex.shutdown(timeout_sec=5)
        for n in (self.node, self.sender, self.sim):
            if n is not None:
                n.destroy_node()


def _assert_not_started(r):
    assert r.controller == "policy" and r.outcome == "aborted" and not r.reached
    assert r.episode_id == 0 and r.steps == 0 and r.bag_path == ""
    assert math.isclose(r.target.x, TARGET[0]) and math.isclose(r.target.y, TARGET[1])
    assert math.isnan(r.cost) and math.isnan(r.final_distance)


def test_a_goal_the_frozen_simulator_never_answers_ends_aborted_on_the_result_topic(ros_context,
                                                                                     monkeypatch):
    """The chaos soak's goal without an end: the simulator (stopped, or restarting) does not answer
    /arm/reset.  The reset is sent RESET_ATTEMPTS times, then the /goal ends with an EpisodeResult
    the sender sees, and the controller is free for the next goal."""
    from arm_sim import reach_server
    monkeypatch.setattr(reach_server, "RESET_REPLY_TIMEOUT", 0.2)
    lb = _Loopback(ros_context, frozen_sim=True)
    try:
        assert lb.spin_until(lb.server.reset_cli.service_is_ready, 10.0)
        lb.send_goal()
        assert lb.spin_until(lambda: lb.results, 10.0), "the /goal never ended"
        assert len(lb.results) == 1
        _assert_not_started(lb.results[0])
        assert lb.server.active is None
        # the simulator did get every request (it just never replied)
        from rclpy.executors import SingleThreadedExecutor
        sim_ex = SingleThreadedExecutor()
        sim_ex.add_node(lb.sim)
        end = time.monotonic() + 5.0
        while len(lb.requests) < reach_server.RESET_ATTEMPTS and time.monotonic() < end:
            sim_ex.spin_once(timeout_sec=0.05)
        sim_ex.shutdown(timeout_sec=5)
        assert len(lb.requests) == reach_server.RESET_ATTEMPTS
        # the controller's own subscription skips that result: the arm's last episode is unchanged
        assert lb.server.last_result_episode == -1
    finally:
        lb.close()


def test_a_goal_without_a_simulator_ends_aborted_on_the_result_topic(ros_context, monkeypatch):
    """No /arm/reset server at all (the simulator is dead): after SIM_WAIT_TIMEOUT the /goal ends
    with an EpisodeResult the sender sees."""
    from arm_sim import reach_server
    monkeypatch.setattr(reach_server, "SIM_WAIT_TIMEOUT", 0.3, raising=False)
    lb = _Loopback(ros_context, frozen_sim=False)
    try:
        lb.send_goal()
        assert lb.spin_until(lambda: lb.results, 10.0), "the /goal never ended"
        assert len(lb.results) == 1
        _assert_not_started(lb.results[0])
    finally:
        lb.close()


def test_a_goal_pre_empted_before_its_episode_started_ends_pre_empted(ros_context, monkeypatch):
    """A /goal taken while the simulator is missing and pre-empted by a newer one before any reset
    was sent: it ends with outcome preempted (episode 0), the newer one with its own end."""
    from arm_sim import reach_server
    monkeypatch.setattr(reach_server, "SIM_WAIT_TIMEOUT", 0.5, raising=False)
    lb = _Loopback(ros_context, frozen_sim=False)
    try:
        lb.send_goal()
        assert lb.spin_until(lambda: lb.server.active is not None, 5.0)
        lb.send_goal((0.0, 0.4))
        assert lb.spin_until(lambda: len(lb.results) >= 2, 10.0)
        first, second = lb.results[:2]
        assert first.outcome == "preempted" and first.episode_id == 0
        assert math.isclose(first.target.x, TARGET[0]) and math.isclose(first.target.y, TARGET[1])
        assert second.outcome == "aborted" and second.episode_id == 0
        assert math.isclose(second.target.y, 0.4)
    finally:
        lb.close()


def test_a_goal_whose_episode_runs_gets_no_result_from_the_controller(ros_context):
    """The simulator answers: the episode starts (an episode id from the reply) and the controller
    publishes nothing on /arm/episode_result, neither while it runs nor when its result comes."""
    from adaptive_reach.msg import EpisodeResult
    from arm_sim import convert
    from test_policy_node import _ResetClient
    lb = _Loopback(ros_context, frozen_sim=False)
    try:
        lb.server.reset_cli = _ResetClient(answer_from=1)
        lb.send_goal()
        assert lb.spin_until(lambda: lb.server.active is not None
                             and lb.server.active.episode_id > 0, 5.0)
        eid = lb.server.active.episode_id
        done = lb.server.active.done
        r = EpisodeResult(controller="policy", episode_id=eid, outcome="reached", reached=True,
                          target=convert.point(TARGET))
        lb.server.result_callback(r)             # the simulator's result, as it arrives
        assert done.done() and lb.server.active is None
        lb.spin_until(lambda: lb.results, 0.5)
        assert lb.results == []
    finally:
        lb.close()
