#!/usr/bin/env python3
"""XCSF on the real demonstration samples: ours against the `xcsf` C library (PyPI), in one run.

Samples: the (state, command) pairs of the shipped NOPS demonstrations (bags/demos_L).  Held-out error:
train on 40 episodes, measure on the other 10.  Closed loop: train on all 50, run the policy on L and T.
Both learners get the same samples, population 500 and iterations.  Also: CPU time of training, one
state -> command, and batched closed-loop rollouts per second (the issue's goals: training <= 0.5x the
library's CPU time at the same or lower error, one prediction <= 20 us, >= 2,000 rollouts of 100 steps
per second).  The library is a benchmark-only extra: pip install xcsf==1.5.0.
Run: python benchmarks/bench_xcsf_peer.py [--iterations N]
"""

import argparse
import time

import _common
import numpy as np

from arm_sim import ArmParams, bags, make_target_sets, rollout
from xcsf_policy.policy import Features, PolicySettings, XCSFPolicy, samples_from_episodes
from xcsf_policy.xcsf import XCSF, XCSFParams


def library_model(iterations, seed, beta):
    import xcsf
    return xcsf.XCS(
        x_dim=6, y_dim=6, n_actions=1, omp_num_threads=1, random_state=seed, pop_size=500,
        max_trials=iterations, perf_trials=iterations, loss_func="mae", e0=0.01, alpha=1.0, beta=beta,
        nu=5, delta=0.1, theta_del=20, init_fitness=0.01, set_subsumption=False,
        ea={"select_type": "tournament", "select_size": 0.4, "theta_ea": 50, "lambda": 2, "p_crossover": 0.8,
            "err_reduc": 1.0, "fit_reduc": 0.1, "subsumption": False, "pred_reset": False},
        condition={"type": "hyperellipsoid", "args": {"min": -1.0, "max": 1.0, "spread_min": 0.1, "eta": 0}},
        prediction={"type": "rls_linear", "args": {"x0": 1, "scale_factor": 1000, "lambda": 1}})


class LibraryPolicy:
    """The C library's model as an arm_sim rollout policy (same features, clipping, default action)."""

    def __init__(self, model, features):
        self.model, self.features = model, features

    def __call__(self, state, target, rows, k):
        x = self.features(state.q, state.qd, target)
        return np.clip(self.model.predict(np.ascontiguousarray(x)), 0.0, 1.0)


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"bench_xcsf_peer: {_common.pin_one_core()}, {args.iterations} iterations, population 500")
    p = ArmParams()
    demos = bags.read_episodes(_common.ROOT / "bags" / "demos_L", complete_only=True)
    settings = PolicySettings()
    Xtr, Ytr = samples_from_episodes(p, settings, demos[:40])
    Xte, Yte = samples_from_episodes(p, settings, demos[40:])
    Xall, Yall = samples_from_episodes(p, settings, demos)
    sets = make_target_sets(p)
    print(f"samples: {len(Xtr)} train / {len(Xte)} held out (command rms {np.sqrt(np.mean(Yte ** 2)):.4f}); "
          f"all {len(Xall)}")
    rows = []
    try:
        import xcsf  # noqa: F401
        have_lib = True
    except ImportError:
        have_lib = False
        print("(xcsf C library not installed: pip install xcsf==1.5.0 for the peer)")
    learners = [("ours default", lambda: XCSF(XCSFParams(), 6, 6, np.random.default_rng(args.seed))),
                ("ours paper (beta 1)", lambda: XCSF(XCSFParams.paper(), 6, 6, np.random.default_rng(args.seed)))]
    if have_lib:
        learners += [("xcsf library beta 0.1", lambda: library_model(args.iterations, args.seed, 0.1)),
                     ("xcsf library beta 1", lambda: library_model(args.iterations, args.seed, 1.0))]
    XCSF(XCSFParams(), 6, 6, np.random.default_rng(0)).fit(Xtr, Ytr, 500)    # numba warm-up
    for name, make in learners:
        ours = name.startswith("ours")
        m = make()
        t0 = time.process_time()
        if ours:
            m.fit(Xtr, Ytr, args.iterations)
        else:
            m.fit(Xtr, Ytr, verbose=False)
        train_cpu = time.process_time() - t0
        held = rms(np.clip(m.predict(Xte), 0, 1), Yte)
        m2 = make()
        if ours:
            m2.fit(Xall, Yall, args.iterations)
            pol = XCSFPolicy(m2, p, settings)
        else:
            m2.fit(Xall, Yall, verbose=False)
            pol = LibraryPolicy(m2, Features(p, settings))
        x1 = np.ascontiguousarray(Xte[:1])
        n = 2000
        t0 = time.process_time()
        for _ in range(n):
            m2.predict(x1 if not ours else Xte[0])
        single_us = (time.process_time() - t0) / n * 1e6
        resL = rollout(p, pol, sets["L"])
        resT = rollout(p, pol, sets["T"])
        batch = np.repeat(sets["L"], 20, axis=0)[:1000]
        t0 = time.perf_counter()
        rollout(p, pol, batch, max_steps=100)
        rps = len(batch) / (time.perf_counter() - t0)
        rows.append([name, f"{train_cpu:.1f}", f"{held:.4f}", f"{single_us:.1f}",
                     f"{100 * resL.reached.mean():.0f} %", f"{resL.J.mean():+.5f}",
                     f"{100 * resT.reached.mean():.0f} %", f"{resT.J.mean():+.5f}", f"{rps:.0f}"])
    print(_common.table(rows, ["learner", "train CPU s", "held-out rms", "1 predict us", "L success", "L J",
                               "T success", "T J", "rollouts/s (100 steps)"]))
    J_nops = np.mean([e.result.cost for e in demos])
    print(f"NOPS on L: J {J_nops:+.5f}, success 100 %")
    if have_lib:
        print(f"training CPU ratio ours/library (beta 0.1): {float(rows[0][1]) / float(rows[2][1]):.2f}x "
              f"(goal <= 0.5x); held-out rms ours {rows[0][2]} vs library {rows[2][2]}")


if __name__ == "__main__":
    main()
