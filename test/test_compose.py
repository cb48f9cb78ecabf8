"""reach_ros.compose (old name arm_sim.compose): several nodes in one process (ros2 run
adaptive_reach compose ...; bringup, by default)."""

import os

import numpy as np
import pytest

from arm_sim import bags, make_target_sets, rollout
from helpers import ROOT, needs_ros


def test_node_names_are_checked_before_any_ros_starts():
    from arm_sim.compose import main, node_names
    assert node_names(["arm_sim", "xcsf_policy", "--ros-args", "-p", "arm_sim:mode:=lockstep"]) == \
        ["arm_sim", "xcsf_policy"]
    for argv, why in ((["--ros-args"], "no node"), (["arm_sim", "rviz"], "unknown node"),
                      (["arm_sim", "arm_sim"], "twice")):
        with pytest.raises(ValueError, match=why):
            node_names(argv)
    assert main(["compose", "nonsense"]) == 2


def test_compose_command_routes_each_parameter_to_its_node():
    from reach_cli.processes import compose_command
    cmd = compose_command({"arm_sim": {"mode": "lockstep", "record": False}, "xcsf_policy": {"policy_file": "p.npz"}})
    i = cmd.index("--ros-args")
    assert cmd[i - 2:i] == ["arm_sim", "xcsf_policy"]
    assert cmd[i + 1:] == ["-p", "arm_sim:mode:=lockstep", "-p", "arm_sim:record:=false",
                           "-p", "xcsf_policy:policy_file:=p.npz"]
    with pytest.raises(ValueError, match="unknown node"):
        compose_command({"rviz": {}})


@needs_ros
@pytest.mark.ros
def test_bringup_composes_the_lockstep_loop_and_separates_the_realtime_one(monkeypatch):
    """`adaptive-reach bringup`'s layout: the simulator and the policy node in one process in lockstep,
    in two in realtime; --compose / --separate choose it whatever the mode (start_system's process
    list is checked with NodeProcess stubbed: the processes themselves are tested below and in
    test_live)."""
    import argparse
    from reach_cli import cmd_bringup, processes
    started = []

    class Fake:
        def __init__(self, name, params=None, env=None, log_dir=None, composed=None, restart_params=None):
            self.name, self.pid = name, 0
            started.append(name)

    class Stop(Exception):
        pass

    monkeypatch.setattr(processes, "NodeProcess", Fake)
    # no probe for another system: its child process's wait would meet the patched time.sleep
    monkeypatch.setattr(cmd_bringup, "running_systems", lambda env=None, wait=2.0: [])
    monkeypatch.setattr(cmd_bringup.signal, "signal", lambda *a: None)
    monkeypatch.setattr(cmd_bringup.time, "sleep", lambda s: (_ for _ in ()).throw(Stop()))
    Fake.alive = lambda self: True
    Fake.stop = lambda self: 0
    composed = ["arm_sim+xcsf_policy", "nops_planner", "ceps_tuner"]
    separate = ["arm_sim", "nops_planner", "xcsf_policy", "ceps_tuner"]
    for argv, want in (([], separate), (["--mode", "lockstep"], composed), (["--compose"], composed),
                       (["--mode", "lockstep", "--separate"], separate)):
        p = argparse.ArgumentParser()
        cmd_bringup.add_arguments(p)
        started.clear()
        with pytest.raises(Stop):
            cmd_bringup.run(p.parse_args(argv))
        assert started == want, argv
    p = argparse.ArgumentParser()
    cmd_bringup.add_arguments(p)
    with pytest.raises(SystemExit):
        p.parse_args(["--compose", "--separate"])


@pytest.mark.slow
def test_bringup_compose_reaches_as_in_process_with_each_node_s_parameters(tmp_path):
    """bringup (its default): the simulator and the policy node in one process, the planner in its own.
    A Reach goal to an L target is reached with the in-process J; the bag lands in the simulator's
    bag_dir (its parameter) and records the policy file's version (the policy node's parameter)."""
    import rclpy
    from reach_cli.cmd_bringup import start_system
    from reach_cli.processes import loopback_env
    from xcsf_policy.policy import XCSFPolicy
    path = ROOT / "policies" / "pi_dagger.npz"
    policy = XCSFPolicy.load(path)
    L = make_target_sets(policy.params)["L"]
    res = rollout(policy.params, policy, L)
    b = int(np.flatnonzero(res.reached)[0])
    env = loopback_env(domain=int(os.environ["ROS_DOMAIN_ID"]))   # the suite's: no other node runs now
    live = tmp_path / "bags" / "live"
    nodes = start_system("lockstep", str(path), str(live), tuner=False, env=env, compose=True)
    assert [n.name for n in nodes] == ["arm_sim+xcsf_policy", "nops_planner"]
    old = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    rclpy.init()
    from reach_cli.ros_client import RosClient
    client = RosClient("test_compose_client")
    try:
        assert client.wait_for_simulator(30.0), nodes[0].log()
        ok, result = client.reach(L[b], controller="policy", timeout=60.0)
        assert ok and result.success, result
        assert result.result.cost == pytest.approx(float(res.J[b]), abs=1e-9)
        assert result.result.policy_version == 1 and result.result.controller == "policy"
        bag = result.result.bag_path
        assert bag.startswith(str(live)), bag
        eps = bags.read_episodes(bag)
        assert len(eps) == 1 and eps[0].complete and eps[0].steps == result.result.steps
        assert all(n.alive() for n in nodes)
    finally:
        client.close()
        rclpy.try_shutdown()
        if old is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = old
        codes = [n.stop() for n in nodes]
    assert codes[0] == 0, nodes[0].log()
