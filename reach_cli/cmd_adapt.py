"""adaptive-reach adapt --change SPEC [--policy FILE] [--iterations K] [--json FILE] [--plot FILE]
[--out FILE]: the policy adapted to a changed arm, model-based (identify from real episodes, search on
the identified model, confirm on real episodes) against the model-free baseline (the same search on
real episodes only), with L's success and J before the change, after it and after adaptation, and NOPS
on the changed arm planned with its true parameters (reach_cli.adaptation, docs/adaptation.md).

Offline, the "real" arm is the plant with the change's true parameters; only its episodes are counted
as real, and the identified model never sees those parameters."""

from __future__ import annotations

import time

import numpy as np


def add_arguments(p) -> None:
    from xcsf_policy import DEFAULT_POLICY
    p.add_argument("--change", required=True,
                   help="the arm's change: payload=KG, damping=X, force=X, <muscle>=X (comma-separated) or "
                        "a PlantChange JSON object, e.g. payload=1 or shoulder_flexor=0.5")
    p.add_argument("--policy", default=DEFAULT_POLICY, help=f"policy to adapt (default: {DEFAULT_POLICY})")
    p.add_argument("--iterations", type=int, default=15, help="search iterations on the identified model")
    p.add_argument("--model-free-iterations", type=int, default=15,
                   help="iterations of the model-free baseline at most (0: skip it); it stops once it "
                        "matches the model-based result")
    p.add_argument("--identify-episodes", type=int, default=10, help="real episodes to identify the arm from")
    p.add_argument("--budget", type=int, default=50, help="real episodes the model-based adaptation may use")
    p.add_argument("--no-nops", action="store_true", help="skip NOPS on the changed arm")
    p.add_argument("--samples", type=int, default=50, help="candidates per search iteration")
    p.add_argument("--seed", type=int, default=0, help="seed of the model-based and the model-free adaptation")
    p.add_argument("--out", help="write the adapted policy here (version + 1)")
    p.add_argument("--json", help="write every figure here")
    p.add_argument("--plot", help="write a before/after plot here (PNG)")


def run(args) -> int:
    from arm_sim import make_target_sets
    from arm_sim.perturbation import parse_change
    from reach_cli import adaptation as ad
    from reach_cli.checks import number
    from reach_cli.common import write_json
    from xcsf_policy.policy import XCSFPolicy

    for option, value in (("--iterations", args.iterations), ("--identify-episodes", args.identify_episodes),
                          ("--budget", args.budget)):
        number(option, value, 1, integer=True)
    number("--model-free-iterations", args.model_free_iterations, 0, integer=True)
    number("--samples", args.samples, 2, integer=True)
    import dataclasses
    cem = dataclasses.replace(ad.ADAPT_CEM, n_samples=args.samples)
    change = parse_change(args.change)
    policy = XCSFPolicy.load(args.policy)
    base = policy.params
    true = change.apply(base)
    L = make_target_sets(base)["L"]
    theta0 = policy.get_param_vector().copy()
    t_start = time.perf_counter()
    out = {"change": change.to_dict(), "change_text": change.describe(), "policy": str(args.policy),
           "targets": "L", "seed": args.seed}
    out["before"] = ad.evaluate_theta_on(policy, base, theta0, L)
    out["after_change"] = ad.evaluate_theta_on(policy, true, theta0, L)
    print(f"{change.describe()}: L before {_fmt(out['before'])}; after the change {_fmt(out['after_change'])}")

    def show(tag):
        return lambda r: print(f"  {tag} iteration {r.iteration + 1}: best {r.best_cost:+.5f}, mean "
                               f"{r.mean_cost:+.5f}, {r.episodes} episodes, {r.elapsed:.0f} s", flush=True)

    real = ad.RealArm(policy, true)
    mb = ad.adapt_model_based(policy, real, L, np.random.default_rng(args.seed), iterations=args.iterations,
                              identify_episodes=args.identify_episodes, budget=args.budget,
                              progress=show("model-based (virtual)"), cem=cem)
    out["model_based"] = _result_dict(mb)
    out["after_adaptation"] = ad.evaluate_theta_on(policy, true, mb.theta, L)
    ident = mb.identification
    if ident is not None:
        print(f"identified: {ident.change.describe()} (true: {change.describe()}); "
              f"max error {np.abs(ident.theta - change.vector()).max():.2e}")
    print(f"model-based: {'accepted' if mb.accepted else 'nothing accepted: ' + mb.reason}; {mb.real_episodes} real, "
          f"{mb.virtual_episodes} virtual episodes, {mb.wall_s:.0f} s; L {_fmt(out['after_adaptation'])}")
    if args.model_free_iterations:
        best_mb = min([r.mean_cost for r in mb.search] + [r.best_cost for r in mb.search] or [np.inf])
        target = min(best_mb, min((c["model_cost"] for c in mb.confirmations), default=np.inf))
        mf = ad.adapt_model_free(policy, ad.RealArm(policy, true), L, np.random.default_rng(args.seed),
                                 iterations=args.model_free_iterations, stop_cost=target,
                                 progress=show("model-free (real)"), cem=cem)
        out["model_free"] = _result_dict(mf)
        out["model_free"]["stop_cost"] = float(target)
        out["model_free"]["matched_model_based"] = not mf.reason
        out["after_model_free"] = ad.evaluate_theta_on(policy, true, mf.theta, L)
        print(f"model-free: {mf.real_episodes} real episodes, {mf.wall_s:.0f} s "
              f"({'matched the model-based cost' if not mf.reason else mf.reason}); L {_fmt(out['after_model_free'])}")
    if not args.no_nops:
        from reach_cli.evaluation import evaluate_nops
        nops = evaluate_nops(true, L, jobs=1, show=False)
        out["nops_changed"] = {k: nops[k] for k in ("success", "J_mean", "J_std", "duration_mean")}
        out["nops_changed"]["J"] = [e["J"] for e in nops["episodes"]]
        ratio = out["after_adaptation"]["J_mean"] / out["nops_changed"]["J_mean"]
        out["adapted_over_nops"] = ratio
        print(f"NOPS on the changed arm: {_fmt(out['nops_changed'])}; adapted policy's J = {ratio:.3f} of NOPS's")
    out["wall_s"] = time.perf_counter() - t_start
    if args.out and mb.accepted:
        tuned = policy.copy()
        tuned.set_param_vector(mb.theta)
        tuned.version = policy.version + 1
        tuned.provenance = {**policy.provenance, "adapted": {"change": change.to_dict(), "seed": args.seed,
                                                             "real_episodes": mb.real_episodes,
                                                             "from": str(args.policy)}}
        tuned.save(args.out)
        print(f"adapted policy -> {args.out}")
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    if args.plot:
        from reach_cli.adaptation import plot_adaptation
        plot_adaptation([out], args.plot)
        print(f"wrote {args.plot}")
    return 0


def _fmt(d: dict) -> str:
    return f"{100 * d['success']:.0f} % reached, J {d['J_mean']:+.5f}"


def _result_dict(r) -> dict:
    return {"accepted": r.accepted, "real_episodes": r.real_episodes, "virtual_episodes": r.virtual_episodes,
            "wall_s": r.wall_s, "reason": r.reason, "confirmations": r.confirmations,
            "phi": np.asarray(r.phi).tolist(),
            "identification": r.identification.to_dict() if r.identification is not None else None,
            "search": [{"iteration": s.iteration, "best_cost": s.best_cost, "mean_cost": s.mean_cost,
                        "episodes": s.episodes, "elapsed": s.elapsed} for s in r.search]}
