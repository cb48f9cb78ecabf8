"""adaptive-reach monitor: a live view of episodes (target, controller, policy version, J, reached)
and of policy updates, until Ctrl-C (or --count episodes)."""

from __future__ import annotations

import collections
import time


def add_arguments(p) -> None:
    p.add_argument("--count", type=int, default=0,
                   help="stop after this many episodes (default: 0, until Ctrl-C or SIGTERM)")
    p.add_argument("--window", type=int, default=20,
                   help="the success column: share of the last N policy episodes that reached (default: 20)")


class SuccessWindow:
    """Share of the last n policy episodes that reached their target (the monitor's last column:
    it falls when the arm changes under the policy, and comes back with an adapted version)."""

    def __init__(self, n: int):
        self.reached: "collections.deque[bool]" = collections.deque(maxlen=n)

    def add(self, controller: str, reached: bool) -> None:
        if controller == "policy":
            self.reached.append(bool(reached))

    def text(self) -> str:
        if not self.reached:
            return "-"
        k = len(self.reached)
        return f"{100.0 * sum(self.reached) / k:.0f} % of {k}"


def run(args) -> int:
    import rclpy

    from reach_ros.ros_client import RosClient, init_for_command

    from reach_cli.checks import number
    number("--count", args.count, 0, integer=True, meaning="0: until Ctrl-C")
    number("--window", args.window, 1, integer=True)
    init_for_command()
    client = RosClient("adaptive_reach_monitor")
    seen_r, seen_p = 0, 0
    window = SuccessWindow(args.window)
    print(f"{'time':>8}  {'episode':>7}  {'controller':<11} {'ver':>4}  {'target':>16}  {'J':>9}  "
          f"{'outcome':<10} policy success (last {args.window})", flush=True)
    t0 = time.monotonic()
    try:
        while True:
            time.sleep(0.05)
            while seen_p < len(client.parameters):
                m = client.parameters[seen_p]
                seen_p += 1
                print(f"{time.monotonic() - t0:8.1f}  policy version {m.policy_version} ({m.source})", flush=True)
            while seen_r < len(client.results):
                r = client.results[seen_r]
                seen_r += 1
                window.add(r.controller, r.reached)
                print(f"{time.monotonic() - t0:8.1f}  {r.episode_id:>7}  {r.controller:<11} {r.policy_version:>4}  "
                      f"({r.target.x:+.3f}, {r.target.y:+.3f})  {r.cost:+9.5f}  {r.outcome:<10} {window.text()}",
                      flush=True)
            if args.count and seen_r >= args.count:
                return 0
            if not client.spinning:
                print(f"monitor: stopped listening ({client.spin_error or 'the ROS context ended'})")
                return 1
    except KeyboardInterrupt:          # Ctrl-C, and SIGTERM (reach_ros.ros_client.Terminated)
        return 0
    finally:
        client.close()
        rclpy.try_shutdown()
