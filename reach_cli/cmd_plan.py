"""adaptive-reach plan X Y [--json FILE]: closed-loop NOPS to one target, in process (no ROS)."""

from __future__ import annotations

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("x", type=float, help="target x (m)")
    p.add_argument("y", type=float, help="target y (m)")
    p.add_argument("--json", help="write the episode (commands, hand path, parameters) here")
    # The planner's defaults are not imported here (nops_planner takes ~0.7 s to import, every
    # command would pay it); test/test_cli.py checks these texts against NOPSSettings.
    p.add_argument("--replan-every", type=int, default=None,
                   help="re-plan every N control steps, feedback on the plan in between (default: 1, "
                        "every step: NOPSSettings.replan_every)")
    p.add_argument("--backend", choices=("compiled", "numpy"), default=None,
                   help="inner solver: compiled (numba, the default) or numpy (the reference)")


def run(args) -> int:
    from arm_sim import ArmParams, check_targets
    from nops_planner.nops import NOPSPlanner
    from nops_planner.settings import NOPSSettings
    from reach_cli.common import write_json

    p = ArmParams()
    target = check_targets(p, np.array([args.x, args.y]))[0]
    overrides = {}
    if args.replan_every is not None:
        overrides["replan_every"] = args.replan_every
    if args.backend is not None:
        overrides["backend"] = args.backend
    settings = NOPSSettings(**overrides)
    res = NOPSPlanner(p, settings).run(target)
    print(f"NOPS to ({target[0]:.3f}, {target[1]:.3f}): J={res.J:+.6f}  reached={res.reached} "
          f"(step {res.reach_step})  duration={res.duration:.2f} s  effort={res.effort:.4g}  "
          f"solve time {res.solve_time_s:.2f} s")
    if args.json:
        write_json(args.json, {
            "target": target, "J": res.J, "reached": res.reached, "reach_step": res.reach_step,
            "duration": res.duration, "effort": res.effort, "solve_time_s": res.solve_time_s,
            "commands": res.commands, "hand": res.hand, "planned_durations": res.planned_durations,
            "params": p.to_dict(), "planner_settings": settings.to_dict()})
        print(f"wrote {args.json}")
    return 0
