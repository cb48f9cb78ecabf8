"""adaptive-reach tune --method lceps|gceps|lceps-active --policy FILE --targets A|B|L|T|X,Y
[--profile default|paper] [--iterations K | --time-limit S] --out FILE [--json FILE]: cross-entropy
policy search.

--profile default is what measures best (ceps_tuner.tuning.TUNE_PROFILES, docs/tuning.md): protected
LCEPS, the goal-distance term in the search cost, elites 0.2, 50 iterations; --profile paper is Marin
& Sigaud's (binary mask, elites 0.8, J alone, 20 iterations).  Any option given explicitly overrides
the profile's value."""

from __future__ import annotations

import dataclasses
import time

import numpy as np


def add_arguments(p) -> None:
    from ceps_tuner.protected import PROTECTED_RATIO
    from xcsf_policy import DEFAULT_POLICY
    p.add_argument("--method", default="lceps", choices=["lceps", "gceps", "lceps-active"],
                   help="search: LCEPS sweeping the targets, GCEPS over all of them, or LCEPS choosing "
                        "its targets (default: lceps)")
    p.add_argument("--profile", default="default", choices=["default", "paper"],
                   help="settings: default (measured best) or paper (Marin & Sigaud's); default: default")
    p.add_argument("--policy", default=DEFAULT_POLICY,
                   help=f"policy file to start from (default: {DEFAULT_POLICY})")
    p.add_argument("--targets", default="B", help="A, B, L, T, W or X,Y (default: B)")
    p.add_argument("--iterations", type=int, default=None,
                   help="CEPS iterations (profile default: 50 / 20; 0: use --time-limit)")
    p.add_argument("--time-limit", type=float, default=0.0, help="tuning wall time in seconds (default: 0, none)")
    p.add_argument("--out", required=True, help="tuned policy file")
    p.add_argument("--json", help="cost per iteration with elapsed time, before/after evaluations")
    p.add_argument("--seed", type=int, default=0, help="seed of the search (default: 0)")
    p.add_argument("--samples", type=int, default=None, help="samples per iteration (profile default: 100)")
    p.add_argument("--sigma2-init", type=float, default=None, help="initial variance (profile default: 0.1)")
    p.add_argument("--sigma2-noise", type=float, default=None,
                   help="variance added to the elites' each iteration (profile default: 1e-4)")
    p.add_argument("--elite-fraction", type=float, default=None,
                   help="CEM elite fraction rho (profile default: 0.2 / 0.8)")
    p.add_argument("--weighting", default=None, choices=["binary", "share", "exclusive", "protected"],
                   help="LCEPS classifier weights: binary (the paper), share or exclusive (ours: classifiers the L "
                        "movements use move less, or not at all), protected (ours: every matched classifier, "
                        "perturbed only in the directions the L movements do not see); profile default: "
                        "protected / binary")
    p.add_argument("--protected-ratio", type=float, default=PROTECTED_RATIO,
                   help="protected: a kept direction changes the target's commands this many times more "
                        "than an average L episode's")
    p.add_argument("--goal-weight", type=float, default=None,
                   help="search cost J + this x closest approach to the goal set (m); 0 = the paper's J "
                        "(profile default: 0.2 / 0)")
    p.add_argument("--threads", type=int, default=None,
                   help="threads for the batched rollouts (default: ADAPTIVE_REACH_THREADS or the CPUs "
                        "this process may use); the result does not depend on it")


def result_threads(threads) -> int:
    """The rollout threads a run used (--threads or the default)."""
    from ceps_tuner.tuning import default_threads
    return default_threads() if threads is None else int(threads)


def run(args) -> int:
    from arm_sim import make_target_sets, parse_targets
    from ceps_tuner.tuning import evaluate_theta, tune
    from reach_cli.cmd_reproduce import cost_text
    from reach_cli.common import write_json
    from xcsf_policy.policy import XCSFPolicy

    from ceps_tuner.tuning import TUNE_PROFILES
    prof = TUNE_PROFILES[args.profile]
    if args.iterations is None and args.time_limit:
        args.iterations = 0            # a time budget alone: tune until it is spent
    for name, value in (("iterations", prof.iterations), ("weighting", prof.weighting),
                        ("goal_weight", prof.goal_weight)):
        if getattr(args, name) is None:
            setattr(args, name, value)
    from reach_cli.checks import number
    number("--iterations", args.iterations, 0, integer=True, meaning="0: use --time-limit")
    number("--sigma2-noise", args.sigma2_noise, 0)
    number("--time-limit", args.time_limit, 0, meaning="seconds, 0: none")
    number("--samples", args.samples, 2, integer=True)
    number("--sigma2-init", args.sigma2_init, 0, low_open=True)
    number("--elite-fraction", args.elite_fraction, 0, 1, low_open=True)
    number("--goal-weight", args.goal_weight, 0)
    number("--protected-ratio", args.protected_ratio, 0, low_open=True)
    number("--threads", args.threads, 1, integer=True)
    if args.iterations == 0 and args.time_limit == 0:
        args.iterations = prof.iterations
    policy = XCSFPolicy.load(args.policy)
    p = policy.params
    name, targets = parse_targets(p, args.targets)
    L = make_target_sets(p)["L"]
    changes = {}
    for option, field in (("samples", "n_samples"), ("sigma2_init", "sigma2_init"),
                          ("sigma2_noise", "sigma2_noise"), ("elite_fraction", "elite_fraction")):
        if getattr(args, option) is not None:
            changes[field] = getattr(args, option)
    cem = dataclasses.replace(prof.cem, **changes)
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
            "profile": args.profile, "weighting": args.weighting, "goal_weight": args.goal_weight,
            "protected_ratio": args.protected_ratio, "threads": result_threads(args.threads)})
        print(f"wrote {args.json}")
    return 0
