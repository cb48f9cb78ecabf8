"""adaptive-reach adapt --change SPEC [--policy FILE] [--iterations K] [--json FILE] [--plot FILE]
[--out FILE]: the policy adapted to a changed arm, model-based (identify from real episodes, search on
the identified model, confirm on real episodes) against the model-free baseline (the same search on
real episodes only), with L's success and J before the change, after it and after adaptation, and NOPS
on the changed arm planned with its true parameters (reach_cli.adaptation, docs/adaptation.md).

Offline, the "real" arm is the plant with the change's true parameters; only its episodes are counted
as real, and the identified model never sees those parameters."""

from __future__ import annotations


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
    p.add_argument("--search-targets", type=int, default=0,
                   help="L targets (spread over L) the searches score candidates on (default: 0, all 50; "
                        "10 costs a fifth of the virtual episodes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the model-based and the model-free adaptation")
    p.add_argument("--out", help="write the adapted policy here (version + 1)")
    p.add_argument("--json", help="write every figure here")
    p.add_argument("--plot", help="write a before/after plot here (PNG)")


def run(args) -> int:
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
    number("--search-targets", args.search_targets, 0, integer=True, meaning="0: all of L")
    change = parse_change(args.change)
    policy = XCSFPolicy.load(args.policy)
    out, mb = ad.adapt_to_change(policy, change, seed=args.seed, iterations=args.iterations,
                                 model_free_iterations=args.model_free_iterations,
                                 identify_episodes=args.identify_episodes, budget=args.budget,
                                 samples=args.samples, search_targets=args.search_targets,
                                 nops=not args.no_nops, log=lambda text: print(text, flush=True))
    out = {"change": out["change"], "change_text": out["change_text"], "policy": str(args.policy), **out}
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
        ad.plot_adaptation([out], args.plot)
        print(f"wrote {args.plot}")
    return 0
