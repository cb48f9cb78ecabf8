#!/usr/bin/env python3
"""adaptive-reach view: latency state -> viewer, and what a connected viewer costs the ROS loop.

The viewer is `adaptive-reach view` as a child process on this run's ROS domain (DDS on loopback); the
client is Foxglove's ws-protocol client on node (test/js/client.js, npm-installed into build/viewer_js),
subscribed to every channel and decoding every message.
  latency   a publisher here sends ArmState at 100 Hz (header stamp = wall time at publish); the client
            takes receipt wall time - stamp: DDS -> viewer -> WebSocket -> decoded, on one machine.
  overhead  bench_ros_loop's loops (lockstep policy composed, as bringup --mode lockstep runs it; 100 Hz
            realtime, simulator and policy as two processes) with no viewer and with the viewer and a
            client connected, alternated in the same run: lockstep steps/s ratio, 100 Hz p99 jitter.
Goals (issue 21): latency p99 <= 20 ms; with a viewer, lockstep loses <= 5 % and 100 Hz p99 jitter
stays <= 1 ms.  Bounded: about 3 minutes with the defaults.
Run: python benchmarks/bench_viewer.py [--latency S] [--lockstep S] [--rt100 S] [--repeat N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import _common
import numpy as np

import bench_ros_loop as loop
from reach_cli.processes import ROOT, loopback_env, wait_until

JS_SRC = ROOT / "test" / "js"
JS_DIR = ROOT / "build" / "viewer_js"


def js_client() -> list:
    """[node, client.js] with the Foxglove client installed (npm), or SystemExit saying why not."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        raise SystemExit("bench_viewer: node and npm are needed for the Foxglove client")
    JS_DIR.mkdir(parents=True, exist_ok=True)
    want = (JS_SRC / "package.json").read_text()
    stamp = JS_DIR / ".installed_package.json"
    if not stamp.exists() or stamp.read_text() != want or not (JS_DIR / "node_modules").is_dir():
        (JS_DIR / "package.json").write_text(want)
        subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error"], cwd=JS_DIR, check=True,
                       timeout=600)
        stamp.write_text(want)
    shutil.copy(JS_SRC / "client.js", JS_DIR / "client.js")
    return [node, str(JS_DIR / "client.js")]


class Viewer:
    """`adaptive-reach view` on a free port with a client connected (both child processes)."""

    def __init__(self, client: list, client_args=()):
        env = loopback_env(domain=loop.DOMAIN)
        self.proc = subprocess.Popen([sys.executable, "-m", "reach_cli.main", "view", "--port", "0"], cwd=ROOT,
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline()
        if "ws://" not in line:
            self.proc.kill()
            raise RuntimeError(f"the viewer did not start: {line!r}")
        self.url = line.split("on ", 1)[1].split()[0]
        self.client = subprocess.Popen(client + [self.url, "--seconds", "3600", *client_args], cwd=JS_DIR,
                                       stdout=subprocess.PIPE, text=True)
        time.sleep(1.5)          # connected and subscribed

    def stop(self) -> dict:
        self.client.terminate()
        out, _ = self.client.communicate(timeout=20)
        self.proc.terminate()
        self.proc.wait(timeout=20)
        lines = [json.loads(x) for x in out.splitlines() if x.strip()]
        return lines[-1] if lines and lines[-1]["event"] == "summary" else {}


def latency(client: list, seconds: float, rate: float = 100.0) -> dict:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from adaptive_reach.msg import ArmState
    from arm_sim import cdr
    v = Viewer(client, ["--latency", "--topics", "/arm/state"])
    rclpy.init()
    node = rclpy.create_node("bench_viewer_states")
    pub = node.create_publisher(ArmState, "arm/state", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    try:
        wait_until(lambda: pub.get_subscription_count() > 0, 20.0)
        time.sleep(1.0)
        n = int(seconds * rate)
        t_next = time.monotonic()
        for k in range(n):
            data = cdr.encode_arm_state(time.time_ns(), (0.6, 0.8 + 1e-4 * k), (0.0, 0.0), np.zeros(6), (0.3, 0.5),
                                        (0.0, 0.0), (0.0, 0.45), 1, k, False)
            pub.publish(data)
            t_next += 1.0 / rate
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.5)
    finally:
        summary = v.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return {"sent": n, **(summary.get("latency_ms") or {}), "failures": summary.get("failures")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--latency", type=float, default=20.0, help="s of 100 Hz states for the latency")
    ap.add_argument("--lockstep", type=float, default=10.0, help="s of each lockstep run")
    ap.add_argument("--rt100", type=float, default=30.0, help="s of each 100 Hz run")
    ap.add_argument("--repeat", type=int, default=1, help="baseline/viewer pairs of each loop")
    ap.add_argument("--quick", action="store_true", help="a few seconds each")
    args = ap.parse_args()
    if args.quick:
        args.latency, args.lockstep, args.rt100 = 5.0, 3.0, 5.0
    client = js_client()
    from arm_sim import ArmParams, make_target_sets
    targets = make_target_sets(ArmParams())["L"][list(loop.TARGET_ROWS)]
    log_root = ROOT / "log" / "bench_viewer"
    log_root.mkdir(parents=True, exist_ok=True)
    print(f"bench_viewer: {os.cpu_count()} cores, ROS_DOMAIN_ID {loop.DOMAIN}, DDS on loopback, load "
          f"{loop.loadavg()}", flush=True)

    lat = latency(client, args.latency)
    print(f"latency state -> viewer (decoded by the client), {lat['sent']} states at 100 Hz: "
          f"n {lat.get('n')}, median {lat.get('p50', float('nan')):.2f} ms, p99 {lat.get('p99', float('nan')):.2f} ms, "
          f"max {lat.get('max', float('nan')):.2f} ms, decoding failures {lat.get('failures')}", flush=True)

    rows, runs = [], {}
    for rep in range(args.repeat):
        for kind, mode, seconds, comp in (("lockstep", "lockstep", args.lockstep, True),
                                          ("100 Hz", "realtime", args.rt100, False)):
            order = (False, True) if rep % 2 == 0 else (True, False)
            for with_viewer in order:
                v = Viewer(client) if with_viewer else None
                try:
                    o = loop.run_loop(f"{kind}{', viewer' if with_viewer else ''}", mode, "policy", "events",
                                      seconds, rate=100.0, substeps=5, record=True, log_root=log_root,
                                      targets=targets, composed=comp)
                finally:
                    seen = v.stop() if v is not None else {}
                runs.setdefault((kind, with_viewer), []).append(o)
                jit = np.abs(o.periods_us - 1e4) if o.periods_us.size else np.zeros(0)
                rows.append([o.name, f"{o.window:.1f}", o.episodes, f"{o.steps / o.window:,.0f}",
                             f"{loop.pct(jit, 99):.0f}" if mode == "realtime" else "-",
                             o.missed if mode == "realtime" else "-",
                             (seen.get("counts") or {}).get("/arm/state", "-") if with_viewer else "-",
                             (seen.get("counts") or {}).get("/arm/scene", "-") if with_viewer else "-",
                             f"{o.machine:.0f} %"])
                print(f"  done: {o.name}", flush=True)
    print(_common.table(rows, ["run", "window (s)", "episodes", "steps/s", "p99 |jitter| (us)", "missed",
                               "states to the client", "scenes to the client", "machine busy"]))

    def steps_rate(key):
        return sum(o.steps for o in runs[key]) / sum(o.window for o in runs[key])

    ratio = steps_rate(("lockstep", True)) / steps_rate(("lockstep", False))
    jit_v = max(loop.pct(np.abs(o.periods_us - 1e4), 99) for o in runs[("100 Hz", True)])
    jit_b = max(loop.pct(np.abs(o.periods_us - 1e4), 99) for o in runs[("100 Hz", False)])
    print("\nGoals:")
    print(f"  latency state -> viewer p99 {lat.get('p99', float('nan')):.2f} ms (goal <= 20 ms) -> "
          f"{'met' if lat.get('p99') is not None and lat['p99'] <= 20 else 'NOT met'}")
    print(f"  lockstep with a viewer: {ratio:.3f}x the steps/s without (goal >= 0.95) -> "
          f"{'met' if ratio >= 0.95 else 'NOT met'}")
    print(f"  100 Hz with a viewer: p99 jitter {jit_v:.0f} us (without: {jit_b:.0f} us; goal <= 1000 us) -> "
          f"{'met' if jit_v <= 1000 else 'NOT met'}")


if __name__ == "__main__":
    main()
