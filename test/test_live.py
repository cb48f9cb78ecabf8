"""The live system on loopback: bringup's processes, goal, play (message for message), and a SIGKILL of
the simulator mid-recording leaving a readable or repairable bag while the other nodes keep running."""

import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from arm_sim import bags
from helpers import ROOT, needs_ros

pytestmark = [needs_ros, pytest.mark.ros, pytest.mark.slow]   # the live system


def test_play_replays_a_bag_message_for_message(ros_context, tmp_path):
    from adaptive_reach.msg import ArmState
    from helpers import Spinner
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
                         tuner=False, env=env, compose=False)     # bringup --separate: the kill spares the rest
    assert [n.name for n in nodes] == ["arm_sim", "nops_planner", "xcsf_policy"]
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
            time.sleep(0.005)
        # Kill as soon as the episode's bag has grown past what its opening wrote (a chunk of states is
        # on disk): in lockstep the 200 steps take only ~0.2 s, so a fixed delay could outlast them.
        episode = sorted(p for p in live.glob("sim_*") if p.is_dir())[-1]
        sizes = []
        while time.monotonic() < end:
            size = sum(f.stat().st_size for f in episode.glob("*.mcap"))
            if sizes and size > sizes[0] > 0:
                break
            if size > 0 and not sizes:
                sizes.append(size)
            time.sleep(0.002)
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


def _goal(env, *argv, timeout=120):
    out = subprocess.run([sys.executable, "-m", "reach_cli.main", "goal", *argv, "--timeout", str(timeout)],
                         env=env, capture_output=True, text=True, timeout=timeout + 60, cwd=ROOT)
    # 0 reached; 3 the episode ran to its time limit (the policy before adaptation), with the hint
    assert out.returncode in (0, 3), out.stderr + out.stdout
    assert (out.returncode == 3) == ("not reached (timeout)" in out.stderr), out.stderr + out.stdout
    m = re.search(r"\((\w+) v(\d+)\).*J=([-+0-9.e]+)", out.stdout)
    assert m, out.stdout
    return m.group(1), int(m.group(2)), float(m.group(3))


def test_bringup_adapts_online_to_a_goal_on_B_and_its_J_improves(tmp_path):
    """The live system end to end: goals to A and B; B published on /goal is adapted to online by
    the tuner, the policy node takes the new version, and the next episode to B costs less."""
    from reach_cli.cmd_bringup import start_system
    from reach_cli.processes import loopback_env
    env = loopback_env(domain=100 + os.getpid() % 50)
    bag_dir = tmp_path / "bags" / "live"
    nodes = start_system("lockstep", str(ROOT / "policies" / "pi_dagger.npz"), str(bag_dir), env=env,
                         tuner_params={"iterations": 8})      # bringup's default: sim + policy composed
    assert [n.name for n in nodes] == ["arm_sim+xcsf_policy", "nops_planner", "ceps_tuner"]
    policy_node, tuner = nodes[0], nodes[2]

    def wait_for_log(node, mark, timeout=240):
        end = time.monotonic() + timeout
        while time.monotonic() < end and mark not in node.log():
            assert all(n.alive() for n in nodes), "a node died"
            time.sleep(0.2)
        return mark in node.log()

    try:
        assert wait_for_log(tuner, "ceps_tuner ready", 60)
        ctl, _, _ = _goal(env, "0.2", "0.5")                 # Reach actions: results are certain
        assert ctl == "policy"
        ctl, v0, j_before = _goal(env, "-0.3", "0.5")
        assert ctl == "policy"
        # B on /goal, as RViz's Publish Point sends it: the policy drives an episode, the tuner queues B.
        # One publication must reach both: `goal --topic` waits until every /goal subscriber has matched.
        sent = subprocess.run([sys.executable, "-m", "reach_cli.main", "goal", "-0.3", "0.5", "--topic",
                               "--timeout", "30"], env=env, capture_output=True, text=True, timeout=90, cwd=ROOT)
        # pi_dagger does not reach B before adaptation: the episode ends at its time limit (exit 3)
        assert sent.returncode in (0, 3), sent.stderr + sent.stdout
        assert "warning" not in sent.stderr, sent.stderr
        assert wait_for_log(tuner, "queued for adaptation", 15), (sent.stdout, tuner.log()[-2000:])
        time.sleep(1.0)
        assert tuner.log().count("queued for adaptation") == 1     # /goal and its relay: queued once
        assert wait_for_log(tuner, "adapt (-0.300, 0.500)"), tuner.log()[-2000:]
        log = tuner.log().split("adapt (-0.300, 0.500)")[-1]
        assert "accepted as version" in log, log
        assert wait_for_log(policy_node, "staged", 20)         # the policy node took the PolicyParameters
        ctl, v1, j_after = _goal(env, "-0.3", "0.5")
        assert v1 > v0 and j_after < j_before, (v0, j_before, v1, j_after)
        newest = sorted(p for p in bag_dir.glob("sim_*") if p.is_dir())[-1]
        eps = bags.read_episodes(newest)
        assert eps[-1].complete and eps[-1].policy_version == v1
    finally:
        for n in nodes:
            n.stop()
