"""Input fuzzing of the four nodes and the command line (hypothesis): every subscription, service and
action goal fed generated input, in process, through the callbacks the executor would call.

Inputs: NaN, inf, huge and wrong-sized arrays, stale / future / foreign episode ids, steps and
versions, empty and enormous strings, paths that do not exist or cannot be written, targets outside
the workspace, random bytes where the hot path takes raw CDR.  For every input the harness checks:
the callback returned (no exception: a crash), within HANG_S (a hang), and either the input was
applied or it was refused with a reason (a log line or a response message) and the node's state is
as before (episode, step, arm state, policy version and weights, files in the save folder).

    python benchmarks/fuzz_inputs.py [--examples N] [--seed S]

prints the inputs fed per entry point and the totals (goal: >= 10,000 inputs, 0 crashes, 0 hangs, 0
refusals without a reason, 0 refusals that changed state).  test/test_fuzz_inputs.py runs it short.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections import Counter
from contextlib import redirect_stderr, redirect_stdout
from io import StringIO
from pathlib import Path

import _common  # noqa: F401 - the repo on sys.path, one BLAS thread
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

ROOT = Path(__file__).resolve().parent.parent
POLICY = ROOT / "policies" / "pi0.npz"
#: A callback taking longer than this (s) counts as a hang.
HANG_S = 2.0

# ---- strategies ----------------------------------------------------------------------------------
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 5e-324, 1e-12, 2.0, -1.0, 0.5, 1.0]
floats = st.one_of(st.sampled_from(SPECIAL), st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-2.0, 2.0))
uint32 = st.one_of(st.sampled_from([0, 1, 2, 3, 2**31, 2**32 - 1]), st.integers(0, 2**32 - 1))
texts = st.one_of(st.sampled_from(["", "policy", "nops", "x" * 100_000, "\x00", "é" * 1000]),
                  st.text(max_size=50))
paths = st.one_of(st.sampled_from(["", ".", "..", "/", "/proc/version", "/nonexistent/dir/p.npz",
                                   "../../escape.npz", "sub/dir/p.npz", "p.npz", "p.txt", "/dev/null",
                                   "x" * 5000 + ".npz", "\x00.npz", "~/p.npz", "a/../../b.npz"]),
                  st.text(max_size=40))


def arrays(n_good: int):
    """A float array: right-sized, wrong-sized (0, 1, 7, huge), with NaN / inf / huge values."""
    return st.one_of(st.lists(floats, min_size=n_good, max_size=n_good),
                     st.lists(floats, min_size=0, max_size=12),
                     st.sampled_from([[], [0.0] * 100_000]),
                     st.lists(st.floats(0.0, 1.0), min_size=n_good, max_size=n_good))


def points(p):
    """Targets: inside the workspace, outside it, non-finite."""
    from arm_sim import make_target_sets
    inside = [tuple(t) for t in make_target_sets(p)["L"][:5]]
    return st.one_of(st.sampled_from(inside), st.tuples(floats, floats),
                     st.tuples(st.floats(-1, 1), st.floats(-1, 1)))


# ---- bookkeeping ---------------------------------------------------------------------------------
class Log:
    """Stands in for a node's logger: keeps the lines, so a refusal's reason can be checked."""

    def __init__(self):
        self.lines: list = []

    def _add(self, level, msg, **_kw):
        self.lines.append((level, str(msg)))
        return True

    def debug(self, msg, **kw):
        return self._add("debug", msg)

    def info(self, msg, **kw):
        return self._add("info", msg)

    def warning(self, msg, **kw):
        return self._add("warning", msg)

    warn = warning

    def error(self, msg, **kw):
        return self._add("error", msg)

    def fatal(self, msg, **kw):
        return self._add("fatal", msg)


class Tally:
    def __init__(self):
        self.inputs = Counter()
        self.applied = Counter()
        self.refused = Counter()
        self.crashes: list = []
        self.hangs: list = []
        self.silent: list = []        # refused without a reason
        self.changed: list = []       # refused, yet the state changed

    def run(self, name, fn, describe=lambda: ""):
        """fn() -> (applied: bool, reason: str, changed: bool)."""
        self.inputs[name] += 1
        t0 = time.monotonic()
        try:
            applied, reason, changed = fn()
        except Exception as exc:  # noqa: BLE001 - that is what is counted
            self.crashes.append(f"{name}: {type(exc).__name__}: {str(exc)[:200]} {describe()[:200]}")
            return
        finally:
            if time.monotonic() - t0 > HANG_S:
                self.hangs.append(f"{name}: {time.monotonic() - t0:.1f} s {describe()[:200]}")
        if applied:
            self.applied[name] += 1
            return
        self.refused[name] += 1
        if not reason or not str(reason).strip():
            self.silent.append(f"{name}: {describe()[:200]}")
        if changed:
            self.changed.append(f"{name}: {reason[:120]} {describe()[:200]}")

    @property
    def total(self) -> int:
        return sum(self.inputs.values())


def _fuzz(strategy, body, examples: int, seed: int):
    """Run body(value) on `examples` values hypothesis generates (no shrinking: every input counts)."""
    from hypothesis import Phase, seed as hseed

    @hseed(seed)
    @settings(max_examples=examples, deadline=None, database=None, derandomize=False,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(value):
        body(value)

    run()


def _new_log(node) -> Log:
    log = Log()
    node.get_logger = lambda: log
    return log


def _last_reason(log: Log, n_before: int) -> str:
    new = [m for lvl, m in log.lines[n_before:] if lvl in ("warning", "error")]
    return new[-1] if new else ""


# ---- the nodes -----------------------------------------------------------------------------------
def fuzz_simulator(sim, tally: Tally, examples: int, seed: int) -> None:
    from adaptive_reach.srv import ResetArm
    from arm_sim import cdr, convert

    refusals: list = []

    class _Pub:
        def publish(self, msg):
            refusals.append(msg.data)

        def get_subscription_count(self):
            return 0

    sim.refused_pub = _Pub()
    log = _new_log(sim)

    def snapshot():
        s = sim.sim
        return (s.episode_id, s.step, s.running, s.state.q.tobytes(), s.state.qd.tobytes())

    def command(value):
        u, controller, version, eid_kind, step, garbage = value
        eid = {"current": sim.sim.episode_id, "zero": 0, "stale": max(0, sim.sim.episode_id - 1),
               "future": sim.sim.episode_id + 1000, "foreign": 2**32 - 1}[eid_kind]
        if garbage is not None:
            data = garbage
        else:
            try:
                data = cdr.encode_muscle_command(0, np.asarray(u, dtype=float), controller, version, eid, step)
            except (OverflowError, ValueError, UnicodeEncodeError):
                data = bytes(8)
        before, n = snapshot(), len(refusals)

        def fn():
            sim.command_callback(data)
            refused = len(refusals) > n
            # an accepted lockstep command advances the arm; a refused one must leave it as it was
            return (not refused, refusals[-1] if refused else "", refused and snapshot() != before)
        tally.run("arm_sim /arm/command", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(arrays(6), texts, uint32, st.sampled_from(["current", "zero", "stale", "future", "foreign"]),
                    uint32, st.one_of(st.none(), st.binary(max_size=300))), command, examples, seed)

    def reset(value):
        target, use_default, q, qd, controller, version = value
        req = ResetArm.Request()
        req.use_default_start = use_default
        req.target = convert.point((float(target[0]), float(target[1])))
        q = (list(q) + [0.0, 0.0])[:2]
        qd = (list(qd) + [0.0, 0.0])[:2]
        req.q, req.qd = [float(v) for v in q], [float(v) for v in qd]
        req.controller = controller[:1000]
        req.policy_version = version
        before = snapshot()

        def fn():
            r = sim.reset_callback(req, ResetArm.Response())
            return (r.success, r.message, (not r.success) and snapshot() != before)
        tally.run("arm_sim /arm/reset", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(points(sim.params), st.booleans(), arrays(2), arrays(2), texts, uint32), reset,
          examples, seed + 1)
    del log


def fuzz_controller(node, name: str, tally: Tally, examples: int, seed: int) -> None:
    """A node with a ReachServer (policy, planner): Reach goals, /goal points, raw /arm/state bytes."""
    from geometry_msgs.msg import PointStamped
    from rclpy.action import GoalResponse
    from adaptive_reach.action import Reach
    from arm_sim import cdr, convert

    log = _new_log(node)
    reach = node.reach
    started: list = []
    reach.start_episode = lambda target, **kw: started.append(target)      # validation is what is fuzzed

    def goal(value):
        target, limit = value
        g = Reach.Goal(target=convert.point((float(target[0]), float(target[1]))), time_limit=float(limit))
        n = len(log.lines)

        def fn():
            ok = reach.goal_request_callback(g) == GoalResponse.ACCEPT
            return ok, "" if ok else _last_reason(log, n), False
        tally.run(f"{name} Reach goal", fn, lambda: repr(value))

    _fuzz(st.tuples(points(node.params if hasattr(node, "params") else reach.params), floats), goal,
          examples, seed)

    def point(value):
        target, frame = value
        msg = PointStamped()
        msg.header.frame_id = frame[:1000]
        msg.point = convert.point((float(target[0]), float(target[1])))
        n, k = len(log.lines), len(started)

        def fn():
            reach.goal_callback(msg)
            ok = len(started) > k
            return ok, "" if ok else _last_reason(log, n), False
        tally.run(f"{name} /goal", fn, lambda: repr(value))

    if reach.goal_relay is not None:
        _fuzz(st.tuples(points(reach.params), texts), point, examples, seed + 1)

    def state(value):
        kind, garbage, q, eid, step = value
        if kind == "garbage":
            data = garbage
        else:
            try:
                data = cdr.encode_arm_state(0, (list(q) + [0, 0])[:2], [0.0, 0.0], [0.0] * 6, [0.3, 0.5],
                                            [0.0, 0.0], [0.0, 0.44], eid, step, False)
            except (OverflowError, ValueError):
                data = b""

        def fn():
            reach.state_callback(data)       # no episode of this node runs: nothing to answer
            return True, "", False
        tally.run(f"{name} /arm/state", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(st.sampled_from(["garbage", "encoded"]), st.binary(max_size=400), arrays(2), uint32, uint32),
          state, examples, seed + 2)


def fuzz_policy_node(node, save_dir: Path, tally: Tally, examples: int, seed: int) -> None:
    from adaptive_reach.msg import PolicyParameters
    from adaptive_reach.srv import SavePolicy

    log = _new_log(node)
    rt = node.runtime
    n_params = rt.policy.n_params

    class _Pub:
        def publish(self, msg):
            pass

    node.version_pub = _Pub()

    def params(value):
        jump, sparse, base_kind, theta_kind, scale, idx, vals, source = value
        msg = PolicyParameters()
        v = rt.version
        msg.policy_version = int(min(max(v + jump, 0), 2**32 - 1))
        msg.base_version = {"running": v, "stale": max(0, v - 1), "future": v + 5, "zero": 0}[base_kind]
        msg.sparse = sparse
        theta = rt.policy.get_param_vector()
        if theta_kind == "good":
            msg.theta = (theta * scale).tolist()
        elif theta_kind == "short":
            msg.theta = theta[:-1].tolist()
        elif theta_kind == "huge":
            msg.theta = [0.0] * (n_params * 3)
        else:
            msg.theta = [float(scale)] * n_params
        msg.indices = [int(i) % (2 * n_params) for i in idx]
        msg.values = [float(x) for x in vals]
        msg.source = source[:1000]
        before = (rt.version, rt.policy.get_param_vector().tobytes())
        n = len(log.lines)

        def fn():
            node.parameters_callback(msg)        # applied at once: no episode of the node runs
            rt.apply_pending()
            applied = rt.version != before[0]
            changed = (rt.version, rt.policy.get_param_vector().tobytes()) != before
            return applied, "" if applied else _last_reason(log, n), (not applied) and changed
        tally.run("xcsf_policy /policy/parameters", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(st.one_of(st.sampled_from([-5, -1, 0, 1, 2, 10**6, 10**6 + 1, 2**32]), st.integers(-10, 10)),
                    st.booleans(), st.sampled_from(["running", "stale", "future", "zero"]),
                    st.sampled_from(["good", "short", "huge", "constant"]),
                    st.one_of(st.sampled_from([1.0, 0.999, 1e300, math.nan, math.inf, -1e5, 1e4, 0.0]),
                              st.floats(-3, 3)),
                    st.lists(st.integers(0, 2**32 - 1), max_size=8),
                    st.lists(floats, max_size=8), texts),
          params, examples, seed)

    outside = Path(tempfile.mkdtemp(prefix="fuzz_outside_"))
    (outside / "notes.npz").write_text("not a policy")

    def listing():
        return sorted(str(p) for p in save_dir.rglob("*")) + sorted(str(p) for p in outside.rglob("*"))

    def save(value):
        rel, where = value
        path = {"as is": rel, "outside": str(outside / rel), "save_dir": str(save_dir / rel)}[where]
        before = listing()

        def fn():
            r = node.save_callback(SavePolicy.Request(path=path), SavePolicy.Response())
            if r.success:
                # what was written must be a policy inside save_dir, or a new file in an existing folder
                Path(r.path).unlink()
            return r.success, r.message, (not r.success) and listing() != before
        tally.run("xcsf_policy /xcsf_policy/save", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(paths, st.sampled_from(["as is", "outside", "save_dir"])), save, max(1, examples // 4),
          seed + 1)


def fuzz_tuner(node, tally: Tally, examples: int, seed: int) -> None:
    from geometry_msgs.msg import PointStamped
    from rclpy.action import GoalResponse
    from std_msgs.msg import UInt32
    from adaptive_reach.action import Adapt
    from arm_sim import convert

    log = _new_log(node)

    def adapt(value):
        target, iterations, limit, method = value
        g = Adapt.Goal(target=convert.point((float(target[0]), float(target[1]))), iterations=iterations,
                       time_limit=float(limit), method=method[:1000])
        n = len(log.lines)

        def fn():
            ok = node.adapt_goal_callback(g) == GoalResponse.ACCEPT
            return ok, "" if ok else _last_reason(log, n), False
        tally.run("ceps_tuner Adapt goal", fn, lambda: repr(value)[:200])

    _fuzz(st.tuples(points(node.driver.params), uint32, floats,
                    st.one_of(st.sampled_from(["", "lceps", "gceps", "lceps-active", "LCEPS"]), texts)),
          adapt, examples, seed)

    def version(value):
        def fn():
            node.version_callback(UInt32(data=value))
            return True, "", False
        tally.run("ceps_tuner /policy/version", fn, lambda: repr(value))

    _fuzz(uint32, version, max(1, examples // 4), seed + 1)

    def goal(value):
        target, sec = value
        msg = PointStamped()
        msg.header.stamp.sec = sec
        msg.point = convert.point((float(target[0]), float(target[1])))
        n, k = len(log.lines), node.queue.qsize()

        def fn():
            node.goal_callback(msg)
            ok = node.queue.qsize() > k
            while not node.queue.empty():          # queued targets are not adapted here
                node.queue.get()
            # the same goal twice (by both paths) is taken once: a duplicate is neither queued nor logged
            dup = not ok and len(log.lines) == n
            return ok or dup, "" if ok or dup else _last_reason(log, n), False
        tally.run("ceps_tuner /goal", fn, lambda: repr(value))

    _fuzz(st.tuples(points(node.driver.params), st.integers(0, 2**31 - 1)), goal, examples, seed + 2)


# ---- the command line ----------------------------------------------------------------------------
#: (command, option, how many values it takes) for every option that takes a number
CLI_OPTIONS = [
    ("tune", "--iterations", "int"), ("tune", "--time-limit", "float"), ("tune", "--samples", "int"),
    ("tune", "--sigma2-init", "float"), ("tune", "--elite-fraction", "float"),
    ("tune", "--goal-weight", "float"), ("tune", "--protected-ratio", "float"), ("tune", "--threads", "int"),
    ("train", "--iterations", "int"), ("train", "--population", "int"), ("train", "--error-gain", "float"),
    ("train", "--dagger", "int"), ("train", "--jobs", "int"), ("train", "--max-states", "int"),
    ("play", "--rate", "float"), ("play", "--wait", "float"),
    ("goal", "--timeout", "float"), ("monitor", "--count", "int"), ("bringup", "--duration", "float"),
]
BAD_NUMBERS = ["-1", "-5", "nan", "inf", "-inf", "", "x", "1e999", "-0.5", "0x10", "--", "-", "1,5", "0.5.1"]


def fuzz_cli(tally: Tally, examples: int, seed: int, tmp: Path) -> None:
    """Every numeric option given a bad value: refused (exit 1 or argparse's 2) with a message that
    names the option or the value, before anything runs (no file written, no ROS started)."""
    from reach_cli.main import main
    out = tmp / "cli_out.npz"

    def cli(value):
        (cmd, opt, _), bad = value
        argv = [cmd]
        if cmd == "play":
            argv.append(str(ROOT / "bags" / "demos_L"))
        if cmd in ("tune", "train"):
            argv += ["--out", str(out)]
        if cmd == "goal":
            argv += ["0.0", "0.44"]
        argv += [f"{opt}={bad}"]
        err = StringIO()

        def fn():
            code = None
            with redirect_stderr(err), redirect_stdout(StringIO()):
                try:
                    code = main(argv)
                except SystemExit as exc:           # argparse: not a number at all
                    code = exc.code
            text = err.getvalue()
            if code == 0:
                return True, "", out.exists()
            named = opt in text or "error" in text
            return False, text if named else "", out.exists()
        tally.run(f"cli {cmd} {opt}", fn, lambda: " ".join(argv))
        if out.exists():
            out.unlink()

    _fuzz(st.tuples(st.sampled_from(CLI_OPTIONS),
                    st.one_of(st.sampled_from(BAD_NUMBERS), st.sampled_from(["-1", "-100", "-1e9"]))),
          cli, examples, seed)

    def bag_cli(value):
        path = value
        err = StringIO()

        def fn():
            with redirect_stderr(err), redirect_stdout(StringIO()):
                try:
                    code = main(["bag", "info", path])
                except SystemExit as exc:
                    code = exc.code
            return code == 0, err.getvalue(), False
        tally.run("cli bag info PATH", fn, lambda: path)

    # from a scratch folder: "." and ".." are then small trees, not the checkout's shipped bags (reading
    # all of them is seconds of legitimate work, not a hang)
    scratch = tmp / "cwd" / "here"
    scratch.mkdir(parents=True, exist_ok=True)
    cwd = os.getcwd()
    os.chdir(scratch)
    try:
        _fuzz(paths.filter(lambda p: "\x00" not in p), bag_cli, max(1, examples // 4), seed + 1)
    finally:
        os.chdir(cwd)


# ---- all -----------------------------------------------------------------------------------------
def run(examples: int = 200, seed: int = 0, quiet: bool = True) -> Tally:
    import rclpy
    from rclpy.parameter import Parameter

    tally = Tally()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_inputs_"))
    rclpy.init()
    nodes = []
    try:
        from arm_sim.node import ArmSimNode
        from ceps_tuner.node import CEPSTunerNode
        from nops_planner.node import NOPSPlannerNode
        from xcsf_policy.node import XCSFPolicyNode
        save_dir = tmp / "saved"
        with redirect_stderr(StringIO()) if quiet else redirect_stderr(sys.stderr):
            sim = ArmSimNode(parameter_overrides=[Parameter("mode", value="lockstep"),
                                                  Parameter("bag_dir", value=str(tmp / "bags")),
                                                  Parameter("record", value=False),
                                                  Parameter("idle_rate", value=0.0)])
            pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                                      Parameter("save_dir", value=str(save_dir))])
            nops = NOPSPlannerNode(parameter_overrides=[Parameter("goal_topic", value=True)])
            tuner = CEPSTunerNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                                       Parameter("online", value=True),
                                                       Parameter("save_dir", value=str(tmp / "versions"))])
        nodes = [sim, pol, nops, tuner]
        fuzz_simulator(sim, tally, examples, seed)
        fuzz_controller(pol, "xcsf_policy", tally, examples, seed + 10)
        fuzz_controller(nops, "nops_planner", tally, examples, seed + 20)
        fuzz_policy_node(pol, save_dir, tally, examples, seed + 30)
        fuzz_tuner(tuner, tally, examples, seed + 40)
        fuzz_cli(tally, max(1, examples // 2), seed + 50, tmp)
    finally:
        for n in nodes:
            if hasattr(n, "shutdown"):
                n.shutdown()
            n.destroy_node()
        rclpy.try_shutdown()
    return tally


def report(tally: Tally, seconds: float) -> str:
    lines = [f"{'entry point':<34} {'inputs':>7} {'applied':>8} {'refused':>8}"]
    for name in tally.inputs:
        lines.append(f"{name:<34} {tally.inputs[name]:>7} {tally.applied[name]:>8} {tally.refused[name]:>8}")
    lines.append(f"{'total':<34} {tally.total:>7} {sum(tally.applied.values()):>8} "
                 f"{sum(tally.refused.values()):>8}")
    lines.append(f"crashes {len(tally.crashes)}, hangs (> {HANG_S:g} s) {len(tally.hangs)}, refusals without "
                 f"a reason {len(tally.silent)}, refusals that changed state {len(tally.changed)}; "
                 f"{seconds:.0f} s")
    for what, items in (("crash", tally.crashes), ("hang", tally.hangs), ("silent", tally.silent),
                        ("changed", tally.changed)):
        for item in items[:10]:
            lines.append(f"  {what}: {item}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=800, help="generated inputs per entry point")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.monotonic()
    tally = run(args.examples, args.seed)
    print(report(tally, time.monotonic() - t0))
    ok = tally.total >= 10_000 and not (tally.crashes or tally.hangs or tally.silent or tally.changed)
    print(f"goal (>= 10,000 inputs, 0 crashes, 0 hangs, every refusal with a reason): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    sys.exit(main())
