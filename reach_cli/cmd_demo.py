"""adaptive-reach demo: what exists of the main job, run end to end.

Brings up the simulator node (lockstep), drives one episode over ROS with an open-loop command
sequence, records it to a bag under bags/demo/ and prints the episode summary and the bag's info.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("--bag-dir", default="bags/demo", help="where the demo's episode bags go")
    p.add_argument("--target", default="-0.05,0.45", help="target 'X,Y' in m")


def open_loop_sequence(steps: int = 60) -> np.ndarray:
    """A hand-made burst: shoulder and elbow flexors, then their extensors as a brake (K, 6)."""
    u = np.zeros((steps, 6))
    u[:12, 0], u[:12, 2] = 0.10, 0.05
    u[12:24, 1], u[12:24, 3] = 0.12, 0.06
    return u


def run(args) -> int:
    from arm_sim import ArmParams, parse_targets
    from arm_sim import bags
    from reach_cli.processes import NodeProcess, loopback_env

    p = ArmParams()
    _, target = parse_targets(p, args.target)
    bag_dir = Path(args.bag_dir).resolve()
    print(f"[demo 1/3] starting the arm_sim node (lockstep, recording to {bag_dir})", flush=True)
    import rclpy
    env = loopback_env()
    sim = NodeProcess("arm_sim", {"mode": "lockstep", "bag_dir": str(bag_dir), "idle_rate": 0.0},
                      env=env, log_dir=bag_dir / "logs")
    rclpy.init()
    from reach_cli.ros_client import RosClient
    client = RosClient("adaptive_reach_demo")
    try:
        if not client.wait_for_simulator(30.0):
            print(sim.log(), file=sys.stderr)
            raise RuntimeError("the arm_sim node did not come up")
        print(f"[demo 2/3] one open-loop episode towards ({target[0, 0]:.3f}, {target[0, 1]:.3f}) over ROS",
              flush=True)
        t0 = time.perf_counter()
        result = client.lockstep_episode(target[0], open_loop_sequence(), controller="open_loop")
        wall = time.perf_counter() - t0
        print(f"  J={result.cost:+.5f}  reached={result.reached}  outcome={result.outcome}  "
              f"steps={result.steps}  effort={result.effort:.4g}  final distance={result.final_distance:.3f} m"
              f"  ({wall:.2f} s wall)")
        print(f"[demo 3/3] the episode's bag: {result.bag_path}")
        print(bags.bag_info(result.bag_path))
    finally:
        client.close()
        rclpy.try_shutdown()
        sim.stop()
    return 0
