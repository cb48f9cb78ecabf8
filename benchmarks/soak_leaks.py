"""Leak soak: back-to-back lockstep episodes through the live system; memory, file descriptors, speed.

`adaptive-reach bringup --mode lockstep` (its default layout, tuner online) on a loopback ROS domain
of its own, in a scratch folder; one client sends Reach goals to the policy node back to back (targets
cycling through the test set T) until --episodes episodes have ended or --max-minutes have passed.
Each node process's RSS and open file descriptors (the simulator's recorder child included) are read at
--marks episodes (default 100, 1,000 and the last); the change from 1,000 to the end must stay within
5 %.  Steps/s (control steps of the ended episodes per wall second) over the first and the last
--window episodes after the first 100: the end's ratio to the start's.

    python benchmarks/soak_leaks.py --episodes 10000 --max-minutes 15

--recorder-only: no ROS, no nodes; the simulator core (arm_sim.Simulator, its bags written by the
recorder child process as in the node) runs --steps-step episodes back to back with random commands,
and the child's RSS and file descriptors are read every --every episodes: the recorder's memory over
many more episodes than the live system runs in the same time.  --inline writes in this process
instead (simulator.BagRecorder, the code the child runs) and also prints the entries of bags'
metadata-scalar cache.  Bags are deleted a few episodes after they are closed (--keep-bags keeps them).

    python benchmarks/soak_leaks.py --recorder-only --episodes 20000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
from soak_chaos import Bringup, children, rss_kb


def fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def snapshot(pids: dict) -> dict:
    out = {}
    for name, pid in pids.items():
        out[name] = {"rss_kb": rss_kb(pid), "fds": fds(pid)}
        for c in children(pid):
            out[f"{name} child"] = {"rss_kb": rss_kb(c), "fds": fds(c)}
    return out


def recorder_only(args) -> int:
    """The --recorder-only soak (module docstring); exit code 1 if the RSS from 1,000 episodes (or the
    first mark) to the end grew by more than 5 % or file descriptors grew."""
    import shutil
    import numpy as np
    from arm_sim import ArmParams, bags, make_target_sets
    from arm_sim.simulator import Simulator

    work = Path(args.dir or tempfile.mkdtemp(prefix="soak_recorder_"))
    bag_dir = work / "bags"
    errors = []
    params = ArmParams()
    sim = Simulator(params, bag_dir=bag_dir, background=True, encode_states=True,
                    recorder_process=not args.inline, on_error=errors.append)
    targets = make_target_sets(params)["T"]
    rng = np.random.default_rng(args.seed)
    if args.inline:
        pid, who = os.getpid(), "this process (inline BagRecorder)"
    else:
        pid, who = sim.recorder._link.proc.pid, "the recorder child"
    print(f"soak_leaks --recorder-only: {args.episodes} episodes of {args.steps} steps, {who} "
          f"(pid {pid}), folder {work}", flush=True)
    rows = []
    written = []
    t0 = time.monotonic()
    try:
        for k in range(1, args.episodes + 1):
            sim.reset(targets[k % len(targets)], controller="policy", policy_version=1)
            for _ in range(args.steps):
                sim.apply(rng.uniform(0.0, 0.2, 6), "policy", 1)
                if not sim.running:
                    break
            if sim.running:
                sim.end_episode("timeout")
            # as in the node, where the EpisodeResult waits for the bag: the next episode starts
            # once this one's bag is written, closed and synced
            if not sim.recorder.drain(60.0):
                errors.append(f"episode {k}: its bag not written in 60 s")
            written.append(Path(sim.bag_path))
            if not args.keep_bags:
                shutil.rmtree(written.pop(0), ignore_errors=True)
            if k % args.every == 0 or k in (100, args.episodes):
                row = {"episodes": k, "rss_kb": rss_kb(pid), "fds": fds(pid),
                       "s": round(time.monotonic() - t0, 1)}
                if args.inline:
                    row["yaml scalar cache entries"] = bags._scalar_str.cache_info().currsize
                rows.append(row)
                print("  " + ", ".join(f"{a} {b}" for a, b in row.items()), flush=True)
            if time.monotonic() - t0 > 60 * args.max_minutes:
                break
    finally:
        sim.close()
    ref = next((r for r in rows if r["episodes"] >= 1000), rows[0])
    last = rows[-1]
    growth = 100 * (last["rss_kb"] / ref["rss_kb"] - 1)
    later = [r for r in rows if r["episodes"] >= last["episodes"] // 2]
    figures = {"episodes": last["episodes"], "steps per episode": args.steps, "writer": who,
               "rows": rows, "recording errors": errors[:5],
               f"rss % {ref['episodes']} -> {last['episodes']}": round(growth, 2),
               f"rss % {later[0]['episodes']} -> {last['episodes']}":
                   round(100 * (last["rss_kb"] / later[0]["rss_kb"] - 1), 2),
               "fds": (ref["fds"], last["fds"]), "folder": str(work)}
    print(json.dumps(figures, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    flat = abs(growth) <= 5.0 and last["fds"] <= ref["fds"]
    print(f"soak_leaks --recorder-only: {last['episodes']} episodes in {last['s']:.0f} s; RSS "
          f"{ref['rss_kb']:,} kB at {ref['episodes']} -> {last['rss_kb']:,} kB at {last['episodes']} "
          f"({growth:+.2f} %), fds {ref['fds']} -> {last['fds']}: {'flat within 5 %' if flat else 'NOT flat'}; "
          f"{len(errors)} recording errors")
    return 0 if flat and not errors else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=10_000)
    ap.add_argument("--recorder-only", action="store_true",
                    help="the recorder alone, without ROS (see the module docstring)")
    ap.add_argument("--inline", action="store_true", help="--recorder-only: write in this process")
    ap.add_argument("--steps", type=int, default=60, help="--recorder-only: control steps per episode")
    ap.add_argument("--every", type=int, default=1000, help="--recorder-only: episodes between readings")
    ap.add_argument("--keep-bags", action="store_true", help="--recorder-only: keep every bag")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-minutes", type=float, default=60.0, help="stop after this long whatever the count")
    ap.add_argument("--window", type=int, default=500, help="episodes per steps/s window")
    ap.add_argument("--marks", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--dir", default="")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    if args.episodes < 2 or args.max_minutes <= 0 or args.window < 1 or args.steps < 1 or args.every < 1:
        ap.error("--episodes >= 2, --max-minutes > 0, --window >= 1, --steps >= 1, --every >= 1")
    if args.recorder_only:
        return recorder_only(args)

    import rclpy
    from arm_sim import ArmParams, make_target_sets
    from reach_cli.processes import loopback_env
    from reach_cli.ros_client import RosClient

    work = Path(args.dir or tempfile.mkdtemp(prefix="soak_leaks_"))
    bag_dir = work / "bags" / "live"
    bag_dir.mkdir(parents=True, exist_ok=True)
    domain = 110 + os.getpid() % 50
    env = loopback_env(domain=domain)
    os.environ.update({k: env[k] for k in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE",
                                           "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    bringup = Bringup([sys.executable, "-m", "reach_cli.main", "bringup", "--mode", "lockstep", "--loopback",
                       "--no-respawn", "--bag-dir", str(bag_dir)], env, work / "bringup.log")
    if not bringup.ready.wait(60):
        bringup.stop()
        print("bringup did not start", file=sys.stderr)
        return 1
    time.sleep(8.0)
    targets = make_target_sets(ArmParams())["T"]
    rclpy.init()
    client = RosClient("soak_leaks")
    for sub in list(client.node.subscriptions):
        if sub.topic_name == "/arm/state":
            client._call(client.node.destroy_subscription, sub)
    marks = sorted(set(m for m in args.marks if m < args.episodes))
    snaps = {}
    ends = []               # (time.monotonic() at the end, steps) per episode
    failures = 0
    t0 = time.monotonic()
    deadline = t0 + 60 * args.max_minutes
    print(f"soak_leaks: up to {args.episodes} episodes or {args.max_minutes:g} min, folder {work}", flush=True)
    try:
        k = 0
        while len(ends) < args.episodes and time.monotonic() < deadline and bringup.proc.poll() is None:
            target = targets[k % len(targets)]
            k += 1
            try:
                ok, res = client.reach(target, controller="policy", timeout=60.0)
            except Exception as exc:  # noqa: BLE001
                failures += 1
                print(f"  goal failed: {type(exc).__name__}: {exc}", flush=True)
                continue
            if not ok:
                failures += 1
                continue
            ends.append((time.monotonic(), int(res.result.steps)))
            n = len(ends)
            if n in marks:
                snaps[n] = snapshot(bringup.pids)
            if n % 500 == 0:
                print(f"  {n} episodes, {time.monotonic() - t0:.0f} s", flush=True)
        snaps[len(ends)] = snapshot(bringup.pids)
    finally:
        client.close()
        rclpy.try_shutdown()
        bringup.stop()

    def rate(window):
        if len(window) < 2:
            return float("nan")
        return sum(s for _, s in window[1:]) / (window[-1][0] - window[0][0])

    n = len(ends)
    skip = min(100, n // 4)
    w = min(args.window, max(2, (n - skip) // 2))
    start, end = rate(ends[skip:skip + w]), rate(ends[-w:])
    ref = 1000 if 1000 in snaps else min(snaps)
    last = max(snaps)
    growth = {}
    for name in snaps[last]:
        a, b = snaps[ref].get(name), snaps[last][name]
        if a:
            growth[name] = {"rss %": round(100 * (b["rss_kb"] / a["rss_kb"] - 1), 2) if a["rss_kb"] else None,
                            "fds": (a["fds"], b["fds"])}
    figures = {"episodes": n, "failures": failures, "minutes": round((time.monotonic() - t0) / 60, 1),
               "snapshots": snaps, f"growth {ref} -> {last}": growth,
               "steps/s start": round(start, 1), "steps/s end": round(end, 1),
               "end / start": round(end / start, 3) if start == start and start else None,
               "window": w, "folder": str(work)}
    print(json.dumps(figures, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    flat = all((g["rss %"] is None or abs(g["rss %"]) <= 5.0) and g["fds"][1] <= g["fds"][0] * 1.05 + 0.5
               for g in growth.values())
    print(f"soak_leaks: {n} episodes in {figures['minutes']} min ({failures} failed goals); RSS and fds "
          f"{ref} -> {last}: {'flat within 5 %' if flat else 'NOT flat'}; steps/s {start:.0f} -> {end:.0f} "
          f"(x{figures['end / start']})")
    return 0 if flat and failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
