"""adaptive-reach evaluate --controller policy:FILE|nops --targets L|T|A|B|X,Y [--json FILE]
[--map FILE.png] [--relative-to policy:FILE|nops]: episodes in process, summary, JSON, maps."""

from __future__ import annotations

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("--controller", required=True, help="policy:FILE or nops")
    p.add_argument("--targets", default="L", help="L, T, W, A, B or X,Y")
    p.add_argument("--json", help="per-target results (target, J, reached, duration, effort, commands)")
    p.add_argument("--map", help="performance map PNG over the workspace (dense target grid)")
    p.add_argument("--relative-to", help="with --map: draw controller minus this reference (policy:FILE|nops)")
    p.add_argument("--grid", type=int, default=25, help="map grid size (policy maps)")
    p.add_argument("--jobs", type=int, default=None, help="NOPS worker processes")
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler address (optional)")


def evaluate_spec(spec: str, p, targets, jobs, scheduler=None, record=True):
    from reach_cli.evaluation import evaluate_nops, evaluate_policy
    if spec == "nops":
        return evaluate_nops(p, targets, jobs=jobs, scheduler=scheduler)
    if spec.startswith("policy:"):
        from xcsf_policy.policy import XCSFPolicy
        return evaluate_policy(XCSFPolicy.load(spec[len("policy:"):]), targets, record=record)
    raise ValueError(f"--controller must be policy:FILE or nops, got {spec!r}")


def run(args) -> int:
    from arm_sim import ArmParams, make_target_sets, parse_targets
    from arm_sim.parallel import default_jobs
    from reach_cli.common import write_json
    from reach_cli.evaluation import workspace_grid
    from reach_cli.plots import performance_map

    p = ArmParams()
    name, targets = parse_targets(p, args.targets)
    jobs = default_jobs() if args.jobs is None else args.jobs
    out = evaluate_spec(args.controller, p, targets, jobs, args.scheduler)
    print(f"{args.controller} on {name} ({out['n']} targets): J = {out['J_mean']:+.5f} +- {out['J_std']:.5f}, "
          f"success {100 * out['success']:.1f} %, mean duration {out['duration_mean']:.3f} s, "
          f"{1e3 * out['time_per_trajectory_s']:.3g} ms per trajectory")
    if args.json:
        write_json(args.json, {"controller": args.controller, "targets": name, **out})
        print(f"wrote {args.json}")
    if args.map:
        grid = workspace_grid(p, args.grid) if args.controller != "nops" else np.array(targets)
        m = evaluate_spec(args.controller, p, grid, jobs, args.scheduler, record=False)
        values = np.array([e["J"] for e in m["episodes"]])
        title = f"{args.controller}: J over the workspace"
        relative = False
        if args.relative_to:
            ref = evaluate_spec(args.relative_to, p, grid, jobs, args.scheduler, record=False)
            values = values - np.array([e["J"] for e in ref["episodes"]])
            title = f"{args.controller} minus {args.relative_to}"
            relative = True
        performance_map(p, grid, values, args.map, title, learning=make_target_sets(p)["L"], relative=relative,
                        label="J difference" if relative else "J (lower is better)")
        print(f"wrote {args.map}")
    return 0
