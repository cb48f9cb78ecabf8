"""The planner node over DDS on loopback: Reach to A through the simulator in lockstep equals the
in-process planner; unreachable and NaN goals are refused; in realtime at 100 Hz it reaches an L
target with fresh plans."""

import math

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets
from helpers import Spinner, make_sim, needs_ros

pytestmark = [needs_ros, pytest.mark.ros]


@pytest.fixture
def system(ros_context, tmp_path):
    from nops_planner.node import NOPSPlannerNode
    from reach_cli.ros_client import RosClient
    sim = make_sim(tmp_path, mode="lockstep")
    planner = NOPSPlannerNode()
    spin = Spinner(sim, planner)
    client = RosClient("test_planner_client")
    assert client.wait_for_simulator(10.0)
    yield sim, planner, client
    client.close()
    spin.stop()
    sim.shutdown()
    for n in (sim, planner):
        n.destroy_node()


def test_reach_A_over_ros_equals_the_in_process_planner(system):
    from nops_planner.nops import NOPSPlanner
    sim, planner, client = system
    p = ArmParams()
    A = make_target_sets(p)["A"]
    feedback = []
    ok, res = client.reach(A, controller="nops", feedback=lambda fb: feedback.append(fb.feedback))
    assert ok and res.success, res.message
    ref = NOPSPlanner(p).run(A)
    r = res.result
    assert r.reached and r.controller == "nops"
    assert r.steps == ref.commands.shape[0]
    assert r.cost == pytest.approx(ref.J, abs=1e-6)
    # feedback comes at most every 50 ms of wall time (its timing is tested on a fake clock in
    # test_policy_node): a fast lockstep episode may end before the first, a loaded machine may send
    # it late; what arrives must describe this episode
    assert all(1 <= fb.step <= r.steps and 0.0 <= fb.distance <= 0.2 for fb in feedback)
    assert not feedback or feedback[0].distance >= feedback[-1].distance
    ep = bags.read_episodes(r.bag_path)[0]
    np.testing.assert_allclose(ep.u, ref.commands, atol=1e-9)


@pytest.mark.parametrize("target", [(1.0, 1.0), (0.0, 0.0), (math.nan, 0.4)])
def test_unreachable_or_nan_goal_refused(system, target):
    sim, planner, client = system
    ok, why = client.reach(target, controller="nops")
    assert not ok and "rejected" in why
    assert sim.sim.episode_id == 0


def test_realtime_planner_reaches_an_L_target_with_fresh_plans(ros_context, tmp_path):
    # Realtime at 100 Hz: each state is answered by a re-plan from it within the deadline, else by
    # the last plan's next command (counted stale).  The compiled re-plans take a few ms, so most
    # commands are fresh on an idle machine; a loaded one misses more deadlines (the rate goal is
    # the benchmark's, not this test's): the test asks for the target reached with fresh plans.
    from rclpy.parameter import Parameter
    from nops_planner.node import NOPSPlannerNode
    from reach_cli.ros_client import RosClient
    sim = make_sim(tmp_path, mode="realtime")
    planner = NOPSPlannerNode(parameter_overrides=[Parameter("mode", value="realtime")])
    spin = Spinner(sim, planner)
    client = RosClient("test_realtime_client")
    try:
        assert client.wait_for_simulator(10.0)
        target = make_target_sets()["L"][1]
        ok, res = client.reach(target, controller="nops", timeout=60.0)
        assert ok, res
        r = res.result
        fresh, stale = planner.last_counts
        print(f"realtime NOPS to L[1]: {r.outcome} in {r.steps} steps, J={r.cost:+.5f}, "
              f"{fresh} fresh, {stale} stale, {r.missed_deadlines} missed deadlines")
        assert r.outcome == "reached" and r.reached
        assert fresh >= 1 and fresh + stale >= r.steps // 2
        assert r.missed_deadlines >= stale        # the planner's stale commands are counted
    finally:
        client.close()
        spin.stop()
        sim.shutdown()
        for n in (sim, planner):
            n.destroy_node()
