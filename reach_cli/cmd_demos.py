"""adaptive-reach demos --targets L --out bags/demos_L [--jobs N]: NOPS demonstrations as bags."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--targets", default="L", help="L, T, W, A, B or X,Y")
    p.add_argument("--out", default="bags/demos_L", help="output folder of episode bags")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler address (optional)")
    p.add_argument("--backend", choices=("compiled", "numpy"), default=None,
                   help="planner's inner solver: compiled (numba, the default) or numpy (the reference)")


def run(args) -> int:
    from arm_sim import ArmParams, parse_targets
    from arm_sim.parallel import default_jobs
    from nops_planner.demos import generate_demos
    from nops_planner.settings import NOPSSettings

    p = ArmParams()
    name, targets = parse_targets(p, args.targets)
    jobs = default_jobs() if args.jobs is None else args.jobs
    settings = NOPSSettings() if args.backend is None else NOPSSettings(backend=args.backend)
    summary = generate_demos(p, targets, args.out, jobs=jobs, scheduler=args.scheduler,
                             settings=settings)
    res = summary["results"]
    print(f"demos for {name}: {len(summary['planned'])} planned, {len(summary['skipped'])} already in "
          f"{summary['out']}")
    if res:
        import numpy as np
        J = np.array([r["J"] for r in res.values()])
        t = np.array([r["solve_time_s"] for r in res.values()])
        ok = sum(r["reached"] for r in res.values())
        print(f"  J mean {J.mean():+.5f} +- {J.std():.5f}, reached {ok}/{len(res)}, "
              f"planning time per trajectory median {np.median(t):.2f} s, max {t.max():.2f} s")
    return 0
