#!/usr/bin/env python3
"""The workspace policy: XCSF against a plain network on the same samples, and the shipped default.

Samples: exactly those the shipped workspace policy learned from (bags/demos_L, bags/demos_W, the
DAgger labels bags/dagger_LW/round_01..03 and the workspace labels bags/dagger_WS/round_01; T is
never trained on).  Learners, each trained here:
  - XCSF, the paper's recipe on these samples (profile default, population 2,000, 400k iterations,
    velocities normalised by 100 rad/s): the workspace policy as it was before the workspace profile;
  - XCSF, `train --profile workspace` (velocities by 2 rad/s, condensation, 4 seeds in one
    population), as many seeds of the whole recipe as --seeds says;
  - the MLP peer (scikit-learn's MLPRegressor, 512-512-256, ReLU, Adam, early stopping) on the
    same standardised inputs: a benchmark-only extra (pip install scikit-learn), skipped without it.
Closed loop on L, T (J / NOPS from the shipped demonstrations), V (60 validation targets, uniform
over the workspace, seed 7: the set that chooses settings) and R (fresh uniform targets, a new seed
each run unless --r-seed).  Also the shipped default policy's one state -> command cost and batched
rollouts of 100 steps per second, with pi_dagger measured in the same run as the baseline.
Run: python benchmarks/bench_workspace_policy.py [--seeds 2] [--no-mlp] [--quick]
"""

import argparse
import dataclasses
import time
import timeit

import _common
import numpy as np

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.task import random_workspace_targets
from xcsf_policy.policy import (Features, PolicySettings, XCSFPolicy, samples_from_episodes,
                                train_policy, xcsf_params_for)

FOLDERS = ("demos_L", "demos_W", "dagger_LW/round_01", "dagger_LW/round_02", "dagger_LW/round_03",
           "dagger_WS/round_01")


def load_samples():
    eps = []
    for f in FOLDERS:
        eps += [e for e in bags.read_episodes(_common.ROOT / "bags" / f) if e.complete or e.labels is not None]
    return eps


def nops_mean(folder):
    J = [e.result.cost for e in bags.read_episodes(_common.ROOT / "bags" / folder) if e.complete]
    return float(np.mean(J))


class MLPPolicy:
    """A scikit-learn regressor on standardised policy inputs, as a rollout policy."""

    def __init__(self, net, features, mu, sd):
        self.net, self.features, self.mu, self.sd = net, features, mu, sd

    def __call__(self, state, target, rows, k):
        x = (self.features(state.q, state.qd, target) - self.mu) / self.sd
        return np.clip(self.net.predict(x), 0.0, 1.0)


def train_mlp(p, eps, seed):
    from sklearn.neural_network import MLPRegressor
    st = PolicySettings(inputs="relative", error_gain=6.0)
    X, Y = samples_from_episodes(p, st, eps)
    mu, sd = X.mean(axis=0), X.std(axis=0)
    net = MLPRegressor(hidden_layer_sizes=(512, 512, 256), early_stopping=True, random_state=seed,
                       max_iter=400).fit((X - mu) / sd, Y)
    return MLPPolicy(net, Features(p, st), mu, sd)


def closed_loop(p, pol, sets, nops):
    row = []
    for name, targets in sets.items():
        r = rollout(p, pol, targets)
        cell = f"{100 * r.reached.mean():.1f} %, J {r.J.mean():+.5f}"
        if name in nops:
            cell += f" ({r.J.mean() / nops[name]:.2f} of NOPS)"
        row.append(cell)
    return row


def command_cost(pol, p):
    rng = np.random.default_rng(3)
    sets = make_target_sets(p)
    r = rollout(p, pol, sets["L"][:5], record=True)
    states = [(r.trajectories.q[b, k], r.trajectories.qd[b, k], sets["L"][b]) for b in range(5)
              for k in range(0, int(r.steps[b]), 3)]
    order = rng.permutation(len(states))
    def run():
        for i in order:
            pol.command(*states[i])
    run()
    return min(timeit.repeat(run, number=5, repeat=5)) / (5 * len(states))


def rollouts_per_s(pol, p, n=200):
    targets = random_workspace_targets(p, n, np.random.default_rng(5))
    rollout(p, pol, targets[:4], max_steps=100)
    t0 = time.perf_counter()
    rollout(p, pol, targets, max_steps=100)
    return n / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=2, help="seeds of each learner (0..N-1)")
    ap.add_argument("--no-mlp", action="store_true", help="leave the MLP peer out")
    ap.add_argument("--r-seed", type=int, default=None, help="seed of R (default: a fresh one)")
    ap.add_argument("--quick", action="store_true", help="shipped policies only, no training")
    a = ap.parse_args()
    print(_common.pin_one_core())
    p = ArmParams()
    ts = make_target_sets(p)
    r_seed = int(np.random.SeedSequence().entropy % 100_000) if a.r_seed is None else a.r_seed
    sets = {"L": ts["L"], "T": ts["T"], "V": random_workspace_targets(p, 60, np.random.default_rng(7)),
            "R": random_workspace_targets(p, 120, np.random.default_rng(r_seed))}
    nops = {"L": nops_mean("demos_L"), "T": nops_mean("demos_T")}
    print(f"NOPS mean J: L {nops['L']:+.5f}, T {nops['T']:+.5f}; R drawn with seed {r_seed}")
    headers = ["learner", "train s", "classifiers", "L", "T (never trained on)", "V (validation)",
               "R (fresh uniform)"]
    rows = []
    shipped = {"pi_dagger (DAgger on L, absolute inputs)": "pi_dagger.npz",
               "pi_workspace (the shipped default)": "pi_workspace.npz"}
    loaded = {}
    for name, f in shipped.items():
        pol = XCSFPolicy.load(_common.ROOT / "policies" / f)
        loaded[f] = pol
        rows.append([name, "-", pol.model.n_active, *closed_loop(p, pol, sets, nops)])
        print(rows[-1], flush=True)
    if not a.quick:
        eps = load_samples()
        print(f"{len(eps)} episodes", flush=True)
        for seed in range(a.seeds):
            t0 = time.perf_counter()
            pol = train_policy(p, eps, "default", iterations=400_000, rng=np.random.default_rng(seed),
                               settings=PolicySettings(inputs="relative", error_gain=6.0),
                               xcsf_params=xcsf_params_for("default", 2000))
            rows.append([f"XCSF, before the workspace profile, seed {seed}", f"{time.perf_counter() - t0:.0f}",
                         pol.model.n_active, *closed_loop(p, pol, sets, nops)])
            print(rows[-1], flush=True)
        for seed in range(a.seeds):
            t0 = time.perf_counter()
            pol = train_policy(p, eps, "workspace", rng=np.random.default_rng(seed))
            rows.append([f"XCSF, train --profile workspace, seed {seed}", f"{time.perf_counter() - t0:.0f}",
                         pol.model.n_active, *closed_loop(p, pol, sets, nops)])
            print(rows[-1], flush=True)
        if not a.no_mlp:
            try:
                import sklearn  # noqa: F401
            except ImportError:
                print("scikit-learn is not installed: no MLP peer (pip install scikit-learn)")
            else:
                for seed in range(a.seeds):
                    t0 = time.perf_counter()
                    pol = train_mlp(p, eps, seed)
                    rows.append([f"MLP 512-512-256, seed {seed}", f"{time.perf_counter() - t0:.0f}",
                                 "-", *closed_loop(p, pol, sets, nops)])
                    print(rows[-1], flush=True)
    print(_common.table(rows, headers))
    base, new = loaded["pi_dagger.npz"], loaded["pi_workspace.npz"]
    cb, cn = command_cost(base, p), command_cost(new, p)
    rb, rn = rollouts_per_s(base, p), rollouts_per_s(new, p)
    print(_common.table([["one state -> command (policy.command)", f"{cb * 1e6:.1f} us", f"{cn * 1e6:.1f} us",
                          f"{cn / cb:.2f}x", "<= 20 us"],
                         ["batched rollouts of 100 steps (200 targets)", f"{rb:,.0f} /s", f"{rn:,.0f} /s",
                          f"{rn / rb:.2f}x", ">= 2,000 /s"]],
                        ["figure", "pi_dagger (baseline)", "pi_workspace (default)", "ratio", "goal"]))


if __name__ == "__main__":
    main()
