"""adaptive-reach demo (`make live-demo`): the live system over ROS, end to end.

Brings up the simulator (lockstep), the NOPS planner and the XCSF policy nodes as child processes,
reaches A and B with the planner and a few learning targets with the shipped policy, all over ROS topics
and actions, records every episode to bags under bags/demo/, and prints a table of the episodes, the
policy's cost per trajectory against the planner's, and one bag's listing.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def add_arguments(p) -> None:
    from xcsf_policy import DEFAULT_POLICY
    from reach_cli.common import data_root
    p.add_argument("--bag-dir", default=str(data_root() / "bags" / "demo"),
                   help="where the demo's episode bags (in a folder per run) and the nodes' logs go")
    p.add_argument("--policy", default=DEFAULT_POLICY,
                   help=f"policy file for the policy node (default: {DEFAULT_POLICY})")
    p.add_argument("--policy-targets", type=int, default=5, help="learning targets reached by the policy")


def run(args) -> int:
    from reach_cli.checks import require_ros
    require_ros("demo")                # before any node starts: one message, not a traceback per node
    import rclpy

    from arm_sim import ArmParams, bags, make_target_sets
    from reach_cli.processes import NodeProcess, loopback_env
    from reach_ros.ros_client import RosClient

    p = ArmParams()
    sets = make_target_sets(p)
    bag_dir = Path(args.bag_dir).resolve() / time.strftime("%Y%m%d_%H%M%S")
    env = loopback_env()
    from xcsf_policy import DEFAULT_POLICY, default_policy_file
    # The default from any folder: the repository's or the package share folder's copy.
    policy_file = Path(default_policy_file() if args.policy == DEFAULT_POLICY else args.policy).resolve()
    print(f"[demo 1/4] starting arm_sim (lockstep), nops_planner and xcsf_policy ({policy_file.name}); "
          f"bags in {bag_dir}", flush=True)
    nodes = [NodeProcess("arm_sim", {"mode": "lockstep", "bag_dir": str(bag_dir), "idle_rate": 10.0}, env=env,
                         log_dir=bag_dir / "logs"),
             NodeProcess("nops_planner", {}, env=env, log_dir=bag_dir / "logs")]
    if policy_file.exists():
        nodes.append(NodeProcess("xcsf_policy", {"policy_file": str(policy_file)}, env=env,
                                 log_dir=bag_dir / "logs"))
    rclpy.init()
    client = RosClient("adaptive_reach_demo")
    rows = []
    try:
        if not client.wait_for_simulator(60.0):
            for n in nodes:
                print(n.log(), file=sys.stderr)
            raise RuntimeError("the arm_sim node did not come up")
        print("[demo 2/4] NOPS (re-planning every step) reaches A and B over ROS", flush=True)
        for name in ("A", "B"):
            t0 = time.perf_counter()
            ok, res = client.reach(sets[name], controller="nops", timeout=300.0)
            rows.append((f"nops -> {name}", res if ok else None, time.perf_counter() - t0))
        if policy_file.exists():
            print(f"[demo 3/4] the XCSF policy reaches {args.policy_targets} learning targets over ROS", flush=True)
            for i in range(args.policy_targets):
                t0 = time.perf_counter()
                ok, res = client.reach(sets["L"][i], controller="policy", timeout=60.0)
                rows.append((f"policy -> L[{i}]", res if ok else None, time.perf_counter() - t0))
        else:
            print(f"[demo 3/4] no policy file at {policy_file}: skipped (adaptive-reach train makes one)")
        print("[demo 4/4] episodes")
        print(f"  {'episode':<16} {'J':>10} {'reached':>8} {'duration':>9} {'effort':>9} {'wall s':>8}  bag")
        for label, res, wall in rows:
            if res is None:
                print(f"  {label:<16} goal rejected")
                continue
            r = res.result
            print(f"  {label:<16} {r.cost:>+10.5f} {str(r.reached):>8} {r.duration:>8.2f}s {r.effort:>9.3g} "
                  f"{wall:>8.2f}  {Path(r.bag_path).name}")
        done = [res.result for _, res, _ in rows if res is not None]
        if done:
            print(f"\nfirst bag ({done[0].bag_path}):")
            print(bags.bag_info(done[0].bag_path))
    finally:
        client.close()
        rclpy.try_shutdown()
        for n in nodes:
            n.stop()
    return 0
