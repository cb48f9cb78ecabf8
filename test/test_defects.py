"""Defects found by trying the project as a new user would (issue 19), each with the behaviour that
replaces it: damaged policy files and bags refused with a reason, commands that never overwrite or
lose a file, out-of-range values refused."""

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout, task
from helpers import ROOT

P = ArmParams()
POLICY = ROOT / "policies" / "pi0.npz"


# ---- policy files ----------------------------------------------------------------------------------
def _flip_until(data: bytes, wanted, rng, max_tries: int = 2000) -> bytes:
    """Flip one byte at a time at random offsets of a copy of data until wanted(copy) holds."""
    for _ in range(max_tries):
        b = bytearray(data)
        k = int(rng.integers(len(b)))
        b[k] ^= 0xFF
        if wanted(bytes(b)):
            return bytes(b)
    raise AssertionError("no such flip found")


def test_a_policy_file_with_flipped_bytes_is_a_policy_file_error_not_a_zlib_error(tmp_path):
    """A flip inside a compressed member made numpy's reader raise zlib.error, which no caller knew."""
    import zipfile
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy

    data = POLICY.read_bytes()
    with zipfile.ZipFile(POLICY) as zf:
        info = zf.getinfo("xcsf.weights.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    rng = np.random.default_rng(3)
    path = tmp_path / "flipped.npz"

    def raises_zlib(b: bytes) -> bool:
        path.write_bytes(b)
        try:
            with np.load(path, allow_pickle=False) as d:
                d["xcsf.weights"]
        except zlib.error:
            return True
        except Exception:  # noqa: BLE001 - another error: look for a flip that gives zlib.error
            return False
        return False

    for _ in range(200):                       # a flip inside the weights' deflate stream
        b = bytearray(data)
        k = start + int(rng.integers(64, info.compress_size - 64))
        b[k] ^= 0xFF
        if raises_zlib(bytes(b)):
            break
    else:
        pytest.fail("no flip giving zlib.error found")
    with pytest.raises(PolicyFileError, match="not a readable policy file"):
        XCSFPolicy.load(path)


def test_random_bytes_are_refused_without_numpy_s_unsafe_loading_advice(tmp_path):
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy
    path = tmp_path / "random.npz"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(PolicyFileError) as info:
        XCSFPolicy.load(path)
    assert "pickle" not in str(info.value).lower() and "unsafe" not in str(info.value).lower()
    assert "not a readable policy file" in str(info.value)


def test_a_policy_member_declaring_more_data_than_it_holds_is_refused_before_it_is_read(tmp_path):
    """An .npy header whose shape claims 10^12 values: refused, nothing of that size allocated."""
    import io
    import zipfile
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy

    arrays = {k: v for k, v in np.load(POLICY, allow_pickle=False).items()}
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arrays["xcsf.weights"])
    npy = buf.getvalue()
    shape = repr(arrays["xcsf.weights"].shape).encode()
    assert shape in npy
    big = npy.replace(shape, b"(1000000000000,)".ljust(len(shape)), 1)
    out = tmp_path / "absurd.npz"
    with zipfile.ZipFile(out, "w") as zf:
        for k, v in arrays.items():
            if k == "xcsf.weights":
                zf.writestr("xcsf.weights.npy", big)
            else:
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zf.writestr(k + ".npy", b.getvalue())
    with pytest.raises(PolicyFileError, match="declares"):
        XCSFPolicy.load(out)


# ---- bags ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def episode():
    rng = np.random.default_rng(5)
    res = rollout(P, task.open_loop_policy(rng.uniform(0, 0.2, size=(200, 6))), make_target_sets(P)["L"][:1],
                  record=True)
    return bags.episodes_from_rollout(P, res, "open_loop", first_id=1)[0]


def _chunks(path):
    """(record offset, Chunk) of every chunk record of an MCAP file."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    out = []
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=True)
        for rec in reader.records:
            if isinstance(rec, Chunk):
                out.append(rec)
    return out


def test_episode_bags_carry_the_crc_of_every_chunk(tmp_path, episode):
    path = bags.write_episode(tmp_path / "ep", P, episode)
    chunks = _chunks(path / "ep.mcap")
    assert len(chunks) > 3
    import zstandard
    for c in chunks:
        assert c.uncompressed_crc != 0
        assert c.uncompressed_crc == zlib.crc32(zstandard.decompress(c.data, c.uncompressed_size))


def test_flipped_bytes_in_a_chunk_are_found_dropped_with_a_reason_and_refused_for_training(tmp_path, episode,
                                                                                           capsys):
    """64 bytes flipped mid-file: `bag info` said complete and read_episodes returned altered states."""
    from mcap.reader import make_reader
    path = bags.write_episode(tmp_path / "demos" / "ep", P, episode)
    mcap = path / "ep.mcap"
    with open(mcap, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes
    mid = index[len(index) // 2]
    data = bytearray(mcap.read_bytes())
    # inside the chunk's compressed bytes (past its record header and fields)
    at = mid.chunk_start_offset + mid.chunk_length - 64 - 16
    data[at:at + 64] = bytes(v ^ 0xFF for v in data[at:at + 64])
    mcap.write_bytes(bytes(data))

    c = bags.read_bag_file(mcap)
    assert c.damage and "dropped" in c.damage[0]
    (e,) = c.episodes
    assert e.damage
    info = bags.bag_info(path)
    assert "DAMAGED" in info and "complete" not in info.splitlines()[0]
    # what was read is what was written: the damaged chunk's states are missing, not altered
    np.testing.assert_array_equal(e.q[:10], episode.q[:10])
    with pytest.raises(bags.BagError, match="damaged"):
        bags.read_episodes(path, allow_damaged=False)
    from reach_cli.main import main
    code = main(["train", "--bags", str(tmp_path / "demos"), "--out", str(tmp_path / "p.npz"),
                 "--iterations", "10"])
    assert code == 1 and "damaged" in capsys.readouterr().err
    assert not (tmp_path / "p.npz").exists()
    # repair keeps the readable part and does not hide the damage: states are still missing
    repaired = bags.repair_bag(path)
    fixed = bags.read_episodes(repaired)
    assert fixed[0].damage and "missing" in fixed[0].damage


def test_bag_repair_twice_keeps_the_original(tmp_path, episode):
    path = bags.write_episode(tmp_path / "ep", P, episode)
    original = (path / "ep.mcap").read_bytes()
    bags.repair_bag(path)
    bags.repair_bag(path)
    assert (tmp_path / "ep.orig" / "ep.mcap").read_bytes() == original
    assert (tmp_path / "ep.orig.2").is_dir()
    assert bags.read_episodes(path)[0].steps == episode.steps


def test_shipped_bags_stay_readable():
    eps = bags.read_episodes(ROOT / "bags" / "demos_L", allow_damaged=False)
    assert eps and all(e.complete and not e.damage for e in eps)


# ---- train -----------------------------------------------------------------------------------------
def test_train_without_out_never_overwrites_a_policy_and_help_shows_the_defaults(tmp_path, monkeypatch,
                                                                                 capsys):
    import shutil
    from reach_cli.main import build_parser, main
    monkeypatch.chdir(tmp_path)
    (tmp_path / "policies").mkdir()
    shipped = tmp_path / "policies" / "pi0.npz"
    shutil.copy(POLICY, shipped)
    before = shipped.read_bytes()
    demos = str(ROOT / "bags" / "demos_L")
    assert main(["train", "--bags", demos, "--iterations", "20"]) == 0
    assert shipped.read_bytes() == before
    written = [p for p in (tmp_path / "policies").glob("*.npz") if p != shipped]
    assert len(written) == 1
    first = written[0].read_bytes()
    capsys.readouterr()
    assert main(["train", "--bags", demos, "--iterations", "20", "--seed", "1"]) == 1
    assert "exists" in capsys.readouterr().err and written[0].read_bytes() == first
    assert main(["train", "--bags", demos, "--iterations", "20", "--seed", "1", "--force"]) == 0
    assert written[0].read_bytes() != first
    sub = build_parser()._subparsers._group_actions[0].choices["train"]
    assert "default: policies/pi_trained.npz" in " ".join(sub.format_help().split())


# ---- the nodes -------------------------------------------------------------------------------------
needs_ros = pytest.mark.skipif(not __import__("helpers").ROS, reason="no rclpy here")


@pytest.fixture
def policy_node(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from xcsf_policy.node import XCSFPolicyNode
    node = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                               Parameter("save_dir", value=str(tmp_path / "saved"))])
    yield node
    node.destroy_node()


def _parameters(version, theta=None, sparse=False, base=0, indices=(), values=()):
    from adaptive_reach.msg import PolicyParameters
    m = PolicyParameters()
    m.policy_version, m.base_version, m.sparse = int(version), int(base), sparse
    if theta is not None:
        m.theta = [float(v) for v in theta]
    m.indices, m.values = [int(i) for i in indices], [float(v) for v in values]
    return m


@needs_ros
def test_absurd_weights_and_version_jumps_are_refused(policy_node):
    node = policy_node
    rt = node.runtime
    v0, theta0 = rt.version, rt.policy.get_param_vector().copy()
    node.parameters_callback(_parameters(v0 + 1, theta=np.full(theta0.size, 1e300)))
    node.parameters_callback(_parameters(v0 + 1, sparse=True, base=v0, indices=[0], values=[1e300]))
    node.parameters_callback(_parameters(2**32 - 1, theta=theta0))
    rt.apply_pending()
    assert rt.version == v0
    np.testing.assert_array_equal(rt.policy.get_param_vector(), theta0)
    node.parameters_callback(_parameters(v0 + 1, theta=theta0 * 0.5))        # a sane update still lands
    rt.apply_pending()
    assert rt.version == v0 + 1


def test_the_tuner_numbers_versions_from_the_running_one_and_the_saved_ones(tmp_path):
    """The tuner said "accepted as version 3" while the policy node ran 52 and refused it; a later
    run restarted at version 1 and replaced the saved policy_v0001.npz."""
    from ceps_tuner.online import Candidate, OnlineAdapter
    from xcsf_policy.node import check_update_bounds
    from xcsf_policy.policy import XCSFPolicy
    policy = XCSFPolicy.load(POLICY)
    save_dir = tmp_path / "versions"
    save_dir.mkdir()
    earlier = save_dir / "policy_v0007.npz"
    policy.save(earlier)
    before = earlier.read_bytes()
    adapter = OnlineAdapter(policy, save_dir)
    adapter.observe_running_version(52)
    theta = policy.get_param_vector().copy()
    theta[0] += 0.01
    cand = Candidate(target=np.array([0.0, 0.44]), method="lceps", theta=theta, base_version=adapter.version,
                     cost_before=1.0, cost_after=0.5, iterations=1, elapsed=0.0)
    version, message = adapter.accept(cand, 0.4)
    assert version == 53, message
    assert check_update_bounds(version, 52, theta=theta) == ""
    assert adapter.update_base is None          # the tuner does not hold version 52's weights: full theta
    assert earlier.read_bytes() == before and (save_dir / "policy_v0053.npz").exists()
    # a fresh adapter over the same folder continues past the highest saved
    again = OnlineAdapter(XCSFPolicy.load(POLICY), save_dir)
    again.observe_running_version(again.version)
    assert again.next_version() == 54


@needs_ros
def test_save_is_confined_to_save_dir_and_never_replaces_another_file(policy_node, tmp_path):
    from adaptive_reach.srv import SavePolicy
    node = policy_node

    def save(path):
        return node.save_callback(SavePolicy.Request(path=path), SavePolicy.Response())

    unrelated = tmp_path / "notes.txt.npz"
    unrelated.write_text("not a policy")
    r = save(str(unrelated))
    assert not r.success and "never replaced" in r.message and unrelated.read_text() == "not a policy"
    r = save(str(tmp_path / "missing" / "deep" / "p.npz"))
    assert not r.success and not (tmp_path / "missing").exists()
    r = save("../escape.npz")                           # a relative path stays inside save_dir
    assert not r.success and "outside save_dir" in r.message and not (tmp_path / "escape.npz").exists()
    r = save(str(tmp_path / "notes.txt"))
    assert not r.success and ".npz" in r.message
    r = save("sub/p.npz")
    assert r.success and r.path == str((tmp_path / "saved" / "sub" / "p.npz").resolve())
    first = save("")
    second = save("")
    assert first.success and second.success and first.path != second.path
    assert Path(first.path).parent == (tmp_path / "saved").resolve()


@needs_ros
def test_out_of_range_reach_adapt_and_reset_values_are_refused(ros_context, tmp_path):
    import math
    from rclpy.action import GoalResponse
    from rclpy.parameter import Parameter
    from adaptive_reach.action import Adapt, Reach
    from adaptive_reach.srv import ResetArm
    from arm_sim import convert
    from ceps_tuner.node import CEPSTunerNode
    from helpers import make_sim
    from xcsf_policy.node import XCSFPolicyNode
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY))])
    tuner = CEPSTunerNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                               Parameter("online", value=False),
                                               Parameter("save_dir", value=str(tmp_path / "v"))])
    sim = make_sim(tmp_path)
    try:
        L0 = make_target_sets(P)["L"][0]
        for limit, ok in ((-1.0, False), (math.nan, False), (math.inf, False), (0.0, True), (0.5, True)):
            g = Reach.Goal(target=convert.point(L0), time_limit=limit)
            assert (pol.reach.goal_request_callback(g) == GoalResponse.ACCEPT) == ok, limit
        for limit, ok in ((-5.0, False), (math.nan, False), (math.inf, False), (0.0, True), (3.0, True)):
            g = Adapt.Goal(target=convert.point(L0), time_limit=limit, iterations=0)
            assert (tuner.adapt_goal_callback(g) == GoalResponse.ACCEPT) == ok, limit
        for target, ok in (((math.inf, 0.4), False), ((0.0, -math.inf), False), ((0.2, math.nan), False),
                           ((math.nan, 0.4), True),
                           ((math.nan, math.nan), True), (tuple(L0), True)):
            req = ResetArm.Request(use_default_start=True, target=convert.point(target))
            r = sim.reset_callback(req, ResetArm.Response())
            assert r.success == ok, (target, r.message)
            assert ok or "not a point" in r.message
    finally:
        sim.shutdown()
        for n in (pol, tuner, sim):
            n.destroy_node()


# ---- the command line ------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, why", [
    (["tune", "--iterations", "-1", "--out", "OUT"], "--iterations"),
    (["tune", "--time-limit", "-5", "--out", "OUT"], "--time-limit"),
    (["tune", "--time-limit", "nan", "--out", "OUT"], "--time-limit"),
    (["play", str(ROOT / "bags" / "demos_L"), "--rate", "-1"], "--rate"),
    (["play", str(ROOT / "bags" / "demos_L"), "--rate", "inf"], "--rate"),
    (["goal", "0.0", "0.44", "--timeout", "-1"], "--timeout"),
    (["monitor", "--count", "-3"], "--count"),
    (["bringup", "--duration", "-2"], "--duration"),
])
def test_out_of_range_command_values_are_refused_with_the_option_named(argv, why, tmp_path, capsys):
    from reach_cli.main import main
    argv = [str(tmp_path / "out.npz") if a == "OUT" else a for a in argv]
    assert main(argv) == 1
    assert why in capsys.readouterr().err
    assert not (tmp_path / "out.npz").exists()


def _cli(*args, env=None, **kw):
    import os
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "reach_cli.main", *args], cwd=str(ROOT),
                            env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _free_domain() -> str:
    import os
    return str(200 + (os.getpid() * 7) % 30)


@needs_ros
@pytest.mark.slow
def test_monitor_stops_on_sigterm_without_a_traceback():
    import signal
    import time
    proc = _cli("monitor", env={"ROS_DOMAIN_ID": _free_domain()})
    try:
        time.sleep(4.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0 and "Traceback" not in err, err


@needs_ros
@pytest.mark.slow
def test_goal_without_a_running_system_is_one_clear_line():
    proc = _cli("goal", "0.0", "0.44", "--timeout", "3", env={"ROS_DOMAIN_ID": _free_domain()})
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode != 0 and "Traceback" not in err and "not running" in err, err


@needs_ros
@pytest.mark.parametrize("how", ["timeout", "sigint"])
@pytest.mark.slow
def test_goal_cancels_its_episode_on_its_timeout_and_on_ctrl_c(ros_context, tmp_path, how):
    """`goal` gave up with a traceback and left the episode running to the time limit."""
    import os
    import signal
    import time
    from rclpy.parameter import Parameter
    from helpers import Spinner, make_sim, wait_for
    from reach_cli.ros_client import RosClient
    from xcsf_policy.node import XCSFPolicyNode
    sim = make_sim(tmp_path, mode="realtime")
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY))])
    spin = Spinner(sim, pol)
    watcher = RosClient("test_goal_watcher")
    B = make_target_sets(P)["B"]                      # pi0 does not reach B: it would run t_max (2 s)
    try:
        assert watcher.wait_for_simulator(10.0)
        args = ["goal", str(B[0]), str(B[1])] + (["--timeout", "0.3"] if how == "timeout" else [])
        proc = _cli(*args, env={"ROS_DOMAIN_ID": os.environ["ROS_DOMAIN_ID"]})
        try:
            assert wait_for(lambda: sim.sim.running, 30.0)
            if how == "sigint":
                time.sleep(0.2)
                proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert wait_for(lambda: watcher.results, 10.0)
        r = watcher.results[0]
        assert r.outcome == "cancelled" and r.duration < 1.5, (r.outcome, r.duration)
        assert "Traceback" not in err and "cancelled" in err, err
        assert proc.returncode == (124 if how == "timeout" else 130)
    finally:
        watcher.close()
        spin.stop()
        sim.shutdown()
        for n in (sim, pol):
            n.destroy_node()


@needs_ros
@pytest.mark.slow
def test_a_second_bringup_on_the_same_domain_is_refused(ros_context, tmp_path):
    import os
    from helpers import Spinner, make_sim
    sim = make_sim(tmp_path)
    spin = Spinner(sim)
    try:
        proc = _cli("bringup", "--no-tuner", "--duration", "1", "--bag-dir", str(tmp_path / "b" / "live"),
                    env={"ROS_DOMAIN_ID": os.environ["ROS_DOMAIN_ID"]})
        try:
            out, err = proc.communicate(timeout=90)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 1 and "another system" in err, (out, err)
        assert not (tmp_path / "b" / "live" / "logs").exists()
    finally:
        spin.stop()
        sim.shutdown()
        sim.destroy_node()


def test_node_logs_of_a_later_run_are_appended_not_replaced(tmp_path):
    from reach_cli.processes import NodeProcess
    logs = tmp_path / "logs"
    for run in range(2):
        n = NodeProcess("nops_planner", {"no_such_parameter_run": run}, log_dir=logs,
                        env={**__import__("os").environ, "ROS_DOMAIN_ID": _free_domain()})
        n.stop(timeout=10.0)
    text = (logs / "nops_planner.log").read_text()
    assert text.count("==== nops_planner started") == 2
    assert "no_such_parameter_run:=0" in text and "no_such_parameter_run:=1" in text
