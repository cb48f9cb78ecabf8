"""Adaptation to a changed arm, live: the arm changes under the running system -> the tuner's
accepted version that restores L.

Starts the live system (reach_cli.cmd_bringup.start_system: lockstep by default, every node
setting its default) in a scratch folder, runs a few L episodes on the nominal arm, changes the
arm through the simulator's arm/change service (--change, default payload=1) and keeps sending L
targets to the policy node, one episode after the other as a user would, until the tuner says it
noticed the change; then waits for the tuner's version on /policy/parameters.  Timed: the change ->
the version published.  The version is then run on all of L through the live system (success and
mean J), against NOPS on the changed arm planned with its true parameters (in-process).

Baselines measured in the same run: L on the changed arm with the version before (in-process,
true parameters), and (unless --no-offline) the offline model-based adaptation with the command's
full budget (reach_cli.adaptation.adapt_model_based: all 50 L targets, 15 iterations of 50
candidates), its wall time and L's J after it.

    python benchmarks/bench_live_adaptation.py [--change payload=1] [--mode lockstep]
                                               [--no-offline] [--tuner drift.iterations=10]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _common  # noqa: F401 - the repo on sys.path, one BLAS thread


def wait_for_log(node, mark: str, timeout: float, nodes) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if mark in node.log():
            return True
        if not all(n.alive() for n in nodes):
            raise RuntimeError("a node died: " + "; ".join(n.log()[-500:] for n in nodes))
        time.sleep(0.1)
    return mark in node.log()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--change", default="payload=1", help="the arm's change (default: payload=1)")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--policy", default=None, help="policy file (default: the shipped default)")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="seconds to wait for the version (default: 600)")
    ap.add_argument("--no-offline", action="store_true",
                    help="skip the offline full-budget adaptation baseline")
    ap.add_argument("--tuner", action="append", default=[], metavar="NAME=VALUE",
                    help="a tuner parameter over its default, e.g. drift.iterations=10 "
                         "(repeatable)")
    args = ap.parse_args()

    from arm_sim import make_target_sets
    from arm_sim.perturbation import parse_change
    from reach_cli import adaptation as ad
    from reach_cli.cmd_bringup import start_system
    from reach_cli.evaluation import evaluate_nops
    from reach_cli.processes import loopback_env
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.policy import XCSFPolicy

    change = parse_change(args.change)
    policy_file = args.policy or str(_common.ROOT / DEFAULT_POLICY)
    policy = XCSFPolicy.load(policy_file)
    base = policy.params
    true = change.apply(base)
    L = make_target_sets(base)["L"]
    tuner_params = {}
    for item in args.tuner:
        name, _, value = item.partition("=")
        tuner_params[name] = float(value) if "." in value or "e" in value else int(value)

    domain = 150 + os.getpid() % 50
    env = loopback_env(domain=domain)
    os.environ.update({k: env[k] for k in ("FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_DOMAIN_ID",
                                           "FASTDDS_DEFAULT_PROFILES_FILE",
                                           "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    scratch = Path(tempfile.mkdtemp(prefix="bench_live_adaptation_"))
    nodes = start_system(args.mode, policy_file, str(scratch / "bags" / "live"), env=env,
                         tuner_params=tuner_params)
    tuner = nodes[-1]
    import rclpy
    from adaptive_reach.srv import ChangeArm
    from reach_cli.ros_client import RosClient
    rclpy.init()
    client = None
    out = {}
    try:
        client = RosClient("bench_live_adaptation")
        up = client.wait_for_simulator(60.0) and wait_for_log(tuner, "ceps_tuner ready", 60, nodes)
        if not up:
            print("the system did not come up")
            return 1
        change_cli = client.node.create_client(ChangeArm, "arm/change")
        if not change_cli.wait_for_service(timeout_sec=20.0):
            print("no arm/change service")
            return 1
        for t in L[:3]:                               # the nominal arm: as the tuner's model says
            client.reach(t, controller="policy")
        v0 = client.reach(L[3], controller="policy")[1].result.policy_version
        req = ChangeArm.Request()
        req.change = args.change
        seen = len(client.parameters)
        t0 = time.monotonic()
        fut = client._call(change_cli.call_async, req)
        if not client.wait(fut.done, 10.0) or not fut.result().success:
            print(f"the change was refused: {fut.result().message if fut.done() else 'no answer'}")
            return 1
        print(f"arm changed: {fut.result().message}", flush=True)
        driven, noticed = [], None
        for k in range(200):                          # L targets until the tuner notices
            ok, r = client.reach(L[(4 + k) % len(L)], controller="policy")
            if ok:
                driven.append(r.result)
            if "changed arm: " in tuner.log():
                noticed = time.monotonic() - t0
                break
        if noticed is None:
            print("the tuner did not notice the change in 200 episodes")
            return 1
        print(f"noticed after {len(driven)} episodes, {noticed:.1f} s", flush=True)
        got = client.wait(lambda: len(client.parameters) > seen or None, args.timeout)
        if not got:
            print(f"no version within {args.timeout:g} s:\n{tuner.log()[-3000:]}")
            return 1
        t_version = time.monotonic() - t0
        msg = client.parameters[seen]
        print(f"version {msg.policy_version} ({msg.source}) after {t_version:.1f} s", flush=True)
        lines = [s for s in tuner.log().splitlines() if "changed arm: " in s]
        print("\n".join("  " + s[s.index("changed arm: "):] for s in lines), flush=True)
        # The new version on all of L, live
        client.wait(lambda: False, 1.0)
        results = []
        for t in L:
            ok, r = client.reach(t, controller="policy")
            results.append(r.result if ok else None)
        whole = [r for r in results if r is not None]
        versions = {r.policy_version for r in whole}
        out["live_success"] = float(np.mean([r.reached for r in whole]))
        out["live_J"] = float(np.mean([r.cost for r in whole]))
        print(f"L with version {sorted(versions)} live: {100 * out['live_success']:.0f} % "
              f"reached, J {out['live_J']:+.5f}", flush=True)
    finally:
        if client is not None:
            client.close()
        rclpy.try_shutdown()
        for n in nodes:
            n.stop()

    theta0 = policy.get_param_vector()
    after_change = ad.evaluate_theta_on(policy, true, theta0, L)
    before = ad.evaluate_theta_on(policy, base, theta0, L)
    nops = evaluate_nops(true, L, jobs=1, show=False)
    ratio = out["live_J"] / nops["J_mean"]
    rows = [["L before the change (in-process)", f"{100 * before['success']:.0f} %",
             f"{before['J_mean']:+.5f}", ""],
            ["L after the change, version " + str(v0) + " (in-process)",
             f"{100 * after_change['success']:.0f} %", f"{after_change['J_mean']:+.5f}", ""],
            [f"live: the change -> version {msg.policy_version} published",
             f"{100 * out['live_success']:.0f} %", f"{out['live_J']:+.5f}",
             f"{t_version:.1f} s (goal <= 120 s); noticed after {len(driven)} episodes, "
             f"{noticed:.1f} s"],
            ["NOPS on the changed arm (true parameters)", f"{100 * nops['success']:.0f} %",
             f"{nops['J_mean']:+.5f}", f"live version's J / NOPS's: {ratio:.3f} (goal >= 0.9)"]]
    if not args.no_offline:
        real = ad.RealArm(policy, true)
        t = time.perf_counter()
        full = ad.adapt_model_based(policy, real, L, np.random.default_rng(0), iterations=15)
        wall = time.perf_counter() - t
        ev = ad.evaluate_theta_on(policy, true, full.theta, L)
        rows.append(["offline, the command's full budget (50 L targets x 15 x 50)",
                     f"{100 * ev['success']:.0f} %", f"{ev['J_mean']:+.5f}",
                     f"{wall:.1f} s, {full.virtual_episodes:,} virtual episodes; live / offline "
                     f"wall: {t_version / wall:.2f}"])
    print(_common.table(rows, [f"{change.describe()} ({args.mode})", "L success",
                               "L mean J", "time"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
