"""adaptive-reach tune --method lceps|gceps|lceps-active --policy FILE --targets A|B|L|T|X,Y
[--iterations K | --time-limit S] --out FILE [--json FILE]: cross-entropy policy search."""

from __future__ import annotations

import time

import numpy as np


def add_arguments(p) -> None:
    from ceps_tuner.protected import PROTECTED_RATIO
    p.add_argument("--method", default="lceps", choices=["lceps", "gceps", "lceps-active"])
    p.add_argument("--policy", default="policies/pi0.npz", help="policy file to start from")
    p.add_argument("--targets", default="B", help="A, B, L, T, W or X,Y")
    p.add_argument("--iterations", type=int, default=0, help="CEPS iterations (0: use --time-limit; both 0: 20)")
    p.add_argument("--time-limit", type=float, default=0.0, help="tuning wall time in seconds (default: 0, none)")
    p.add_argument("--out", required=True, help="tuned policy file")
    p.add_argument("--json", help="cost per iteration with elapsed time, before/after evaluations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=None, help="samples per iteration (paper: 100)")
    p.add_argument("--sigma2-init", type=float, default=None, help="initial variance (paper: 0.1)")
    p.add_argument("--elite-fraction", type=float, default=None, help="CEM elite fraction rho (paper: 0.8)")
    p.add_argument("--weighting", default="binary", choices=["binary", "share", "exclusive", "protected"],
                   help="LCEPS classifier weights: binary (the paper), share or exclusive (ours: classifiers the L "
                        "movements use move less, or not at all), protected (ours: every matched classifier, "
                        "perturbed only in the directions the L movements do not see)")
    p.add_argument("--protected-ratio", type=float, default=PROTECTED_RATIO,
                   help="protected: a kept direction changes the target's commands this many times more "
                        "than an average L episode's")
    p.add_argument("--goal-weight", type=float, default=0.0,
                   help="search cost J + this x closest approach to the goal set (m); 0 = the paper's J")
    p.add_argument("--threads", type=int, default=None,
                   help="threads for the batched rollouts (default: ADAPTIVE_REACH_THREADS or the CPUs "
                        "this process may use); the result does not depend on it")


def result_threads(threads) -> int:
    """The rollout threads a run used (--threads or the default)."""
    from ceps_tuner.tuning import default_threads
    return default_threads() if threads is None else int(threads)


def run(args) -> int:
    from arm_sim import make_target_sets, parse_targets
    from ceps_tuner.cem import CEMSettings
    from ceps_tuner.tuning import evaluate_theta, tune
    from reach_cli.cmd_reproduce import cost_text
    from reach_cli.common import write_json
    from xcsf_policy.policy import XCSFPolicy

    from reach_cli.checks import number
    number("--iterations", args.iterations, 0, integer=True, meaning="0: use --time-limit")
    number("--time-limit", args.time_limit, 0, meaning="seconds, 0: none")
    number("--samples", args.samples, 2, integer=True)
    number("--sigma2-init", args.sigma2_init, 0, low_open=True)
    number("--elite-fraction", args.elite_fraction, 0, 1, low_open=True)
    number("--goal-weight", args.goal_weight, 0)
    number("--protected-ratio", args.protected_ratio, 0, low_open=True)
    number("--threads", args.threads, 1, integer=True)
    if args.iterations == 0 and args.time_limit == 0:
        args.iterations = 20
    policy = XCSFPolicy.load(args.policy)
    p = policy.params
    name, targets = parse_targets(p, args.targets)
    L = make_target_sets(p)["L"]
    changes = {}
    if args.samples is not None:
        changes["n_samples"] = args.samples
    if args.sigma2_init is not None:
        changes["sigma2_init"] = args.sigma2_init
    if args.elite_fraction is not None:
        changes["elite_fraction"] = args.elite_fraction
    cem = CEMSettings(**changes)
    theta0 = policy.get_param_vector().copy()
    before = {"targets": evaluate_theta(policy, theta0, targets), "L": evaluate_theta(policy, theta0, L)}
    print(f"tune {args.method} on {name}: before J = {before['targets']['J_mean']:+.5f} on {name}, "
          f"{before['L']['J_mean']:+.5f} on L")

    def progress(it, best, mean, elapsed):
        print(f"  iteration {it + 1}: {cost_text(best, mean)}  ({elapsed:.1f} s)", flush=True)

    t0 = time.perf_counter()
    theta, result = tune(policy, args.method, targets, np.random.default_rng(args.seed),
                         iterations=args.iterations, time_limit=args.time_limit, cem=cem, progress=progress,
                         weighting=args.weighting, reference_targets=L, goal_weight=args.goal_weight,
                         protected_ratio=args.protected_ratio, threads=args.threads)
    elapsed = time.perf_counter() - t0
    after = {"targets": evaluate_theta(policy, theta, targets), "L": evaluate_theta(policy, theta, L)}
    tuned = policy.copy()
    tuned.set_param_vector(theta)
    tuned.version = policy.version + 1
    tuned.provenance = {**policy.provenance, "tuned": {"method": args.method, "targets": name,
                                                       "iterations": result.iterations, "seed": args.seed,
                                                       "elapsed_s": elapsed, "from": str(args.policy)}}
    tuned.save(args.out)
    print(f"after: J = {after['targets']['J_mean']:+.5f} on {name}, {after['L']['J_mean']:+.5f} on L; "
          f"{result.iterations} iterations, {result.total_episodes} episodes in {elapsed:.1f} s -> {args.out}")
    if args.json:
        write_json(args.json, {
            "method": args.method, "targets": name, "policy": args.policy, "out": args.out,
            "iterations": [{"iteration": r.iteration, "best_cost": r.best_cost, "mean_cost": r.mean_cost,
                            "mean_policy_cost": r.mean_policy_cost, "target": r.target, "elapsed": r.elapsed,
                            "episodes": r.total_episodes} for r in result.history],
            "before": before, "after": after, "elapsed_s": elapsed, "cem": cem.to_dict(),
            "weighting": args.weighting, "goal_weight": args.goal_weight,
            "protected_ratio": args.protected_ratio, "threads": result_threads(args.threads)})
        print(f"wrote {args.json}")
    return 0
