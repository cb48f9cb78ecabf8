"""The live system on loopback: bringup's processes, goal, play (message for message), and a SIGKILL of
the simulator mid-recording leaving a readable or repairable bag while the other nodes keep running."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from arm_sim import bags
from conftest import ROOT, needs_ros

pytestmark = [needs_ros, pytest.mark.ros]


def test_play_replays_a_bag_message_for_message(ros_context, tmp_path):
    from adaptive_reach.msg import ArmState
    from conftest import Spinner
    from reach_cli.cmd_play import play, raw_messages
    bag = sorted((ROOT / "bags" / "demos_L").iterdir())[0]
    messages = raw_messages(bag, {"/arm/state"})
    got = []
    sub_node = ros_context.create_node("play_sink")
    sub_node.create_subscription(ArmState, "arm/state", got.append, 1000)
    spin = Spinner(sub_node)
    player = ros_context.create_node("player")
    try:
        assert play(player, messages, rate=1.0, wait=1.0) == len(messages)
        end = time.monotonic() + 10
        while len(got) < len(messages) and time.monotonic() < end:
            time.sleep(0.01)
        assert len(got) == len(messages)
        episode = bags.read_episodes(bag)[0]
        np.testing.assert_array_equal(np.array([m.q for m in got]), episode.q)
        assert [m.step for m in got] == list(range(len(messages)))
    finally:
        spin.stop()
        player.destroy_node()
        sub_node.destroy_node()


def test_bringup_goal_and_sigkill_of_the_simulator(tmp_path):
    from reach_cli.cmd_bringup import start_system
    from reach_cli.processes import loopback_env
    env = loopback_env(domain=150 + os.getpid() % 50)
    nodes = start_system("lockstep", str(ROOT / "policies" / "pi0.npz"), str(tmp_path / "bags" / "live"),
                         tuner=False, env=env)
    try:
        goal = subprocess.run([sys.executable, "-m", "reach_cli.main", "goal", "0.2", "0.5", "--controller",
                               "nops", "--timeout", "120"], env=env, capture_output=True, text=True, timeout=180,
                              cwd=ROOT)
        assert goal.returncode == 0, goal.stderr + goal.stdout
        assert "reached" in goal.stdout
        bad = subprocess.run([sys.executable, "-m", "reach_cli.main", "goal", "1.5", "1.5"], env=env,
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert bad.returncode != 0 and "reachable" in bad.stderr
        # Start a long policy episode to B (which the policy does not reach: it runs 200 steps) and kill
        # the simulator in the middle of it.
        sim = nodes[0]
        runner = subprocess.Popen([sys.executable, "-m", "reach_cli.main", "goal", "-0.3", "0.5", "--timeout",
                                   "20"], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        live = tmp_path / "bags" / "live"
        end = time.monotonic() + 60
        while time.monotonic() < end and len([p for p in live.glob("sim_*") if p.is_dir()]) < 2:
            time.sleep(0.01)
        time.sleep(0.2)
        sim.kill()
        runner.kill()
        runner.wait()
        assert all(n.alive() for n in nodes[1:]), "the other nodes must keep running"
        newest = sorted(p for p in live.glob("sim_*") if p.is_dir())[-1]
        try:
            eps = bags.read_episodes(newest)
        except bags.BagError:
            eps = bags.read_episodes(bags.repair_bag(newest))
        assert len(eps) == 1 and not eps[0].complete and eps[0].controller == "policy"
        assert eps[0].steps > 0, "chunks flushed before the kill must be readable"
        repaired = bags.repair_bag(newest)
        assert (repaired / "metadata.yaml").exists()
    finally:
        for n in nodes:
            n.stop()
