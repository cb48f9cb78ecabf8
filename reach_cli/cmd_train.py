"""adaptive-reach train --bags bags/demos_L [MORE ...] [--out FILE] [--force] [--profile paper]
[--iterations N] [--population N] [--inputs absolute|relative] [--seed S] [--dagger ROUNDS]: an XCSF
policy from demonstration bags (optionally DAgger rounds on the demonstrations' targets).

The policy goes to --out (default policies/pi_trained.npz); an existing file is never replaced
without --force, so the shipped policies (policies/pi0.npz, ...) stay as they are.  Damaged episodes
(a chunk of their bag failed its checksum) are refused: the command names them and writes nothing."""

from __future__ import annotations

import time


DEFAULT_OUT = "policies/pi_trained.npz"


def add_arguments(p) -> None:
    p.add_argument("--bags", nargs="+", default=["bags/demos_L"],
                   help="one or more folders of episode bags: demonstrations and relabelled states "
                        "(default: bags/demos_L)")
    p.add_argument("--out", default=DEFAULT_OUT,
                   help=f"policy file to write (default: {DEFAULT_OUT}); an existing file is refused "
                        f"unless --force")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--profile", default="default", choices=["default", "paper"],
                   help="XCSF settings: default (what measures best) or paper (Marin & Sigaud's); "
                        "default: default")
    p.add_argument("--iterations", type=int, default=None, help="learning iterations (profile default)")
    p.add_argument("--population", type=int, default=None,
                   help="XCSF's largest population (profile default: 500 / the paper's)")
    p.add_argument("--inputs", choices=["absolute", "relative"], default="absolute",
                   help="the policy's first two inputs: the target (the paper's) or the hand-to-target error "
                        "(default: absolute)")
    p.add_argument("--error-gain", type=float, default=None, help="gain on the error (--inputs relative)")
    p.add_argument("--seed", type=int, default=0, help="seed of the learner (default: 0)")
    p.add_argument("--dagger", type=int, default=0, metavar="ROUNDS",
                   help="DAgger rounds: the planner relabels the states the policy visits (default: 0)")
    p.add_argument("--jobs", type=int, default=None, help="relabelling worker processes")
    p.add_argument("--relabel-out", default=None, help="where relabelled episode bags go")
    p.add_argument("--max-states", type=int, default=400, help="DAgger: states relabelled per round at most (default: 400)")


def run(args) -> int:
    import numpy as np

    from arm_sim import ArmParams, bags
    from arm_sim.progress import Progress
    from xcsf_policy.policy import PolicySettings, train_policy, xcsf_params_for

    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists already; give another --out or --force to replace it")
    if out.suffix != ".npz":
        raise ValueError(f"--out {out}: a policy file ends in .npz")
    from reach_cli.checks import number
    for name in ("iterations", "population", "jobs", "max_states"):
        number(f"--{name.replace('_', '-')}", getattr(args, name), 1, integer=True)
    number("--dagger", args.dagger, 0, integer=True)
    number("--seed", args.seed, 0, integer=True)
    number("--error-gain", args.error_gain, 0, low_open=True)
    episodes = []
    for folder in args.bags:   # finished demonstrations and relabelled states (DAgger's bags)
        # a damaged episode (a chunk failed its CRC, states missing) is refused, never learnt from
        found = [e for e in bags.read_episodes(folder, allow_damaged=False)
                 if e.complete or e.labels is not None]
        if not found:
            raise ValueError(f"no complete or relabelled episodes in {folder}")
        episodes += found
    p = episodes[0].params() or ArmParams()
    settings = PolicySettings(inputs=args.inputs, **({} if args.error_gain is None
                                                      else {"error_gain": args.error_gain}))
    xp = xcsf_params_for(args.profile, max_population=args.population)
    rng = np.random.default_rng(args.seed)
    if args.dagger > 0:
        from arm_sim.parallel import default_jobs
        from xcsf_policy.dagger import run_dagger
        def report(r, policy):
            print(f"  round {r['round']}: success on L {100 * r['success_L']:.0f} %, mean J {r['J_mean_L']:+.5f}, "
                  f"{r['samples']} samples, {r['planner_calls']} planner calls in {r['relabel_time_s']:.1f} s",
                  flush=True)
            policy.save(f"{args.out}.round{r['round']}.npz")

        out = run_dagger(p, episodes, rounds=args.dagger, profile=args.profile, iterations=args.iterations,
                         seed=args.seed, jobs=default_jobs() if args.jobs is None else args.jobs,
                         relabel_out=args.relabel_out or str(args.out) + ".relabelled",
                         max_states=args.max_states, on_round=report, settings=settings,
                         xcsf_params=xp)
        policy = out.policy
        print(f"  kept round {policy.provenance['dagger_best_round']} (best success on L, then mean J)")
    else:
        label = f"XCSF training ({args.profile})"
        bar = {}

        def progress(i, total):
            if "bar" not in bar:
                bar["bar"] = Progress(total, label)
            bar["bar"].update(i)

        t0 = time.perf_counter()
        policy = train_policy(p, episodes, profile=args.profile, iterations=args.iterations, rng=rng,
                              progress=progress, settings=settings, xcsf_params=xp,
                              provenance={"bags": [str(b) for b in args.bags], "seed": args.seed})
        if "bar" in bar:
            bar["bar"].close()
        policy.provenance["train_time_s"] = time.perf_counter() - t0
    path = policy.save(args.out)
    print(f"wrote {path}: {policy.n_classifiers} classifiers, {policy.n_params} parameters, "
          f"{policy.provenance.get('samples', '?')} samples from {len(episodes)} episodes, "
          f"trained in {policy.provenance.get('train_time_s', float('nan')):.1f} s")
    return 0
