"""adaptive-reach reproduce [--profile quick|paper] [--out results/RUN] [--seed S]: the paper's three
experiments end to end from the shipped data, written as results/<run>/report.md + results.json + PNGs.

Stages (each shows progress), re-planning nothing that is shipped:
 1. NOPS on L and on T, read from the shipped demonstration bags (bags/demos_L, bags/demos_T).
 2. XCSF plain cloning of the L demonstrations (pi_theta0, the paper's method).
 3. DAgger, round by round, from the shipped relabelled states (bags/dagger_L/round_NN): round r is a
    policy trained on the demonstrations plus rounds 1..r; the best round (success on L, then J) is
    "the DAgger policy" of the later stages.
 4. The workspace policy (ours, issue 7): relative inputs, a population of 2,000, the demonstrations of
    L and of W (targets between T's) and DAgger labels over L and W, round by round; T held out.
 5. Experiment 1: NOPS, pi_theta0, the DAgger policy and the workspace policy on L and T; maps; hand
    paths and speeds.
 6. Experiment 2: adaptation to A and to B: LCEPS (the paper's binary mask), LCEPS-share (ours) and
    GCEPS with that target alone; the target and L before/after; relative maps.
 7. Experiment 3: adaptation over the workspace: GCEPS over T vs LCEPS sweeping T vs active LCEPS, from
    the DAgger policy and from pi_theta0, at equal episode budgets; J over T and L against tuning time.
 8. Adaptation to a changed arm (issue 20): the shipped default policy on L before a change of the arm,
    after it and after model-based adaptation (identified from real episodes, searched on the identified
    model, confirmed by real episodes), against the model-free baseline and NOPS on the changed arm.
 9. The timing table and the report.

Every budget is counted in iterations (never wall time), so a rerun with the same seed gives the same
numbers; the wall times are measured and reported beside them.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

#: Sizes and budgets. iterations: XCSF training; exp2_iterations: CEPS iterations per (method, target);
#: exp3_gceps_iterations: GCEPS iterations over T (N x (M + 1) episodes each); the LCEPS runs of
#: experiment 3 get the same number of episodes; grid: the map's grid size; goal_weight: the shaping
#: of the search cost (see ceps_tuner.tuning); sigma2_init, elite_fraction: the CEM's;
#: protected_sigma2_init: LCEPS-PROTECTED's sigma2_0, the paper's 0.1 (its perturbations are confined to
#: directions the L movements do not see, so it can explore 100x wider than the paper's mask, which
#: breaks L at 0.01; a mean that raises L's J anyway is undone, see ceps_tuner.tuning.tune). Measured
#: over seeds 0-4 from the shipped and the retrained DAgger policy (issue 5), 0.1 closed 65-102 % of the
#: A and B gaps (0.01: 57-67 % on B from the retrained policy; 0.03: one run of six at 22-29 %).
#: workspace_*: the workspace policy's XCSF (population, iterations, error gain of its relative inputs;
#: workspace_rounds: how many shipped DAgger rounds it uses, all when absent; workspace_ceps_iterations:
#: experiment 2's protected LCEPS from it, none when 0 or absent).
PROFILES = {
    "quick": {"iterations": 200_000, "exp2_iterations": 50, "exp2_skip": ("lceps-share", "lceps-exclusive"),
              "exp3_gceps_iterations": 2, "samples": 100,
              "grid": 17, "goal_weight": 0.2, "sigma2_init": 0.001, "elite_fraction": 0.2, "sigma2_noise": 1e-6,
              "protected_sigma2_init": 0.1,
              "workspace_population": 2000, "workspace_iterations": 400_000, "workspace_error_gain": 6.0,
              "default_ceps_iterations": 20},
    # the test suite's: every stage and figure, small budgets (its numbers mean little)
    "smoke": {"iterations": 200_000, "exp2_iterations": 3, "exp3_gceps_iterations": 1, "samples": 20,
              "grid": 9, "goal_weight": 0.2, "sigma2_init": 0.001, "elite_fraction": 0.2, "sigma2_noise": 1e-6,
              "protected_sigma2_init": 0.1,
              "exp3_stride": 8,
              "workspace_population": 400, "workspace_iterations": 40_000, "workspace_error_gain": 6.0,
              "workspace_rounds": 1, "workspace_ceps_iterations": 2, "default_ceps_iterations": 2},
    "paper": {"iterations": 1_000_000, "exp2_iterations": 1000, "exp3_gceps_iterations": 100,
              "samples": 100, "grid": 31, "goal_weight": 0.2, "sigma2_init": 0.001, "elite_fraction": 0.2, "sigma2_noise": 1e-6,
              "protected_sigma2_init": 0.1,
              "workspace_population": 2000, "workspace_iterations": 1_000_000, "workspace_error_gain": 6.0,
              "workspace_ceps_iterations": 1000, "default_ceps_iterations": 1000},
}
#: Stage 8, adaptation to a changed arm (reach_cli.adaptation.adapt_to_change): the changes; model-based
#: CEM iterations and candidates, its search targets spread over L (0: all 50), the model-free
#: baseline's iterations at most, and whether NOPS plans on the changed arm.  quick: one change at the
#: live tuner's search (10 L targets: L's J within 6 % of NOPS's in about 15 s); paper: the four changes
#: of docs/adaptation.md at the adapt command's full budget.
CHANGED_ARM = {
    "quick": {"changes": ("payload=1",), "iterations": 15, "samples": 50, "search_targets": 10,
              "model_free_iterations": 5, "nops": True},
    "smoke": {"changes": ("payload=1",), "iterations": 1, "samples": 4, "search_targets": 3,
              "model_free_iterations": 1, "nops": False},
    "paper": {"changes": ("payload=0.5", "payload=1", "shoulder_flexor=0.5", "damping=2"),
              "iterations": 15, "samples": 50, "search_targets": 0, "model_free_iterations": 15,
              "nops": True},
}
#: experiment 2's searches: (label, method, LCEPS weighting)
EXP2_METHODS = (("lceps", "lceps", "binary"), ("lceps-protected", "lceps", "protected"),
                ("lceps-share", "lceps", "share"),
                ("lceps-exclusive", "lceps", "exclusive"), ("gceps", "gceps", "binary"))


def add_arguments(p) -> None:
    p.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    p.add_argument("--out", default=None, help="output folder (default results/<profile>_<time>)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sigma2-init", type=float, default=None,
                   help="CEPS initial variance (default: the profile's 0.001; the paper's 0.1 is too wide)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes for the XCSF trainings (default: the CPUs; 1: in this process). "
                        "The numbers do not depend on it")


def _stage(i, n, text):
    print(f"[reproduce {i}/{n}] {text}", flush=True)


def _strip(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "episodes"}


class _Trainer:
    """XCSF training with a progress bar; every call seeded the same way (reproducible)."""

    def __init__(self, p, iterations, seed, settings=None, population=None):
        self.p, self.iterations, self.seed = p, iterations, seed
        self.settings, self.population = settings, population

    def __call__(self, episodes, label, show: bool = True):
        from arm_sim.progress import Progress
        from xcsf_policy.policy import train_policy, xcsf_params_for
        bar = {}

        def progress(i, total):
            bar.setdefault("b", Progress(total, label)).update(i)

        t0 = time.perf_counter()
        xp = None if self.population is None else xcsf_params_for("default", self.population)
        pol = train_policy(self.p, episodes, iterations=self.iterations, settings=self.settings,
                           xcsf_params=xp, rng=np.random.default_rng(self.seed),
                           progress=progress if show else None)
        if "b" in bar:
            bar["b"].close()
        return pol, time.perf_counter() - t0


def _read_training_set(demo_dirs, relabel_dirs, cache: Optional[dict] = None) -> list:
    """The demonstrations (complete episodes) of demo_dirs, then the relabelled states of relabel_dirs,
    in that order (the order the samples are learned in). cache: folder reads kept for later calls."""
    from arm_sim import bags
    cache = {} if cache is None else cache
    episodes = []
    for dirs, complete in ((demo_dirs, True), (relabel_dirs, False)):
        for d in dirs:
            if (d, complete) not in cache:
                cache[d, complete] = bags.read_episodes(d, complete_only=complete)
            episodes += cache[d, complete]
    return episodes


def _train(job: dict, show: bool = True, cache: Optional[dict] = None):
    """(policy, training wall time) of one training job (_Trainings.submit's dict), as _Trainer trains."""
    from arm_sim import ArmParams
    from xcsf_policy.policy import PolicySettings
    settings = None if job["settings"] is None else PolicySettings(**job["settings"])
    train = _Trainer(ArmParams.from_dict(job["params"]), job["iterations"], job["seed"], settings=settings,
                     population=job["population"])
    return train(_read_training_set(job["demo_dirs"], job["relabel_dirs"], cache), job["key"], show=show)


def _train_job(job: dict) -> float:
    """A worker's training: the same policy as in-process (same seed), saved to job["out"] (the parent
    loads the file: no policy crosses the pipe); returns the training's wall time."""
    pol, wall = _train(job, show=False)
    pol.save(job["out"])
    return wall


class _Trainings:
    """The run's XCSF trainings (pi_theta0, the DAgger rounds, the workspace rounds), all independent:
    with jobs > 1 they are all submitted at once to a process pool and each stage takes its policies as
    they finish, so the later stages' trainings run while the earlier stages evaluate theirs. Each
    training is seeded on its own, so the policies are the ones in-process training gives (jobs = 1:
    trained in this process when asked for, with a progress bar, each bag folder read once)."""

    def __init__(self, p, jobs: int, folder: Path):
        from arm_sim.parallel import make_executor
        self.p, self.folder = p, folder
        self.executor = make_executor(jobs) if jobs > 1 else None
        self.pending: dict = {}
        self._episodes: dict = {}

    def submit(self, key: str, demo_dirs, relabel_dirs, iterations: int, seed: int, settings=None,
               population=None) -> None:
        from dataclasses import asdict
        job = {"key": key, "params": self.p.to_dict(), "demo_dirs": [str(d) for d in demo_dirs],
               "relabel_dirs": [str(d) for d in relabel_dirs], "iterations": int(iterations), "seed": int(seed),
               "settings": None if settings is None else asdict(settings), "population": population,
               "out": str(self.folder / f"{key.replace(' ', '_')}.npz")}
        self.pending[key] = (job, None if self.executor is None else self.executor.submit(_train_job, job))

    def get(self, key: str):
        """(policy, training wall time) of a submitted training, waiting for it if need be."""
        from xcsf_policy.policy import XCSFPolicy
        job, fut = self.pending.pop(key)
        if fut is None:
            return _train(job, cache=self._episodes)
        t0 = time.perf_counter()
        wall = fut.result()
        waited = time.perf_counter() - t0
        print(f"  trained {key} ({wall:.0f} s in a worker" + (f", waited {waited:.0f} s)" if waited >= 1 else ")"),
              flush=True)
        return XCSFPolicy.load(job["out"]), wall

    def close(self) -> None:
        if self.executor is not None:
            for _, fut in self.pending.values():
                fut.cancel()
            self.executor.shutdown(wait=True)


def run(args) -> int:
    from arm_sim import ArmParams, bags, make_target_sets
    from reach_cli.common import write_json
    from nops_planner.demos import planning_times
    from reach_cli.evaluation import nops_from_demos

    prof = dict(PROFILES[args.profile])
    if args.sigma2_init is not None:
        prof["sigma2_init"] = args.sigma2_init
    root = Path(__file__).resolve().parent.parent
    out = Path(args.out or f"results/{args.profile}_{time.strftime('%Y%m%d_%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    p = ArmParams()
    sets = make_target_sets(p)
    L, T = sets["L"], sets["T"]
    res: dict = {"profile": args.profile, "seed": args.seed, "params": p.to_dict(), "settings": prof,
                 "versions": _versions()}
    timing: dict = {}
    n = 9
    t_start = time.perf_counter()

    _stage(1, n, "NOPS on L and T from the shipped demonstrations (bags/demos_L, bags/demos_T)")
    demos = bags.read_episodes(root / "bags" / "demos_L", complete_only=True)
    nops = {"L": nops_from_demos(p, demos, timings=planning_times(root / "bags" / "demos_L"))}
    t_dir = root / "bags" / "demos_T"
    t_demos = bags.read_episodes(t_dir, complete_only=True) if t_dir.exists() else []
    if t_demos:
        idx, eps = _in_order(t_demos, T)
        nops["T"] = nops_from_demos(p, eps, timings=planning_times(t_dir))
        nops["T"]["indices"], nops["T"]["complete"] = idx, len(idx) == len(T)
    if len(t_demos) < len(T):
        print(f"  bags/demos_T holds {len(t_demos)} of {len(T)} episodes: NOPS on T is reported on those "
              f"(complete them with: adaptive-reach demos --targets T --out bags/demos_T)", flush=True)
    res["nops"] = {k: _strip(v) for k, v in nops.items()}
    timing["nops_per_trajectory_s"] = nops["L"]["time_per_trajectory_s"]
    if "T" in nops:
        timing["nops_per_trajectory_T_s"] = nops["T"]["time_per_trajectory_s"]

    from arm_sim.parallel import default_jobs
    jobs = args.jobs if args.jobs is not None else default_jobs()
    with tempfile.TemporaryDirectory(prefix="reproduce_policies_") as tmp:
        trainings = _Trainings(p, jobs, Path(tmp))
        try:
            dagger_dirs = sorted((root / "bags" / "dagger_L").glob("round_[0-9][0-9]"))
            ws = _submit_trainings(trainings, root, prof, args.seed, dagger_dirs)
            if jobs > 1:
                print(f"  {len(trainings.pending)} XCSF trainings submitted to {jobs} worker processes", flush=True)
            t_train = time.perf_counter()

            _stage(2, n, f"XCSF plain cloning (pi_theta0), {prof['iterations']} iterations")
            pi0, timing["train_plain_s"] = trainings.get("pi_theta0")

            _stage(3, n, "DAgger round by round from the shipped relabelled states (bags/dagger_L)")
            rounds, pid, timing["train_dagger_s"] = _train_rounds(
                lambda r: trainings.get(f"DAgger round {r}"), dagger_dirs, {"L": L, "T": T}, nops, ("L",),
                "DAgger", first=(pi0, 0.0))
            res["dagger_rounds"] = rounds

            _stage(4, n, f"the workspace policy (ours): relative inputs, population "
                         f"{prof['workspace_population']}, the L and W demonstrations (bags/demos_W) and "
                         "DAgger labels over L and W (bags/dagger_LW)")
            if ws is None:
                print("  bags/demos_W is not there: no workspace policy in this run", flush=True)
                res["workspace_rounds"], pws, timing["train_workspace_s"] = [], None, 0.0
            else:
                res["workspace_rounds"], pws, timing["train_workspace_s"] = _train_rounds(
                    lambda r: trainings.get(f"workspace policy round {r}"), ws, {k: sets[k] for k in ("L", "W", "T")},
                    nops, ("L", "W"), "workspace policy")
            timing["train_stages_wall_s"] = time.perf_counter() - t_train
            timing["train_jobs"] = jobs
        finally:
            trainings.close()

    _stage(5, n, "experiment 1: NOPS and the policies on L and T, maps, paths and speeds")
    default = _shipped_default(root)
    res["experiment1"], timing["policy_per_trajectory_s"] = _experiment1(p, pi0, pid, L, T, nops, prof, out,
                                                                         workspace=pws, default=default)

    _stage(6, n, f"experiment 2: LCEPS vs GCEPS on A and B ({prof['exp2_iterations']} iterations each)")
    res["experiment2"], timing["tuning_exp2_s"] = _experiment2(p, pid, pi0, sets, nops, prof, args.seed, out,
                                                               workspace=pws, default=default)

    _stage(7, n, f"experiment 3: GCEPS vs LCEPS vs active LCEPS over T "
                 f"({prof['exp3_gceps_iterations']} GCEPS iterations and the same episodes for LCEPS)")
    res["experiment3"], timing["tuning_exp3_s"] = _experiment3(p, pid, pi0, L, T, nops, prof, args.seed, out,
                                                               default=default)
    res["learning_curve"] = _learning_curve(root, out)

    arm = CHANGED_ARM[args.profile]
    _stage(8, n, f"adaptation to a changed arm: {', '.join(arm['changes'])} (model-based against "
                 f"model-free, NOPS on the changed arm)")
    res["changed_arm"], timing["changed_arm_s"] = _changed_arm(default, pid, arm, args.seed, out)

    timing["ratio_nops_to_policy"] = timing["nops_per_trajectory_s"] / timing["policy_per_trajectory_s"]
    timing["total_s"] = time.perf_counter() - t_start
    res["timing"] = timing
    _stage(9, n, f"report: {out / 'report.md'}")
    write_json(out / "results.json", res)
    (out / "report.md").write_text(_report(res), encoding="utf-8")
    print(f"wrote {out / 'report.md'}, {out / 'results.json'} and the figures "
          f"({timing['total_s']:.0f} s in all)")
    return 0


def _versions() -> dict:
    import numpy
    import scipy
    from arm_sim.bags import BAG_FORMAT_VERSION
    from xcsf_policy.policy import POLICY_FORMAT_VERSION
    return {"numpy": numpy.__version__, "scipy": scipy.__version__, "bag_format": BAG_FORMAT_VERSION,
            "policy_format": POLICY_FORMAT_VERSION}


def _in_order(episodes, targets):
    """(indices, episodes): the T indices that have an episode, ascending, and those episodes."""
    pairs = []
    for e in episodes:
        d = np.linalg.norm(targets - e.target, axis=1)
        i = int(np.argmin(d))
        if d[i] > 1e-6:
            raise ValueError(f"episode to {e.target} is not on a target of the set")
        pairs.append((i, e))
    pairs.sort(key=lambda x: x[0])
    return [i for i, _ in pairs], [e for _, e in pairs]


def _gap_to_nops(J_policy, nops_T):
    """Mean policy J minus mean NOPS J on the targets NOPS has (J_policy over the whole set); > 0 = worse."""
    return float(np.mean(np.asarray(J_policy)[nops_T["indices"]]) - nops_T["J_mean"])


def _gap_closed(j_before, j_after, j_ref):
    """Fraction of the gap J_before - J_ref closed by J_after (1 = reached the reference)."""
    gap = j_before - j_ref
    return float((j_before - j_after) / gap) if gap > 0 else float("nan")


def _train_rounds(policy_for_round, dirs, sets, nops, learning, label, first=None):
    """Round r: policy_for_round(r) -> (policy, training wall time), a policy trained on the
    demonstrations plus the relabelled states of dirs[:r] (round 0: `first`, a (policy, wall) pair, when
    given), evaluated on every set of `sets` (name -> targets). The chosen round has the highest success
    over the `learning` sets, then the lowest mean J over them. Returns (rounds, the chosen round's
    policy, training wall time)."""
    from arm_sim import bags
    from reach_cli.evaluation import evaluate_policy
    states, rounds, policies, wall_total = 0, [], [], 0.0
    n_learning = sum(len(sets[k]) for k in learning)
    for r in range(len(dirs) + 1):
        if r:
            states += int(sum(len(e.labels) for e in bags.read_episodes(dirs[r - 1])))
        pol, wall = first if (r == 0 and first is not None) else policy_for_round(r)
        wall_total += wall
        ev = {k: evaluate_policy(pol, tg, record=False) for k, tg in sets.items()}
        row = {"round": r, "relabelled_states": states, "train_s": wall, **{k: _strip(v) for k, v in ev.items()},
               "L_J_vs_nops": ev["L"]["J_mean"] / nops["L"]["J_mean"],
               "learning_success": sum(ev[k]["success"] * len(sets[k]) for k in learning) / n_learning,
               "learning_J": sum(ev[k]["J_mean"] * len(sets[k]) for k in learning) / n_learning}
        if "T" in nops and "T" in ev:
            row["T_J_gap_to_nops"] = _gap_to_nops([e["J"] for e in ev["T"]["episodes"]], nops["T"])
        rounds.append(row)
        policies.append(pol)
        print(f"  {label} round {r}: " + " | ".join(f"{k} {100 * ev[k]['success']:.0f} % J {ev[k]['J_mean']:+.5f}"
                                                    for k in sets), flush=True)
    best = max(range(len(rounds)), key=lambda i: (rounds[i]["learning_success"], -rounds[i]["learning_J"]))
    for i, rr in enumerate(rounds):
        rr["chosen"] = i == best
    return rounds, policies[best], wall_total


def _submit_trainings(trainings, root, prof, seed, dagger_dirs):
    """Submit every training of the run, in the order the stages need them: pi_theta0 (plain cloning of
    the L demonstrations), the DAgger rounds 1..k (round r: the L demonstrations plus
    bags/dagger_L/round_01..r), and the workspace policy's rounds 0..k (ours, issue 7: relative inputs
    (the hand-to-target error) and a larger population, trained on the NOPS demonstrations of L and W
    (bags/demos_W, targets between T's) plus the shipped DAgger labels over L and W
    (bags/dagger_LW/round_01..r), T held out). Returns the workspace rounds' label folders, None when
    bags/demos_W is not there."""
    from xcsf_policy.policy import PolicySettings
    demos_L = [root / "bags" / "demos_L"]
    trainings.submit("pi_theta0", demos_L, [], prof["iterations"], seed)
    for r in range(1, len(dagger_dirs) + 1):
        trainings.submit(f"DAgger round {r}", demos_L, dagger_dirs[:r], prof["iterations"], seed)
    w_dir = root / "bags" / "demos_W"
    if not w_dir.exists():
        return None
    dirs = sorted((root / "bags" / "dagger_LW").glob("round_[0-9][0-9]"))[:prof.get("workspace_rounds")]
    settings = PolicySettings(inputs="relative", error_gain=prof["workspace_error_gain"])
    for r in range(len(dirs) + 1):
        trainings.submit(f"workspace policy round {r}", demos_L + [w_dir], dirs[:r], prof["workspace_iterations"],
                         seed, settings=settings, population=prof["workspace_population"])
    return dirs


def _shipped_default(root: Path):
    """The live system's default policy (xcsf_policy.DEFAULT_POLICY, shipped, trained by
    `train --profile workspace`), evaluated beside the run's own trainings; None if absent."""
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.policy import XCSFPolicy
    path = root / DEFAULT_POLICY
    return XCSFPolicy.load(path) if path.exists() else None


def _experiment1(p, pi0, pid, L, T, nops, prof, out, workspace=None, default=None):
    from arm_sim import rollout
    from reach_cli.evaluation import evaluate_policy, workspace_grid
    from reach_cli.plots import paths_and_speeds, performance_map
    exp1 = {"nops_L": _strip(nops["L"])}
    if "T" in nops:
        exp1["nops_T"] = _strip(nops["T"])
    episodes = {}
    policies = [("pi0", pi0), ("dagger", pid)] + ([("workspace", workspace)] if workspace is not None else [])
    policies += [("default", default)] if default is not None else []
    for name, pol in policies:
        for tname, tg in (("L", L), ("T", T)):
            ev = evaluate_policy(pol, tg, record=tname == "L")   # paths and speeds are drawn for L only
            exp1[f"{name}_{tname}"] = _strip(ev)
            episodes[(name, tname)] = ev["episodes"]
    for tname in ("L", "T"):
        if tname in nops:
            idx = nops[tname].get("indices", list(range(len(nops[tname]["episodes"]))))
            ref = np.array([e["J"] for e in nops[tname]["episodes"]])
            for name, _ in policies:
                J = np.array([e["J"] for e in episodes[(name, tname)]])[idx]
                exp1[f"{name}_{tname}"]["J_vs_nops"] = float(J.mean() / ref.mean())
                exp1[f"{name}_{tname}"]["J_gap_to_nops"] = float(J.mean() - ref.mean())
                exp1[f"{name}_{tname}"]["worst_targets"] = [
                    {"target": episodes[(name, tname)][idx[i]]["target"], "J": float(J[i]), "nops_J": float(ref[i])}
                    for i in np.argsort(ref - J)[:5]]
    grid = workspace_grid(p, prof["grid"])
    maps = {name: rollout(p, pol, grid).J for name, pol in policies}
    for name in maps:
        performance_map(p, grid, maps[name], out / f"map_{name}.png", f"{name}: J over the workspace", learning=L)
    performance_map(p, grid, maps["dagger"] - maps["pi0"], out / "map_dagger_minus_pi0.png",
                    "DAgger minus plain cloning", learning=L, relative=True, label="J difference")
    if "workspace" in maps:
        performance_map(p, grid, maps["workspace"] - maps["pi0"], out / "map_workspace_minus_pi0.png",
                        "workspace policy minus plain cloning", learning=L, relative=True, label="J difference")
    if "T" in nops and nops["T"]["complete"]:
        performance_map(p, T, [e["J"] for e in nops["T"]["episodes"]], out / "map_nops.png",
                        "NOPS: J over the workspace (T)", learning=L)
    pick = [0, 10, 20, 30]
    paths_and_speeds(p, [("NOPS", [nops["L"]["episodes"][i] for i in pick]),
                         ("pi0", [episodes[("pi0", "L")][i] for i in pick]),
                         ("DAgger", [episodes[("dagger", "L")][i] for i in pick])],
                     out / "paths_speeds.png", "hand paths and speed profiles on four L targets")
    t0 = time.perf_counter()
    rollout(p, pi0, L)                                   # the policy's cost per trajectory, unrecorded
    return exp1, (time.perf_counter() - t0) / len(L)


def _cem(prof, weighting: str = "binary", start: str = "dagger"):
    from ceps_tuner.cem import CEMSettings
    from ceps_tuner.tuning import TUNE_PROFILES
    s2 = prof["protected_sigma2_init"] if weighting == "protected" else prof["sigma2_init"]
    if start == "default":     # the default policy: tune's default profile's sigma2_0 (docs/tuning.md)
        s2 = TUNE_PROFILES["default"].cem.sigma2_init
    return CEMSettings(n_samples=prof["samples"], sigma2_init=s2,
                       elite_fraction=prof["elite_fraction"], sigma2_noise=prof["sigma2_noise"])


def _experiment2(p, pid, pi0, sets, nops, prof, seed, out, workspace=None, default=None):
    from arm_sim import rollout
    from ceps_tuner.tuning import evaluate_theta, tune
    from nops_planner.nops import NOPSPlanner
    from reach_cli.evaluation import workspace_grid
    from reach_cli.plots import performance_map
    L = sets["L"]
    exp2: dict = {"nops": {}}
    theta0 = pid.get_param_vector().copy()
    before_L = evaluate_theta(pid, theta0, L)
    grid = workspace_grid(p, prof["grid"])
    map0 = rollout(p, pid, grid).J
    t_tune = 0.0
    # (label, method, weighting, start policy, iterations): the DAgger policy's runs, then protected
    # LCEPS from the workspace policy (workspace_ceps_iterations; 0 in the quick profile: it is 4-6x
    # slower to tune than the DAgger policy, its measured runs are in the README)
    runs = [(label, method, weighting, "dagger", prof["exp2_iterations"]) for label, method, weighting in EXP2_METHODS
            if label not in prof.get("exp2_skip", ())]
    if workspace is not None and prof.get("workspace_ceps_iterations", 0) > 0:
        runs.append(("lceps-protected-from-workspace", "lceps", "protected", "workspace",
                     prof["workspace_ceps_iterations"]))
    if default is not None and prof.get("default_ceps_iterations", 0) > 0:
        runs.append(("lceps-protected-from-default", "lceps", "protected", "default",
                     prof["default_ceps_iterations"]))
    starts = {"dagger": (pid, theta0, before_L)}      # start -> (policy, theta, its J on L)
    if any(run[3] == "default" for run in runs):
        theta_d = default.get_param_vector().copy()
        starts["default"] = (default, theta_d, evaluate_theta(default, theta_d, L))
    if any(run[3] == "workspace" for run in runs):
        theta_w = workspace.get_param_vector().copy()
        starts["workspace"] = (workspace, theta_w, evaluate_theta(workspace, theta_w, L))
    for tname in ("A", "B"):
        target = sets[tname][None, :]
        ref = NOPSPlanner(p).run(target[0])   # one closed-loop NOPS episode: the reference cost
        exp2["nops"][tname] = {"J": float(ref.J), "reached": bool(ref.reached), "duration": float(ref.duration)}
        befores = {start: evaluate_theta(pol0, th, target) for start, (pol0, th, _) in starts.items()}
        for label, method, weighting, start, iterations in runs:
            pol0, theta_start, start_L = starts[start]
            before = befores[start]
            t0 = time.perf_counter()
            theta, sr = tune(pol0, method, target, np.random.default_rng(seed),
                             iterations=iterations, cem=_cem(prof, weighting, start), weighting=weighting,
                             reference_targets=L, goal_weight=prof["goal_weight"],
                             progress=_iteration_printer(f"{label} on {tname}", iterations))
            t_tune += time.perf_counter() - t0
            after = evaluate_theta(pol0, theta, target)
            after_L = evaluate_theta(pol0, theta, L)
            exp2[f"{label}_{tname}"] = {"start": start,
                "target_J_before": before["J_mean"], "target_J_after": after["J_mean"],
                "target_reached_after": after["success"], "nops_J": float(ref.J),
                "gap_closed": _gap_closed(before["J_mean"], after["J_mean"], float(ref.J)),
                "L_J_before": start_L["J_mean"], "L_J_after": after_L["J_mean"],
                "L_J_change": (after_L["J_mean"] - start_L["J_mean"]) / abs(start_L["J_mean"]),
                "L_success_before": start_L["success"], "L_success_after": after_L["success"],
                "iterations": sr.iterations, "episodes": sr.total_episodes, "elapsed_s": sr.elapsed}
            if start == "dagger":
                pol = pid.copy()
                pol.set_param_vector(theta)
                performance_map(p, grid, rollout(p, pol, grid).J - map0,
                                out / f"map_{label}_{tname}_minus_dagger.png",
                                f"{label.upper()} on {tname} minus the DAgger policy", learning=L, relative=True,
                                label="J difference")
            e = exp2[f"{label}_{tname}"]
            print(f"  {label} on {tname}: J {e['target_J_before']:+.5f} -> {e['target_J_after']:+.5f} "
                  f"(NOPS {ref.J:+.5f}); L {e['L_J_before']:+.5f} -> {e['L_J_after']:+.5f} "
                  f"({100 * e['L_success_after']:.0f} %)", flush=True)
    return exp2, t_tune


def cost_text(best: float, mean: float) -> str:
    """An iteration's progress text; an LCEPS iteration whose mean episode matched no classifier
    (nothing to tune, no sample run) has no costs."""
    if math.isnan(best) and math.isnan(mean):
        return "no classifier matched: target skipped"
    return f"best {best:+.5f}" + ("" if math.isnan(mean) else f" mean {mean:+.5f}")


def _iteration_printer(label, total):
    from arm_sim.progress import Progress
    bar = Progress(total, label)

    def progress(it, best, mean, elapsed):
        bar.update(it + 1, cost_text(best, mean))
        if it + 1 >= total:
            bar.close()
    return progress


def _experiment3(p, pid, pi0, L, T, nops, prof, seed, out, default=None):
    from ceps_tuner.tuning import evaluate_thetas, tune
    from reach_cli.plots import cost_vs_time
    n_samples = prof["samples"]
    k_g = prof["exp3_gceps_iterations"]
    stride = prof.get("exp3_stride", 1)
    ref_T = None
    if "T" in nops:      # NOPS's J per T target, NaN where not planned (the active prior then uses the largest gap)
        ref_T = np.full(len(T), np.nan)
        ref_T[nops["T"]["indices"]] = [e["J"] for e in nops["T"]["episodes"]]
        ref_T = ref_T[::stride]
    T = T[::stride]
    episodes = k_g * (n_samples + 1) * len(T)
    k_l = int(round(episodes / (n_samples + 2)))      # LCEPS: N samples + the mean + the matched episode
    # protected LCEPS also runs the mean policy on every L target to find its subspace
    k_p = int(episodes // (n_samples + 2 + len(L)))
    runs = [("gceps", "dagger", "gceps", k_g, "binary"), ("lceps", "dagger", "lceps", k_l, "binary"),
            ("lceps-active", "dagger", "lceps-active", k_l, "binary"),
            ("lceps-active-protected", "dagger", "lceps-active", k_p, "protected"),
            ("gceps", "pi0", "gceps", k_g, "binary"), ("lceps-active", "pi0", "lceps-active", k_l, "binary")]
    if default is not None:    # the shipped default policy, with tune's default sigma2_0 (see _cem)
        runs.append(("gceps", "default", "gceps", k_g, "binary"))
    exp3: dict = {"targets": len(T), "episodes_per_run": episodes, "gceps_iterations": k_g, "lceps_iterations": k_l,
                  "protected_iterations": k_p, "runs": {}}
    curves: dict = {}
    t_tune = 0.0
    for label, start, method, iters, weighting in runs:
        pol = {"dagger": pid, "pi0": pi0, "default": default}[start]
        every = max(1, iters // 10)
        snaps = [(0, 0.0, 0, pol.get_param_vector().copy())]

        def keep(record, mean, snaps=snaps, every=every, iters=iters):
            if (record.iteration + 1) % every == 0 or record.iteration + 1 == iters:
                snaps.append((record.iteration + 1, record.elapsed, record.total_episodes, mean.copy()))

        t0 = time.perf_counter()
        _, sr = tune(pol, method, T, np.random.default_rng(seed), iterations=iters,
                     cem=_cem(prof, weighting, start),
                     weighting=weighting, reference_targets=L if weighting != "binary" else None,
                     reference_costs=ref_T if method == "lceps-active" else None,
                     goal_weight=prof["goal_weight"], on_iteration=keep,
                     progress=_iteration_printer(f"{label} over T from {start}", iters))
        t_tune += time.perf_counter() - t0
        thetas = np.stack([s[3] for s in snaps])
        evT, evL = evaluate_thetas(pol, thetas, T), evaluate_thetas(pol, thetas, L)
        curve = [{"iteration": it, "elapsed_s": el, "episodes": ep, "T_J": float(evT["J"][i].mean()),
                  "T_success": float(evT["reached"][i].mean()), "L_J": float(evL["J"][i].mean()),
                  "L_success": float(evL["reached"][i].mean())}
                 for i, (it, el, ep, _) in enumerate(snaps)]
        name = f"{label}_from_{start}"
        exp3["runs"][name] = {"method": label, "weighting": weighting, "start": start, "iterations": sr.iterations,
                              "episodes": sr.total_episodes, "elapsed_s": sr.elapsed,
                              "T_J_std_after": float(evT["J"][-1].std()), "L_J_std_after": float(evL["J"][-1].std()),
                              "curve": curve}
        curves[f"{label.upper()} from {start}"] = {
            "T": [(c["elapsed_s"], c["T_J"]) for c in curve], "L": [(c["elapsed_s"], c["L_J"]) for c in curve]}
        c0, c1 = curve[0], curve[-1]
        print(f"  {name}: T {c0['T_J']:+.5f} ({100 * c0['T_success']:.0f} %) -> {c1['T_J']:+.5f} "
              f"({100 * c1['T_success']:.0f} %); L {c0['L_J']:+.5f} -> {c1['L_J']:+.5f} "
              f"({100 * c1['L_success']:.0f} %) in {sr.elapsed:.0f} s", flush=True)
    refs = {"L": ("NOPS", nops["L"]["J_mean"])}
    if ref_T is not None and np.isfinite(ref_T).all():
        refs["T"] = ("NOPS", float(ref_T.mean()))
    cost_vs_time(curves, out / "cost_vs_time.png", "adaptation over the workspace: J against tuning time",
                 references=refs)
    return exp3, t_tune


def _changed_arm(default, pid, arm: dict, seed: int, out: Path) -> tuple[dict, float]:
    """Stage 8: each change of arm["changes"] adapted to from the shipped default policy (the DAgger
    policy if it is not shipped), as `adaptive-reach adapt` does; (results, wall time)."""
    from arm_sim.perturbation import parse_change
    from reach_cli import adaptation as ad
    policy, name = (default, "default") if default is not None else (pid, "dagger")
    t0 = time.perf_counter()
    rows = []
    for spec in arm["changes"]:
        row, _ = ad.adapt_to_change(policy, parse_change(spec), seed=seed, iterations=arm["iterations"],
                                    model_free_iterations=arm["model_free_iterations"],
                                    samples=arm["samples"], search_targets=arm["search_targets"],
                                    nops=arm["nops"], log=lambda text: print(f"  {text}", flush=True),
                                    show_iterations=False)
        rows.append({"spec": spec, **row})
    ad.plot_adaptation(rows, out / "changed_arm.png")
    return {"policy": name, "settings": dict(arm, changes=list(arm["changes"])), "rows": rows}, \
        time.perf_counter() - t0


def _learning_curve(root: Path, out: Path) -> Optional[dict]:
    """The learning curve measured by benchmarks/learning_curve.py (docs/results/learning_curve.json,
    shipped; training it takes longer than this report), with its plot copied into the run's folder."""
    import json
    import shutil
    src = root / "docs" / "results" / "learning_curve.json"
    if not src.exists():
        return None
    doc = json.loads(src.read_text())
    png = src.with_suffix(".png")
    if png.exists():
        shutil.copyfile(png, out / "learning_curve.png")
    return doc


def _fmt(d):
    return f"{d['J_mean']:+.5f} ± {d['J_std']:.5f} | {100 * d['success']:.0f} % | {d['duration_mean']:.2f} s"


def _report(r: dict) -> str:
    from ceps_tuner.protected import PROTECTED_RATIO
    from reach_cli.adaptation import report_section as ad_report_section
    e1, e2, e3, t = r["experiment1"], r["experiment2"], r["experiment3"], r["timing"]
    s = r["settings"]
    lines = [f"# adaptive_reach reproduction ({r['profile']} profile, seed {r['seed']})", "",
             f"Total run time {t['total_s']:.0f} s. Settings: {s}.", "",
             "## Experiment 1: generalisation (NOPS vs the learned policies)", "",
             "| controller | set | J (mean ± std) | success | mean duration | J / NOPS J | J − NOPS J |",
             "|---|---|---|---|---|---|---|"]
    nt = r["nops"].get("T", {})
    nops_t_label = "NOPS" if nt.get("complete") else f"NOPS (on {nt.get('n', 0)} of 94 targets)"
    for key, label in (("nops_L", "NOPS"), ("pi0_L", "pi_theta0 (plain cloning, the paper)"),
                       ("dagger_L", "DAgger policy"), ("workspace_L", "workspace policy (ours)"),
                       ("default_L", "the shipped default policy (train --profile workspace)"),
                       ("nops_T", nops_t_label), ("pi0_T", "pi_theta0"), ("dagger_T", "DAgger policy"),
                       ("workspace_T", "workspace policy (T held out)"),
                       ("default_T", "the shipped default policy (T held out)")):
        if key in e1:
            ratio = e1[key].get("J_vs_nops", 1.0 if key.startswith("nops") else float("nan"))
            gap = e1[key].get("J_gap_to_nops", 0.0 if key.startswith("nops") else float("nan"))
            lines.append(f"| {label} | {key[-1]} | {_fmt(e1[key])} | {ratio:.2f} | {gap:+.5f} |")
    if "nops_T" not in e1:
        lines.append("| NOPS | T | not in this run: bags/demos_T not shipped |")
    lines += ["", "J / NOPS J: the policy's mean J over the NOPS mean J (1 = as good as the planner; meaningful "
              "while both are negative, i.e. most targets reached); J − NOPS J: the gap (> 0 = worse). On the "
              "targets NOPS was run on.", "",
              "![pi0 map](map_pi0.png) ![DAgger map](map_dagger.png)", ""]
    if "default_T" in e1:
        lines += ["The shipped default policy (policies/pi_workspace.npz) is trained by `adaptive-reach train "
                  "--profile workspace` (docs/workspace_policy.md), not in this run.", "",
                  "![default map](map_default.png)", ""]
    if nt.get("complete"):
        lines += ["![NOPS map](map_nops.png)", ""]
    lines += ["![DAgger minus pi0](map_dagger_minus_pi0.png)", "", "![paths](paths_speeds.png)", "",
              "## Closing the imitation gap: DAgger round by round", "",
              "Round r: XCSF trained on the demonstrations plus the relabelled states of rounds 1..r "
              "(bags/dagger_L); round 0 is plain cloning.", "",
              "| round | relabelled states | L success | L J / NOPS | T success | T J − NOPS J | chosen |",
              "|---|---|---|---|---|---|---|"]
    for rr in r["dagger_rounds"]:
        tj = f"{rr['T_J_gap_to_nops']:+.5f}" if "T_J_gap_to_nops" in rr else "-"
        lines.append(f"| {rr['round']} | {rr['relabelled_states']} | {100 * rr['L']['success']:.0f} % | "
                     f"{rr['L_J_vs_nops']:.2f} | {100 * rr['T']['success']:.0f} % | {tj} | "
                     f"{'yes' if rr['chosen'] else ''} |")
    if r.get("workspace_rounds"):
        lines += ["", "## The workspace policy (ours): relative inputs, L and W, DAgger over L and W", "",
                  f"XCSF with the hand-to-target error as its first inputs (gain {s['workspace_error_gain']}) and "
                  f"a population of {s['workspace_population']}, trained on the NOPS demonstrations of L and of W "
                  "(80 targets between T's, bags/demos_W) plus the relabelled states of rounds 1..r over L and W "
                  "(bags/dagger_LW), each round retrained from scratch. Chosen on the learning targets (L and W); "
                  "T is never trained on.", "",
                  "| round | relabelled states | L success | L J / NOPS | W success | T success (held out) | "
                  "T J − NOPS J | chosen |", "|---|---|---|---|---|---|---|---|"]
        for rr in r["workspace_rounds"]:
            tj = f"{rr['T_J_gap_to_nops']:+.5f}" if "T_J_gap_to_nops" in rr else "-"
            lines.append(f"| {rr['round']} | {rr['relabelled_states']} | {100 * rr['L']['success']:.0f} % | "
                         f"{rr['L_J_vs_nops']:.2f} | {100 * rr['W']['success']:.0f} % | "
                         f"{100 * rr['T']['success']:.0f} % | {tj} | {'yes' if rr['chosen'] else ''} |")
        lines += ["", "![workspace map](map_workspace.png) ![workspace minus pi0](map_workspace_minus_pi0.png)"]
    lines += ["", "## Experiment 2: adaptation to a new target (Table II)", "",
              "From the DAgger policy (LCEPS-PROTECTED-FROM-WORKSPACE: from the workspace policy, whose L is "
              "its own; LCEPS-PROTECTED-FROM-DEFAULT: from the shipped default policy, with tune's default "
              "sigma2_0, docs/tuning.md). LCEPS is the paper's (binary mask: every classifier that matched the "
              "target's episode); LCEPS-SHARE (ours) weights each classifier by its share of matches "
              "against the L episodes; LCEPS-EXCLUSIVE (ours) moves only the classifiers that matched the target's "
              "episode and none of the L episodes, so every L episode stays exactly as it was; LCEPS-PROTECTED "
              "(ours) moves every matched classifier but only in the directions of its weights that the L "
              f"episodes see {PROTECTED_RATIO:g} times less than the target's (sigma2_0 {s.get('protected_sigma2_init', '-')}). Search cost "
              f"J + {s['goal_weight']} x (closest approach to the goal set, m); every J reported is the task's.",
              "",
              "| method | target | J on target before -> after (NOPS) | reached | gap closed | J on L before -> "
              "after | L change | success on L |", "|---|---|---|---|---|---|---|---|"]
    for k, v in e2.items():
        if k == "nops":
            continue
        method, tname = k.rsplit("_", 1)
        lines.append(f"| {method.upper()} | {tname} | {v['target_J_before']:+.5f} -> {v['target_J_after']:+.5f} "
                     f"({v['nops_J']:+.5f}) | {100 * v['target_reached_after']:.0f} % | "
                     f"{100 * v['gap_closed']:.0f} % | {v['L_J_before']:+.5f} -> {v['L_J_after']:+.5f} | "
                     f"{100 * v['L_J_change']:+.1f} % | {100 * v['L_success_before']:.0f} -> "
                     f"{100 * v['L_success_after']:.0f} % |")
    per_episode = {}
    for k, v in e2.items():
        if k != "nops" and v.get("episodes"):
            per_episode.setdefault(v.get("start", "dagger"), []).append(v["elapsed_s"] / v["episodes"])
    if per_episode:
        lines += ["", "Tuning cost per episode, by start policy: " + ", ".join(
            f"{start} {1e3 * float(np.mean(c)):.2f} ms" for start, c in per_episode.items()) + "."]
    lines += ["", "Relative maps (tuned minus the DAgger policy; blue = better):", ""]
    lines += [f"![{m} {tg}](map_{m}_{tg}_minus_dagger.png)" for tg in ("A", "B")
              for m, _, _ in EXP2_METHODS if f"{m}_{tg}" in e2]
    lines += ["", "## Experiment 3: adaptation over the workspace (Table I, Fig. 7)", "",
              f"Equal budgets of {e3['episodes_per_run']} episodes: GCEPS {e3['gceps_iterations']} iterations "
              f"over the {e3['targets']} T targets, LCEPS {e3['lceps_iterations']} iterations of one target each "
              f"(protected LCEPS {e3.get('protected_iterations', '-')}: each also runs the mean policy on the L "
              "targets to find the directions they do not see, and protects L only).", "",
              "| method | from | J over T before -> after | success on T | J over L before -> after | "
              "success on L | wall time |", "|---|---|---|---|---|---|---|"]
    for name, v in e3["runs"].items():
        c0, c1 = v["curve"][0], v["curve"][-1]
        lines.append(f"| {v['method'].upper()} | {v['start']} | {c0['T_J']:+.5f} -> {c1['T_J']:+.5f} ± "
                     f"{v['T_J_std_after']:.5f} | {100 * c0['T_success']:.0f} -> {100 * c1['T_success']:.0f} % | "
                     f"{c0['L_J']:+.5f} -> {c1['L_J']:+.5f} | {100 * c0['L_success']:.0f} -> "
                     f"{100 * c1['L_success']:.0f} % | {v['elapsed_s']:.0f} s |")
    if nt.get("complete"):
        lines.append(f"| NOPS (reference) | - | {e1['nops_T']['J_mean']:+.5f} | "
                     f"{100 * e1['nops_T']['success']:.0f} % | {e1['nops_L']['J_mean']:+.5f} | "
                     f"{100 * e1['nops_L']['success']:.0f} % | {t.get('nops_per_trajectory_T_s', 0) * 94:.0f} s "
                     "of planning (94 trajectories) |")
    lines += ["", "![cost vs time](cost_vs_time.png)", ""]
    lc = r.get("learning_curve")
    if lc:
        learners = [k for k in ("xcsf", "mlp") if all(k in st for st in lc["stages"])]
        names = {"xcsf": "XCSF", "mlp": "MLP peer"}
        lines += ["## Learning curve: planner labels against success and J / NOPS over T", "",
                  f"Measured by `{lc['command']}` on {lc['date']} (not in this run: it trains one XCSF and "
                  "one MLP per stage on the shipped label folders). T is never trained on; R: "
                  f"{lc['R']}. Stages up to 'cloning' learn from the demonstrations alone; the later ones add "
                  "planner labels of the states the policy visits (DAgger).", "",
                  "| stage | labels | " + " | ".join(f"{names[k]}: T success, J / NOPS, R success" for k in learners)
                  + " |", "|---|---|" + "---|" * len(learners)]
        for st in lc["stages"]:
            lines.append(f"| {st['stage']} | {st['samples']} | " + " | ".join(
                f"{100 * st[k]['success_T']:.1f} %, {st[k]['J_over_nops_T']:.3f}, {100 * st[k]['success_R']:.1f} %"
                for k in learners) + " |")
        lines += ["", "![learning curve](learning_curve.png)", ""]
    ca = r.get("changed_arm")
    if ca:
        cs = ca["settings"]
        section = ad_report_section(ca["rows"]).rstrip("\n").split("\n")
        lines += section[:4] + [
            f"From the {'shipped default' if ca['policy'] == 'default' else 'DAgger'} policy, on L. "
            f"Model-based: 10 real episodes identify the arm, {cs['iterations']} CEM iterations of "
            f"{cs['samples']} candidates on the identified model over "
            f"{cs['search_targets'] or 50} L targets, 10 real episodes confirm. Model-free: the same "
            f"search scored on real episodes, at most {cs['model_free_iterations']} iterations, stopping "
            "once it matches the model-based search cost. "
            + ("NOPS is planned with the changed arm's true parameters. " if cs["nops"] else
               "NOPS is not run in this profile. ") + "Cells: L success, mean J.", ""] + section[4:] + [
            "", "![changed arm](changed_arm.png)", ""]
    lines += ["## Timing", "", "| what | figure |", "|---|---|",
              f"| NOPS per closed-loop trajectory (L) | {t['nops_per_trajectory_s']:.2f} s |"]
    if "nops_per_trajectory_T_s" in t:
        lines.append(f"| NOPS per closed-loop trajectory (T) | {t['nops_per_trajectory_T_s']:.2f} s |")
    lines += [f"| policy per trajectory (batched over L) | {1e3 * t['policy_per_trajectory_s']:.2f} ms |",
              f"| ratio NOPS / policy | {t['ratio_nops_to_policy']:.0f}x |",
              f"| XCSF training, plain / all DAgger rounds / all workspace rounds | {t['train_plain_s']:.1f} s / "
              f"{t['train_dagger_s']:.1f} s / {t.get('train_workspace_s', 0.0):.1f} s |",
              f"| tuning, experiment 2 / experiment 3 | {t['tuning_exp2_s']:.0f} s / {t['tuning_exp3_s']:.0f} s |",
              *([f"| adaptation to a changed arm (stage 8) | {t['changed_arm_s']:.0f} s |"]
                if "changed_arm_s" in t else []),
              f"| whole run | {t['total_s']:.0f} s |", "",
              f"Versions: {r['versions']}.", ""]
    return "\n".join(lines)
