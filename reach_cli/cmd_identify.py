"""adaptive-reach identify BAGS... [--json FILE] [--fit NAMES] [--base FILE]: the changed arm's
payload, damping scale and muscle force scales from recorded episodes (arm_sim.identify).

Least squares on the structured model (the dynamics are linear in the payload's inertia terms, the
damping scale and the force scales), with standard errors; refused, with the reason, when the
episodes do not determine the parameters.  The nominal arm is the bags' plant_base (or --base); where
the bags also record the change the simulator applied, the estimate is compared with it."""

from __future__ import annotations

import json


def add_arguments(p) -> None:
    p.add_argument("bags", nargs="+", help="bag folders, .mcap files or folders of bags")
    p.add_argument("--json", help="write the estimate, its standard errors and covariance here")
    p.add_argument("--fit", default="",
                   help="comma-separated parameters to estimate (payload, damping, forces, a muscle's name); "
                        "the rest are held nominal (default: all eight)")
    p.add_argument("--base", help="the nominal arm: an ArmParams JSON file (default: from the bags)")
    p.add_argument("--max-episodes", type=int, default=0,
                   help="use at most this many episodes, the first ones (default: 0, all)")


def run(args) -> int:
    from arm_sim import ArmParams, bags
    from arm_sim.identify import PARAMETER_NAMES, base_params_of, identify, recorded_change
    from reach_cli.checks import number
    from reach_cli.common import write_json

    number("--max-episodes", args.max_episodes, 0, integer=True, meaning="0: all")
    episodes = []
    for path in args.bags:
        episodes.extend(bags.read_episodes(path, allow_damaged=False))
    if args.max_episodes:
        episodes = episodes[:args.max_episodes]
    if not episodes:
        raise ValueError(f"no episodes in {', '.join(args.bags)}")
    if args.base:
        with open(args.base) as fh:
            base = ArmParams.from_dict(json.load(fh))
    else:
        base = base_params_of(episodes)
    fit = [s.strip() for s in args.fit.split(",") if s.strip()] or None
    result = identify(base, episodes, fit=fit)
    truth = recorded_change(episodes)
    print(f"identified from {result.episodes} episodes ({result.samples} steps, {result.dropped_at_stops} at a "
          f"joint stop left out); condition {result.condition:.3g}, one-step rms {result.rms_residual:.2e} rad/s")
    true_v = truth.vector() if truth is not None else None
    print(f"  {'parameter':34s} {'estimate':>12s} {'std error':>10s}" + ("   recorded    error" if truth else ""))
    for i, name in enumerate(PARAMETER_NAMES):
        line = f"  {name:34s} {result.theta[i]:12.5f} {result.std_error[i]:10.2e}"
        if name not in result.fitted:
            line += "  (held)"
        elif truth is not None:
            ref = true_v[i]
            err = result.theta[i] - ref
            line += f" {ref:10.5f} {err:+9.2e}" + (f" ({100 * err / ref:+.2f} %)" if ref else "")
        print(line)
    print(f"  the arm: {result.change.describe()}")
    for note in result.notes:
        print(f"  note: {note}")
    if args.json:
        out = {**result.to_dict(), "bags": list(args.bags), "base": base.to_dict(),
               "params": result.params(base).to_dict(),
               "recorded_change": truth.to_dict() if truth is not None else None}
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0
