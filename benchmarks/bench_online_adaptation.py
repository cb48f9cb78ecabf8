"""Online adaptation, as a user meets it: a goal on /goal that the running policy misses -> the
tuner's accepted version -> that version reaching the goal.

Starts `adaptive-reach bringup --loopback` (lockstep by default, the tuner online, every setting
its default) in a scratch folder, picks targets the default policy misses (uniform over the
reachable workspace, a fixed seed; checked in-process first), and for each one publishes it on
/goal and times: goal published -> first accepted version (the tuner's /policy/parameters), and
whether a Reach to the goal with that version reaches it. A goal whose first version does not
reach it is published again (as a user would click it again), up to --attempts times; the time
to a reaching version is then from the first publication. Baseline: the same goal's episode with
the version before (the miss).

    python benchmarks/bench_online_adaptation.py [--targets 3] [--mode lockstep] [--timeout 240]
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _common  # noqa: F401 - the repo on sys.path, one BLAS thread

from arm_sim import ArmParams, rollout
from arm_sim.task import random_workspace_targets


def missed_targets(policy_file: str, k: int, seed: int, spacing: float = 0.1) -> np.ndarray:
    """Up to k of 4,000 uniform workspace targets (seed) that the policy misses in-process, in draw
    order, each at least `spacing` m from those picked before (so that one goal's adaptation does not
    simply cover the next)."""
    from xcsf_policy.policy import XCSFPolicy
    p = ArmParams()
    pol = XCSFPolicy.load(policy_file)
    targets = random_workspace_targets(p, 4000, np.random.default_rng(seed))
    r = rollout(p, pol, targets)
    picked = []
    for t in targets[~r.reached]:
        if all(np.hypot(*(t - q)) >= spacing for q in picked):
            picked.append(t)
        if len(picked) == k:
            break
    return np.array(picked).reshape(-1, 2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--targets", type=int, default=3, help="missed goals to adapt to (default: 3)")
    ap.add_argument("--seed", type=int, default=99, help="seed of the candidate goals (default: 99)")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--attempts", type=int, default=3, help="publications of one goal at most (default: 3)")
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds to wait for a version (default: 240)")
    ap.add_argument("--policy", default=None, help="policy file (default: the shipped default)")
    args = ap.parse_args()

    from xcsf_policy import DEFAULT_POLICY
    policy = args.policy or str(_common.ROOT / DEFAULT_POLICY)
    goals = missed_targets(policy, args.targets, args.seed)
    print(f"{len(goals)} goals the policy misses in-process, 0.1 m apart at least: {np.round(goals, 4).tolist()}")
    scratch = Path(tempfile.mkdtemp(prefix="bench_online_"))
    bag_dir = scratch / "bags" / "live"
    cmd = [sys.executable, "-m", "reach_cli.main", "bringup", "--loopback", "--mode", args.mode,
           "--policy", policy, "--bag-dir", str(bag_dir)]
    proc = subprocess.Popen(cmd, cwd=_common.ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rows = []
    from reach_cli.ros_client import RosClient
    import rclpy
    rclpy.init()
    client = None
    try:
        client = RosClient("bench_online")
        if not client.wait_for_simulator(60.0):
            print("the simulator did not come up")
            return 1
        client.goal_subscribers_matched(settle=1.0, timeout=60.0)
        time.sleep(3.0)          # let the tuner and the policy node finish starting
        for goal in goals:
            ok, before = client.reach(goal, controller="policy")
            miss = before.result if ok else None
            t0 = time.monotonic()
            row = {"goal": goal, "before": miss, "first": None, "reach": None, "versions": 0}
            for attempt in range(args.attempts):
                seen = len(client.parameters)
                client.publish_goal(goal)
                got = client.wait(lambda: len(client.parameters) > seen or None, args.timeout)
                if not got:
                    break
                msg = client.parameters[-1]
                row["versions"] += 1
                t_version = time.monotonic() - t0
                row["first"] = row["first"] if row["first"] is not None else t_version
                # the policy node applies the version, then the goal is tried with it
                time.sleep(1.0)
                ok, after = client.reach(goal, controller="policy")
                if ok and after.result.reached and after.result.policy_version >= msg.policy_version:
                    row["reach"] = t_version
                    row["after"] = after.result
                    break
            rows.append(row)
            secs = lambda v: "-" if v is None else f"{v:.1f} s"
            print(f"goal ({goal[0]:+.4f}, {goal[1]:+.4f}): before J {miss.cost:+.5f} reached "
                  f"{miss.reached}; first version after {secs(row['first'])}; a reaching version "
                  f"after {secs(row['reach'])} ({row['versions']} versions)", flush=True)
    finally:
        if client is not None:
            client.close()
        rclpy.try_shutdown()
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    reached = [r["reach"] for r in rows if r["reach"] is not None]
    firsts = [r["first"] for r in rows if r["first"] is not None]
    print(_common.table([
        ["missed goals", str(len(rows)), ""],
        ["a first accepted version", f"{len(firsts)} / {len(rows)}",
         f"median {np.median(firsts):.1f} s, max {max(firsts):.1f} s" if firsts else "-"],
        ["a version that reaches the goal", f"{len(reached)} / {len(rows)}",
         f"median {np.median(reached):.1f} s, max {max(reached):.1f} s (goal <= 60 s)" if reached else "-"],
    ], ["online adaptation (" + args.mode + ")", "count", "goal published -> version"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
