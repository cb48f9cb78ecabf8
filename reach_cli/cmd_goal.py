"""adaptive-reach goal X Y [--controller policy|nops] [--topic]: send a target, print the episode result.

By default a Reach goal to the policy (or planner) node, with the result printed when the episode ends;
--topic publishes a PointStamped on /goal instead (as RViz's Publish Point does: the policy node drives
the episode and the tuner, in online mode, queues the target) and waits for the episode's result.
"""

from __future__ import annotations

import math
import sys


#: Exit codes by how the episode ended (docs/commands.md): 0 only when it reached.
EXIT_REACHED, EXIT_FAILED, EXIT_NOT_REACHED, EXIT_PREEMPTED = 0, 1, 3, 4
#: What to try when an episode did not reach, by its outcome.
HINTS = {
    "timeout": "the episode ran to its time limit without reaching the target: the policy does not "
               "cover it well yet. `--controller nops` has the planner drive; with the tuner running "
               "(bringup's default), `--topic` queues the target for adaptation",
    "preempted": "another goal or a reset ended the episode first (is another client sending goals?)",
    "cancelled": "the episode was cancelled before it ended (a reset, or another client)",
}


def exit_code(outcome: str) -> int:
    """0 reached; 3 ended without reaching (the time limit); 4 pre-empted or cancelled; 1 otherwise
    (aborted: the simulator was lost)."""
    if outcome == "reached":
        return EXIT_REACHED
    if outcome in ("timeout", "time_limit"):
        return EXIT_NOT_REACHED
    if outcome in ("preempted", "cancelled"):
        return EXIT_PREEMPTED
    return EXIT_FAILED


def _finish(r) -> int:
    """Print the episode (and, unless it reached, why and what to try); its exit code."""
    print(describe(r))
    code = exit_code(r.outcome)
    if code != EXIT_REACHED:
        hint = HINTS.get("timeout" if r.outcome == "time_limit" else r.outcome,
                         "the episode did not end normally (see the simulator's log)")
        if r.episode_id == 0:      # the goal's episode never started (arm_sim.reach_server)
            hint = ("the episode never started: the controller's log (e.g. bags/live/logs) says why, "
                    "for instance no reply from the simulator to /arm/reset")
        print(f"goal: not reached ({r.outcome}): {hint}", file=sys.stderr)
    return code


def add_arguments(p) -> None:
    p.add_argument("x", type=float, help="target x in m (shoulder at the origin; the arm starts at 0.30)")
    p.add_argument("y", type=float, help="target y in m (the arm starts at 0.50)")
    p.add_argument("--controller", default="policy", choices=["policy", "nops"],
                   help="the node that drives the episode (default: policy)")
    p.add_argument("--topic", action="store_true", help="publish on /goal instead of a Reach goal")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="seconds to wait for the episode's result (default: 120); the Reach goal is "
                        "cancelled when it runs out, as on Ctrl-C")


def describe(r) -> str:
    return (f"episode {r.episode_id} ({r.controller} v{r.policy_version}) to ({r.target.x:.3f}, {r.target.y:.3f}): "
            f"{r.outcome}, J={r.cost:+.5f}, duration {r.duration:.2f} s, effort {r.effort:.3g}, "
            f"final distance {100 * r.final_distance:.1f} cm, missed deadlines {r.missed_deadlines}\n"
            f"  bag: {r.bag_path}")


def run(args) -> int:
    """The goal, with every way it can end as a line and an exit code, no traceback: 0 the episode
    reached, 3 it ended at its time limit without reaching, 4 pre-empted or cancelled (each with a
    hint on stderr), 1 refused or failed, 124 no result in --timeout (the goal cancelled), 130
    Ctrl-C or SIGTERM (the goal cancelled)."""
    import rclpy

    from arm_sim import ArmParams
    from arm_sim.simulator import validate_target
    from reach_ros.ros_client import RosClient, init_for_command

    target, reason = validate_target(ArmParams(), (args.x, args.y))
    if target is None:
        raise ValueError(reason)
    from reach_cli.checks import number
    number("--timeout", args.timeout, 0, low_open=True, meaning="seconds")
    init_for_command()
    client = RosClient("adaptive_reach_goal")
    try:
        return _run(args, client, target)
    except KeyboardInterrupt:
        print(f"goal: interrupted{'; the goal was cancelled' if client.cancelled_goal else ''}",
              file=sys.stderr)
        return 130
    except TimeoutError as exc:
        print(f"goal: {exc}{'; the goal was cancelled' if client.cancelled_goal else ''}", file=sys.stderr)
        return 124
    except RuntimeError as exc:
        print(f"goal: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()
        rclpy.try_shutdown()


def _run(args, client, target) -> int:
    if args.topic:
        # The policy node drives /goal (others, e.g. the tuner, listen too): wait until it is up,
        # every /goal subscriber has matched and the simulator's results reach this node.
        if not client.wait(lambda: client._call(client.reach_policy.server_is_ready), 20.0):
            raise RuntimeError("the policy node is not up (is bringup running?)")
        client.wait(lambda: client._call(client.node.count_publishers, "/arm/episode_result") > 0, 10.0)
        n = len(client.results)
        matched, known, acked = client.publish_goal_to_all(target)
        print(f"/goal published to {matched} subscriber(s) of {known} known"
              f"{', all acknowledged' if acked else ''}", flush=True)
        if matched < known or not acked:
            print(f"warning: /goal matched {matched} of {known} subscribers"
                  f"{'' if acked else ', not all acknowledged'}", file=sys.stderr)
        if not client.wait(lambda: any(r.controller == "policy" and
                                       math.isclose(r.target.x, target[0], abs_tol=1e-9)
                                       for r in client.results[n:]), args.timeout):
            raise TimeoutError("no episode result for the goal")
        r = [r for r in client.results[n:] if r.controller == "policy"][-1]
        return _finish(r)
    if not client.wait_for_simulator(10.0):
        raise RuntimeError("the arm_sim node is not running (is bringup running?)")
    ok, res = client.reach(target, controller=args.controller, timeout=args.timeout)
    if not ok:
        raise ValueError(f"the {args.controller} node refused the goal ({res})")
    return _finish(res.result)
