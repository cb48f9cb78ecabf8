"""adaptive-reach train --bags bags/demos_L [MORE ...] [--out FILE] [--force]
[--profile default|paper|workspace] [--iterations N] [--condense N] [--members N] [--population N]
[--inputs absolute|relative] [--velocity-bound V] [--seed S] [--dagger ROUNDS | --workspace-dagger
ROUNDS]: an XCSF policy from demonstration bags (optionally DAgger rounds on the demonstrations'
targets, or over the whole workspace with retraining).

The workspace profile is the recipe of the shipped default policy (docs/workspace_policy.md):
relative inputs, velocities normalised by 2 rad/s, 8 learners from independent seeds, each
condensed, joined into one population.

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
    p.add_argument("--profile", default="default", choices=["default", "paper", "workspace"],
                   help="training recipe: default (XCSF settings that measure best, one learner), paper "
                        "(Marin & Sigaud's) or workspace (the shipped default policy's: relative inputs, "
                        "velocities by 2 rad/s, population 2,000, 8 condensed learners in one "
                        "population); default: default")
    p.add_argument("--iterations", type=int, default=None,
                   help="learning iterations of each learner (profile default: 200,000 / 1,000,000 / "
                        "400,000)")
    p.add_argument("--condense", type=int, default=None,
                   help="condensation iterations after learning (GA without mutation or crossover; "
                        "profile default: 0 / 0 / 200,000)")
    p.add_argument("--members", type=int, default=None,
                   help="learners from independent seeds joined into one population (profile default: "
                        "1 / 1 / 8)")
    p.add_argument("--population", type=int, default=None,
                   help="XCSF's largest population per learner (profile default: 500 / 500 / 2,000)")
    p.add_argument("--inputs", choices=["absolute", "relative"], default=None,
                   help="the policy's first two inputs: the target (the paper's) or the hand-to-target error "
                        "(profile default: absolute / absolute / relative)")
    p.add_argument("--error-gain", type=float, default=None,
                   help="gain on the error (--inputs relative; default 6)")
    p.add_argument("--velocity-bound", type=float, default=None,
                   help="joint-velocity normalisation, rad/s (profile default: 100 (the paper's) / 100 / 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the learner (default: 0)")
    p.add_argument("--dagger", type=int, default=0, metavar="ROUNDS",
                   help="DAgger rounds: the planner relabels the states the policy visits (default: 0)")
    p.add_argument("--workspace-dagger", type=int, default=0, metavar="ROUNDS",
                   help="DAgger over the whole workspace: each round labels the states the policy visits on "
                        "fresh uniform targets and retrains the profile's recipe from scratch on everything; "
                        "the round best on the validation set V is kept (default: 0)")
    p.add_argument("--initial", default=None, metavar="POLICY",
                   help="--workspace-dagger: round 0's policy, already trained by this recipe on these bags "
                        "(continues a DAgger run: the rounds draw their targets from --seed)")
    p.add_argument("--targets-per-round", type=int, default=300,
                   help="--workspace-dagger: fresh targets per round (default: 300)")
    p.add_argument("--jobs", type=int, default=None, help="relabelling worker processes")
    p.add_argument("--relabel-out", default=None, help="where relabelled episode bags go")
    p.add_argument("--max-states", type=int, default=400, help="DAgger: states relabelled per round at most (default: 400)")


def run(args) -> int:
    import numpy as np

    from arm_sim import ArmParams, bags
    from arm_sim.progress import Progress
    import dataclasses

    from xcsf_policy.policy import XCSFPolicy, profile_settings, train_policy, xcsf_params_for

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
    number("--workspace-dagger", args.workspace_dagger, 0, integer=True)
    number("--targets-per-round", args.targets_per_round, 1, integer=True)
    if args.dagger and args.workspace_dagger:
        raise ValueError("--dagger and --workspace-dagger are two different loops: give one")
    if args.initial and not args.workspace_dagger:
        raise ValueError("--initial is round 0's policy of --workspace-dagger: give --workspace-dagger too")
    number("--seed", args.seed, 0, integer=True)
    number("--error-gain", args.error_gain, 0, low_open=True)
    number("--velocity-bound", args.velocity_bound, 0, low_open=True)
    number("--condense", args.condense, 0, integer=True)
    number("--members", args.members, 1, integer=True)
    episodes = []
    for folder in args.bags:   # finished demonstrations and relabelled states (DAgger's bags)
        # a damaged episode (a chunk failed its CRC, states missing) is refused, never learnt from
        found = [e for e in bags.read_episodes(folder, allow_damaged=False)
                 if e.complete or e.labels is not None]
        if not found:
            raise ValueError(f"no complete or relabelled episodes in {folder}")
        episodes += found
    p = episodes[0].params() or ArmParams()
    overrides = {k: v for k, v in (("inputs", args.inputs), ("error_gain", args.error_gain),
                                   ("velocity_bound", args.velocity_bound)) if v is not None}
    settings = dataclasses.replace(profile_settings(args.profile), **overrides)
    xp = xcsf_params_for(args.profile, max_population=args.population)
    rng = np.random.default_rng(args.seed)
    if args.workspace_dagger > 0:
        from arm_sim.parallel import default_jobs
        from reach_cli.dagger import run_workspace_dagger

        def report_ws(r, policy):
            print(f"  round {r['round']}: success on V {100 * r['success_V']:.0f} %, mean J {r['J_mean_V']:+.5f}, "
                  f"{r['samples']} samples, {r['planner_calls']} planner calls in {r['relabel_time_s']:.1f} s, "
                  f"trained in {r['train_time_s']:.0f} s", flush=True)
            policy.save(f"{args.out}.round{r['round']}.npz")

        policy = run_workspace_dagger(
            p, episodes, rounds=args.workspace_dagger, targets_per_round=args.targets_per_round,
            seed=args.seed, jobs=default_jobs() if args.jobs is None else args.jobs,
            relabel_out=args.relabel_out or str(args.out) + ".relabelled", max_states=args.max_states,
            profile=args.profile, on_round=report_ws, settings=settings, xcsf_params=xp,
            initial=XCSFPolicy.load(args.initial) if args.initial else None,
            iterations=args.iterations, condense=args.condense, members=args.members).policy
        print(f"  kept round {policy.provenance['workspace_dagger_best_round']} (best success on V, then mean J)")
    elif args.dagger > 0:
        from arm_sim.parallel import default_jobs
        from reach_cli.dagger import run_dagger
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
                              condense=args.condense, members=args.members,
                              provenance={"bags": [str(b) for b in args.bags], "seed": args.seed})
        if "bar" in bar:
            bar["bar"].close()
        policy.provenance["train_time_s"] = time.perf_counter() - t0
    path = policy.save(args.out)
    print(f"wrote {path}: {policy.n_classifiers} classifiers, {policy.n_params} parameters, "
          f"{policy.provenance.get('samples', '?')} samples from {len(episodes)} episodes, "
          f"trained in {policy.provenance.get('train_time_s', float('nan')):.1f} s")
    return 0
