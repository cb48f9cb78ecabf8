"""bringup's supervisor: the respawn backoff and give-up rule (known answers on stand-in processes), and
on loopback: a SIGKILLed simulator restarted, its cut episode ended as aborted for the controller that
drove it and the episode ids continued; a restarted policy node running the latest saved version; a
restarted tuner sending a version it saved but never published, numbering past it."""

import ast
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers import ROOT, needs_ros
from reach_cli.processes import Supervisor


class FakeProc:
    def __init__(self):
        self.returncode = None
        self.pid = 4242

    def poll(self):
        return self.returncode


class FakeNode:
    """A NodeProcess stand-in whose deaths the test decides."""

    def __init__(self, name, clock):
        self.name, self.clock = name, clock
        self.proc = FakeProc()
        self.pid = self.proc.pid
        self.started_at = clock()
        self.restarted = 0

    def alive(self):
        return self.proc.returncode is None

    def die(self, code=-9):
        self.proc.returncode = code

    def restart(self):
        self.proc = FakeProc()
        self.started_at = self.clock()
        self.restarted += 1

    def run_log(self):
        return "the node's last words"


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def _drive(sup, clock, node, lifetime):
    """Let node die after `lifetime` s of each run; returns the delays before each restart."""
    delays = []
    clock.t += lifetime
    node.die()
    sup.poll()
    died = clock.t
    while not node.alive() and node.name not in sup.gave_up:
        clock.t += 0.05
        sup.poll()
    if node.alive():
        delays.append(round(clock.t - died, 2))
    return delays


def test_backoff_doubles_to_its_cap_resets_after_a_healthy_minute_and_gives_up():
    clock, lines = Clock(), []
    node = FakeNode("arm_sim", clock)
    sup = Supervisor([node], log=lines.append, clock=clock, max_restarts=7)
    delays = []
    for _ in range(7):
        delays += _drive(sup, clock, node, lifetime=1.0)
    # 0.5 s, doubling, at most 8 s (the poll grid adds < 0.05 s)
    assert [round(d * 2) / 2 for d in delays] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    assert node.restarted == 7 and sup.restarts["arm_sim"] == 7
    assert sum("restarting it in" in ln for ln in lines) == 7
    assert sum(re.search(r"arm_sim restarted \(pid \d+\)", ln) is not None for ln in lines) == 7
    assert "killed by signal 9" in lines[0]
    # the eighth quick death in a row: given up on, logged with the node's log
    assert _drive(sup, clock, node, lifetime=1.0) == []
    assert sup.gave_up == ["arm_sim"] and sup.poll() == ["arm_sim"]
    assert "giving up on it" in lines[-1] and "the node's last words" in lines[-1]


def test_a_healthy_run_resets_the_backoff():
    clock, lines = Clock(), []
    node = FakeNode("xcsf_policy", clock)
    sup = Supervisor([node], log=lines.append, clock=clock)
    d = []
    for lifetime in (1.0, 1.0, 1.0, 61.0, 1.0):
        d += _drive(sup, clock, node, lifetime)
    assert [round(x * 2) / 2 for x in d] == [0.5, 1.0, 2.0, 0.5, 1.0]
    assert "exit code" not in lines[0]
    node.die(code=3)
    sup.poll()
    assert "exit code 3" in lines[-1]


def test_a_running_node_is_left_alone_and_bad_settings_are_refused():
    clock = Clock()
    node = FakeNode("nops_planner", clock)
    sup = Supervisor([node], log=lambda s: None, clock=clock)
    clock.t += 100
    assert sup.poll() == [] and node.restarted == 0
    with pytest.raises(ValueError):
        Supervisor([node], delay=0)
    with pytest.raises(ValueError):
        Supervisor([node], delay=2, delay_max=1)


def test_restart_adds_the_resume_parameters(tmp_path):
    from reach_cli.processes import NodeProcess
    # a real child process (python -m arm_sim.compose ... dies at once without ROS arguments it can
    # use? no: it is killed here) to check the command lines of start and restart
    n = NodeProcess("arm_sim+xcsf_policy", log_dir=tmp_path,
                    composed={"arm_sim": {"mode": "lockstep"}, "xcsf_policy": {"policy_file": "x.npz"}},
                    restart_params={"arm_sim": {"resume": True},
                                    "xcsf_policy": {"resume": True, "resume_min_version": 7}})
    try:
        assert "arm_sim:resume:=true" not in n.cmd
        n.kill()
        n.restart()
        assert "arm_sim:resume:=true" in n.cmd and "xcsf_policy:resume_min_version:=7" in n.cmd
        assert "xcsf_policy:policy_file:=x.npz" in n.cmd and n.starts == 2
        log = (tmp_path / "arm_sim+xcsf_policy.log").read_text()
        assert "==== arm_sim+xcsf_policy started" in log and "==== arm_sim+xcsf_policy restarted (1)" in log
        with pytest.raises(RuntimeError):
            n.restart()         # still running
    finally:
        n.kill()


def test_the_launch_file_respawns_every_node():
    tree = ast.parse((ROOT / "launch" / "adaptive_reach.launch.py").read_text())
    nodes = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "Node"]
    assert len(nodes) == 4
    for c in nodes:
        kw = {k.arg: k.value for k in c.keywords}
        assert isinstance(kw.get("respawn"), ast.Constant) and kw["respawn"].value is True
        assert "respawn_delay" in kw


@needs_ros
def test_latest_saved_policy_skips_damaged_and_foreign_files(tmp_path):
    from xcsf_policy.node import latest_saved_policy
    from xcsf_policy.policy import XCSFPolicy
    pi = XCSFPolicy.load(ROOT / "policies" / "pi0.npz")
    for v in (pi.version + 3, pi.version + 5):
        p = pi.copy()
        p.version = v
        p.save(tmp_path / f"policy_v{v:04d}.npz")
    (tmp_path / f"policy_v{pi.version + 9:04d}.npz").write_bytes(b"PK\x03\x04 not a policy")
    got, path = latest_saved_policy(tmp_path, 0, like=pi)
    assert got.version == pi.version + 5 and path.name == f"policy_v{pi.version + 5:04d}.npz"
    assert latest_saved_policy(tmp_path, pi.version + 6, like=pi) == (None, None)
    assert latest_saved_policy(tmp_path / "missing", 0) == (None, None)


# ---------------------------------------------------------------------------------------------------
# Live, on loopback
# ---------------------------------------------------------------------------------------------------
def _supervise(sup, stop):
    import threading

    def loop():
        while not stop.is_set():
            sup.poll()
            time.sleep(0.1)
    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return th


def _wait_log(node, mark, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if mark in node.log():
            return True
        time.sleep(0.1)
    return False


@needs_ros
@pytest.mark.ros
@pytest.mark.slow
def test_a_killed_simulator_is_restarted_and_its_cut_episode_ends_aborted(tmp_path):
    import threading

    from arm_sim import bags
    from reach_cli.processes import NodeProcess, loopback_env
    env = loopback_env(domain=60 + os.getpid() % 40)
    live = tmp_path / "bags" / "live"
    logs = tmp_path / "logs"
    sim = NodeProcess("arm_sim", {"mode": "realtime", "bag_dir": str(live)}, env=env, log_dir=logs,
                      restart_params={"resume": True})
    pol = NodeProcess("xcsf_policy", {"policy_file": str(ROOT / "policies" / "pi0.npz"),
                                      "save_dir": str(tmp_path / "versions")}, env=env, log_dir=logs)
    lines = []
    sup = Supervisor([sim, pol], log=lines.append)
    stop = threading.Event()
    _supervise(sup, stop)
    try:
        assert _wait_log(sim, "arm_sim ready", 60) and _wait_log(pol, "xcsf_policy ready", 60)
        # B, which pi0 does not reach: a 2 s realtime episode, cut by a SIGKILL once it is under way
        goal = subprocess.Popen([sys.executable, "-m", "reach_cli.main", "goal", "-0.3", "0.5", "--timeout", "60"],
                                env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(p.is_dir() for p in live.glob("sim_*")):
            time.sleep(0.01)
        time.sleep(0.6)
        os.kill(sim.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = goal.communicate(timeout=90)
        waited = time.monotonic() - t_kill
        assert goal.returncode == 1, out + err            # the episode did not end normally
        assert "aborted" in out and "not reached (aborted)" in err, out + err
        assert waited < 30, waited            # not the 60 s timeout
        assert any("arm_sim (pid" in ln and "killed by signal 9" in ln for ln in lines), lines
        assert sup.restarts["arm_sim"] == 1 and sim.alive()
        assert _wait_log(sim, "result published as aborted", 20), sim.run_log()
        cut = int(re.search(r"episode (\d+) \(policy\) was cut", sim.run_log()).group(1))
        # the cut bag reads (repaired by the restarted simulator) and holds the cut episode
        folders = sorted(p for p in live.iterdir() if p.is_dir() and re.fullmatch(r"sim_\d{8}_\d{6}_\d+_x[-+]\d+_y[-+]\d+", p.name))
        eps = bags.read_episodes(folders[-1])
        assert eps[-1].episode_id == cut and not eps[-1].complete and eps[-1].steps > 0
        # the next episode continues the ids
        again = subprocess.run([sys.executable, "-m", "reach_cli.main", "goal", "0.2", "0.5", "--timeout", "60"],
                               env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert again.returncode in (0, 3), again.stdout + again.stderr     # pi0: reached or time limit
        nxt = int(re.search(r"episode (\d+)", again.stdout).group(1))
        assert nxt == cut + 1, (cut, again.stdout)
    finally:
        stop.set()
        for n in (pol, sim):
            n.stop()


@needs_ros
@pytest.mark.ros
@pytest.mark.slow
def test_restarted_policy_node_and_tuner_resume_the_latest_saved_version(tmp_path):
    import threading

    from reach_cli.processes import NodeProcess, loopback_env
    from xcsf_policy.policy import XCSFPolicy
    env = loopback_env(domain=20 + os.getpid() % 40)
    versions = tmp_path / "versions"
    versions.mkdir()
    base = ROOT / "policies" / "pi0.npz"
    pi = XCSFPolicy.load(base)
    earlier = pi.copy()
    earlier.version = pi.version + 2           # saved by an earlier run: below resume_min_version
    earlier.save(versions / f"policy_v{earlier.version:04d}.npz")
    floor = pi.version + 3
    resume = {"resume": True, "resume_min_version": floor}
    common = {"policy_file": str(base), "save_dir": str(versions)}
    pol = NodeProcess("xcsf_policy", common, env=env, log_dir=tmp_path / "logs", restart_params=resume)
    tuner = NodeProcess("ceps_tuner", {**common, "online": True}, env=env, log_dir=tmp_path / "logs",
                        restart_params=resume)
    sup = Supervisor([pol, tuner], log=lambda s: None)
    stop = threading.Event()
    _supervise(sup, stop)
    try:
        assert _wait_log(pol, "xcsf_policy ready", 60) and _wait_log(tuner, "ceps_tuner ready", 60)
        assert f"(version {pi.version}," in pol.log()
        # the tuner saves a version, then dies before its publication reaches the policy node
        v = floor + 1
        saved = pi.copy()
        saved.version = v
        rng = np.random.default_rng(0)
        saved.set_param_vector(saved.get_param_vector() + 1e-3 * rng.standard_normal(saved.n_params))
        saved.save(versions / f"policy_v{v:04d}.npz")
        (versions / f"policy_v{v + 1:04d}.npz").write_bytes(b"cut short")       # a damaged file
        os.kill(tuner.pid, signal.SIGKILL)
        assert _wait_log(tuner, f"resumed: version {v} from", 60), tuner.log()[-2000:]
        # ... the restarted tuner sends it: the policy node runs it
        assert _wait_log(pol, f"policy version {v} staged", 30), (pol.log()[-2000:], tuner.log()[-2000:])
        # the policy node dies: restarted, it runs the latest intact saved version
        os.kill(pol.pid, signal.SIGKILL)
        assert _wait_log(pol, f"resumed: version {v} from", 60), pol.log()[-2000:]
        end = time.monotonic() + 30
        while time.monotonic() < end and "xcsf_policy ready" not in pol.run_log():
            time.sleep(0.1)
        assert re.search(rf"xcsf_policy ready: .*policy_v{v:04d}\.npz \(version {v},", pol.run_log())
        assert sup.restarts == {"xcsf_policy": 1, "ceps_tuner": 1}
        # nothing replaced a saved version: the tuner's next one is numbered past them all
        from ceps_tuner.online import OnlineAdapter
        adapter = OnlineAdapter(saved, versions)
        adapter.observe_running_version(v)
        assert adapter.next_version() == v + 2
        assert sorted(p.name for p in versions.glob("*.npz")) == [
            f"policy_v{earlier.version:04d}.npz", f"policy_v{v:04d}.npz", f"policy_v{v + 1:04d}.npz"]
    finally:
        stop.set()
        for n in (tuner, pol):
            n.stop()


@needs_ros
@pytest.mark.ros
def test_an_episode_whose_simulator_is_gone_ends_aborted_with_the_reason(ros_context, monkeypatch):
    """A running episode gets only other episodes' states (a restarted simulator's idle ones) for
    sim_lost_timeout s, or no state at all for sim_silent_timeout s: it ends as "aborted" with the
    reason, its EpisodeResult filled with what the controller knows."""
    from rclpy.executors import SingleThreadedExecutor
    from arm_sim import cdr, reach_server
    from test_policy_node import _ResetClient, _bare_reach_server
    monkeypatch.setattr(reach_server, "WATCH_PERIOD", 0.05)
    node = ros_context.create_node("sim_gone_test")
    ex = SingleThreadedExecutor()
    ex.add_node(node)

    def spin_until(fut, timeout=5.0):
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)

    def idle_state():
        return cdr.encode_arm_state(1, np.zeros(2), np.zeros(2), np.zeros(6), np.array([0.0, 0.3]),
                                    np.zeros(2), np.full(2, np.nan), 0, 0, False)
    try:
        server, sent = _bare_reach_server(node, _ResetClient(answer_from=1))
        server.sim_lost_timeout, server.sim_silent_timeout = 0.3, 60.0
        done = server.start_episode(np.array([0.0, 0.4]))
        end = time.monotonic() + 5.0
        while not sent and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)
        eid = server.active.episode_id
        t0 = time.monotonic()
        while not done.done() and time.monotonic() - t0 < 5.0:
            server.state_callback(idle_state())        # a restarted simulator: idle states only
            ex.spin_once(timeout_sec=0.02)
        msg, text = done.result()
        assert time.monotonic() - t0 >= 0.3
        assert msg.outcome == "aborted" and msg.episode_id == eid and msg.controller == "policy"
        assert "other episodes" in text and server.active is None
        assert np.isnan(msg.cost) and msg.steps == 0
        # nothing at all: the silent limit
        server.sim_lost_timeout, server.sim_silent_timeout = 60.0, 0.3
        done = server.start_episode(np.array([0.0, 0.4]))
        spin_until(done)
        msg, text = done.result()
        assert msg.outcome == "aborted" and "no /arm/state for 0.3 s" in text
        # an episode whose states keep coming is left alone
        server.sim_lost_timeout, server.sim_silent_timeout = 0.3, 0.3
        done = server.start_episode(np.array([0.0, 0.4]))
        end = time.monotonic() + 5.0
        while server.active is None or server.active.episode_id < 0:
            ex.spin_once(timeout_sec=0.02)
            assert time.monotonic() < end
        eid = server.active.episode_id
        t0 = time.monotonic()
        step = 0
        while time.monotonic() - t0 < 1.0:
            step += 1
            server.state_callback(cdr.encode_arm_state(1, np.zeros(2), np.zeros(2), np.zeros(6),
                                                       np.array([0.0, 0.3]), np.zeros(2), np.array([0.0, 0.4]),
                                                       eid, step, False))
            ex.spin_once(timeout_sec=0.02)
        assert not done.done() and server.active.episode_id == eid
    finally:
        ex.shutdown(timeout_sec=5)
        node.destroy_node()
