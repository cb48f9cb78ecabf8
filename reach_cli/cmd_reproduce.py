"""adaptive-reach reproduce [--profile quick|paper] [--out results/RUN] [--seed S]: the paper's pipeline
from the shipped demonstrations, written as results/<run>/report.md + results.json + PNG figures.

Stages (each shows progress): NOPS on L read from the shipped bags (nothing shipped is re-planned) ->
XCSF plain cloning (pi_theta0) -> DAgger from the shipped relabelled states -> experiment 1 (NOPS and
the policies on L and T, maps, paths and speed profiles) -> experiment 2 (LCEPS vs GCEPS on A and on B,
on the target and over L) -> a timing table.  This version does not yet run experiment 3 (over T) nor
NOPS on T (not shipped: some T targets take a minute to plan); the report says so.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

PROFILES = {
    "quick": {"iterations": 200_000, "tune_iterations": 10, "samples": 100, "grid": 17},
    "paper": {"iterations": 1_000_000, "tune_iterations": 100, "samples": 100, "grid": 31},
}


def add_arguments(p) -> None:
    p.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    p.add_argument("--out", default=None, help="output folder (default results/<profile>_<time>)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sigma2-init", type=float, default=0.001,
                   help="CEPS initial variance (the paper's 0.1 is too wide for these weights)")


def _stage(i, n, text):
    print(f"[reproduce {i}/{n}] {text}", flush=True)


def run(args) -> int:
    from arm_sim import ArmParams, bags, make_target_sets, rollout
    from arm_sim.progress import Progress
    from ceps_tuner.cem import CEMSettings
    from ceps_tuner.tuning import evaluate_theta, tune
    from reach_cli.common import write_json
    from reach_cli.evaluation import evaluate_policy, nops_from_demos, workspace_grid
    from reach_cli.plots import paths_and_speeds, performance_map
    from xcsf_policy.policy import samples_from_episodes, train_policy

    prof = PROFILES[args.profile]
    root = Path(__file__).resolve().parent.parent
    out = Path(args.out or f"results/{args.profile}_{time.strftime('%Y%m%d_%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    p = ArmParams()
    sets = make_target_sets(p)
    L, T = sets["L"], sets["T"]
    res: dict = {"profile": args.profile, "seed": args.seed, "params": p.to_dict(), "settings": prof}
    timing = {}
    n = 6

    _stage(1, n, "NOPS on L from the shipped demonstrations (bags/demos_L)")
    demos = bags.read_episodes(root / "bags" / "demos_L", complete_only=True)
    nops_L = nops_from_demos(p, demos)
    res["nops_L"] = {k: v for k, v in nops_L.items() if k != "episodes"}
    timing["nops_per_trajectory_s"] = nops_L["time_per_trajectory_s"]

    _stage(2, n, f"XCSF plain cloning, {prof['iterations']} iterations")
    rng = np.random.default_rng(args.seed)
    bar = {}

    def progress(i, total):
        bar.setdefault("b", Progress(total, "XCSF training")).update(i)

    t0 = time.perf_counter()
    pi0 = train_policy(p, demos, iterations=prof["iterations"], rng=rng, progress=progress)
    bar.pop("b").close()
    timing["train_plain_s"] = time.perf_counter() - t0

    _stage(3, n, "DAgger: retrained on the demonstrations plus the shipped relabelled states")
    relabels = bags.read_episodes(root / "bags" / "dagger_L" / "round_01")
    t0 = time.perf_counter()
    pid = train_policy(p, demos + relabels, iterations=prof["iterations"], rng=np.random.default_rng(args.seed),
                       progress=progress)
    bar.pop("b").close()
    timing["train_dagger_s"] = time.perf_counter() - t0
    res["dagger"] = {"relabelled_states": int(sum(len(e.labels) for e in relabels)),
                     "samples": int(samples_from_episodes(p, pid.settings, demos + relabels)[0].shape[0])}

    _stage(4, n, "experiment 1: NOPS and the policies on L and T, maps, paths")
    exp1 = {}
    for name, pol in (("pi0", pi0), ("dagger", pid)):
        for tname, tg in (("L", L), ("T", T)):
            ev = evaluate_policy(pol, tg)
            exp1[f"{name}_{tname}"] = {k: v for k, v in ev.items() if k != "episodes"}
            if tname == "L":
                exp1[f"{name}_L_episodes"] = ev["episodes"]
    timing["policy_per_trajectory_s"] = exp1["pi0_L"]["time_per_trajectory_s"]
    grid = workspace_grid(p, prof["grid"])
    maps = {}
    for name, pol in (("pi0", pi0), ("dagger", pid)):
        maps[name] = rollout(p, pol, grid).J
        performance_map(p, grid, maps[name], out / f"map_{name}.png", f"{name}: J over the workspace", learning=L)
    performance_map(p, grid, maps["dagger"] - maps["pi0"], out / "map_dagger_minus_pi0.png",
                    "DAgger minus plain cloning", learning=L, relative=True, label="J difference")
    pick = [0, 10, 20, 30]
    paths_and_speeds(p, [("NOPS", [nops_L["episodes"][i] for i in pick]),
                         ("pi0", [exp1["pi0_L_episodes"][i] for i in pick]),
                         ("DAgger", [exp1["dagger_L_episodes"][i] for i in pick])],
                     out / "paths_speeds.png", "hand paths and speed profiles on four L targets")
    for k in ("pi0_L_episodes", "dagger_L_episodes"):
        exp1.pop(k)
    res["experiment1"] = exp1

    _stage(5, n, f"experiment 2: LCEPS vs GCEPS on A and B ({prof['tune_iterations']} iterations each)")
    cem = CEMSettings(n_samples=prof["samples"], sigma2_init=args.sigma2_init)
    exp2 = {}
    theta0 = pid.get_param_vector().copy()
    before_L = evaluate_theta(pid, theta0, L)
    t_tune = 0.0
    for tname in ("A", "B"):
        target = sets[tname][None, :]
        before = evaluate_theta(pid, theta0, target)
        for label, method, weighting in (("lceps", "lceps", "binary"), ("lceps-share", "lceps", "share"),
                                         ("gceps", "gceps", "binary")):
            t0 = time.perf_counter()
            theta, sr = tune(pid, method, target, np.random.default_rng(args.seed),
                             iterations=prof["tune_iterations"], cem=cem, weighting=weighting,
                             reference_targets=L)
            t_tune += time.perf_counter() - t0
            after = evaluate_theta(pid, theta, target)
            after_L = evaluate_theta(pid, theta, L)
            exp2[f"{label}_{tname}"] = {
                "target_J_before": before["J_mean"], "target_J_after": after["J_mean"],
                "target_reached_after": after["success"], "L_J_before": before_L["J_mean"],
                "L_J_after": after_L["J_mean"], "L_success_before": before_L["success"],
                "L_success_after": after_L["success"], "iterations": sr.iterations,
                "episodes": sr.total_episodes, "elapsed_s": sr.elapsed}
            print(f"  {label} on {tname}: J {before['J_mean']:+.5f} -> {after['J_mean']:+.5f}; "
                  f"L {before_L['J_mean']:+.5f} -> {after_L['J_mean']:+.5f}", flush=True)
    res["experiment2"] = exp2
    timing["tuning_s"] = t_tune
    timing["ratio_nops_to_policy"] = timing["nops_per_trajectory_s"] / timing["policy_per_trajectory_s"]
    res["timing"] = timing

    _stage(6, n, f"report: {out / 'report.md'}")
    write_json(out / "results.json", res)
    (out / "report.md").write_text(_report(res), encoding="utf-8")
    print(f"wrote {out / 'report.md'}, {out / 'results.json'} and the figures")
    return 0


def _fmt(d):
    return f"{d['J_mean']:+.5f} ± {d['J_std']:.5f} | {100 * d['success']:.0f} % | {d['duration_mean']:.2f} s"


def _report(r: dict) -> str:
    e1, e2, t = r["experiment1"], r["experiment2"], r["timing"]
    lines = [f"# adaptive_reach reproduction ({r['profile']} profile, seed {r['seed']})", "",
             "## Experiment 1: generalisation (NOPS vs the learned policies)", "",
             "| controller | set | J (mean ± std) | success | mean duration |", "|---|---|---|---|---|",
             f"| NOPS | L | {_fmt(r['nops_L'])} |",
             f"| pi_theta0 (plain cloning, the paper) | L | {_fmt(e1['pi0_L'])} |",
             f"| DAgger policy | L | {_fmt(e1['dagger_L'])} |",
             f"| pi_theta0 | T | {_fmt(e1['pi0_T'])} |",
             f"| DAgger policy | T | {_fmt(e1['dagger_T'])} |",
             "| NOPS | T | not computed in this version (not shipped; minutes per target for some) |", "",
             "![pi0 map](map_pi0.png) ![DAgger map](map_dagger.png)", "",
             "![DAgger minus pi0](map_dagger_minus_pi0.png)", "", "![paths](paths_speeds.png)", "",
             f"DAgger data: {r['dagger']['relabelled_states']} relabelled states, {r['dagger']['samples']} samples.",
             "", "## Experiment 2: adaptation to a new target (Table II)", "",
             "LCEPS is the paper's (binary mask: every classifier that matched the target's episode); "
             "LCEPS-SHARE weights each classifier by its share of matches against the L episodes (ours).", "",
             "| method | target | J on target before -> after | reached after | J on L before -> after | "
             "success on L before -> after |", "|---|---|---|---|---|---|"]
    for k, v in e2.items():
        method, tname = k.split("_")
        lines.append(f"| {method.upper()} | {tname} | {v['target_J_before']:+.5f} -> {v['target_J_after']:+.5f} | "
                     f"{100 * v['target_reached_after']:.0f} % | {v['L_J_before']:+.5f} -> {v['L_J_after']:+.5f} | "
                     f"{100 * v['L_success_before']:.0f} -> {100 * v['L_success_after']:.0f} % |")
    lines += ["", "## Experiment 3: adaptation over the workspace", "",
              "Not run by this version (see the issues).", "",
              "## Timing", "", "| what | figure |", "|---|---|",
              f"| NOPS per closed-loop trajectory (L) | {t['nops_per_trajectory_s']:.2f} s |",
              f"| policy per trajectory (batched over L) | {1e3 * t['policy_per_trajectory_s']:.2f} ms |",
              f"| ratio | {t['ratio_nops_to_policy']:.0f}x |",
              f"| XCSF training, plain / DAgger | {t['train_plain_s']:.1f} s / {t['train_dagger_s']:.1f} s |",
              f"| tuning (experiment 2) | {t['tuning_s']:.1f} s |", ""]
    return "\n".join(lines)
