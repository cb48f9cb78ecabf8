#!/usr/bin/env python3
"""CEPS on the real policy: wall time per GCEPS iteration (N = 100 over the 94 T targets) and per LCEPS
iteration (binary and share weights), and the wall time of the paper's tuning budgets at those rates.

Everything runs in one process on one core with the shipped DAgger policy and the plant model: each
GCEPS iteration is one batched rollout of N + 1 parameter vectors x 94 targets = 9,494 episodes; an
LCEPS iteration is the mean policy's recorded episode (the match) plus N + 1 episodes on one target.
Baseline, measured in the same run: the same 9,494 episodes with a single shared theta (plain
rollout, no per-episode parameters), i.e. what per-sample theta costs on top of a policy evaluation.
On a machine with more than one CPU the GCEPS iterations are measured again on all of them (the
rollouts on threads, as `tune` and `reproduce` run them by default). The first goal (issue 5) was <= 10 s per GCEPS iteration on one core; it was set on a machine where
the baseline took 8.1 s, so the run also reports the machine-independent form, GCEPS <= 10 / 8.1 = 1.23 x
the baseline of the same run. The budget goal: the paper's experiment 3 (100 GCEPS iterations) in
<= 5 min, i.e. <= 3 s per iteration. With --repeat R the baseline and the GCEPS iterations are measured R
times, interleaved, and the fastest of each is reported (another job on the machine only slows a run).
Run: python benchmarks/bench_ceps_tuning.py [--samples N] [--iterations K] [--repeat R] [--policy FILE]
"""

import argparse
import time

import _common
import numpy as np

from arm_sim import ArmParams, make_target_sets, rollout
from ceps_tuner.cem import CEMSettings
from ceps_tuner.tuning import tune
from xcsf_policy.policy import XCSFPolicy


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100, help="N")
    ap.add_argument("--iterations", type=int, default=3, help="iterations timed per search")
    ap.add_argument("--repeat", type=int, default=1, help="measurements of baseline and GCEPS (fastest kept)")
    ap.add_argument("--policy", default=str(_common.ROOT / "policies" / "pi_dagger.npz"))
    args = ap.parse_args()
    cpus = _common.allowed_cpus()
    print(f"bench_ceps_tuning: {_common.pin_one_core()}, N = {args.samples}, policy {args.policy}")
    p = ArmParams()
    sets = make_target_sets(p)
    T, L = sets["T"], sets["L"]
    pol = XCSFPolicy.load(args.policy)
    n, k = args.samples, args.iterations
    print(f"policy: {pol.n_classifiers} classifiers, D = {pol.get_param_vector().size}")
    targets = np.tile(T, (n + 1, 1))
    rollout(p, pol, T[:4])                                     # warm-up (numba kernels)
    cem = CEMSettings(n_samples=n, sigma2_init=0.001)

    def baseline():
        t0 = time.perf_counter()
        rollout(p, pol, targets)
        return time.perf_counter() - t0

    def per_iteration(method, tg, iterations=k, **kw):
        tune(pol, method, tg, np.random.default_rng(0), iterations=1, cem=cem, **kw)   # warm-up
        t0 = time.perf_counter()
        _, sr = tune(pol, method, tg, np.random.default_rng(0), iterations=iterations, cem=cem, **kw)
        return (time.perf_counter() - t0) / iterations, sr.total_episodes / iterations

    bases, gs = [], []
    for r in range(max(1, args.repeat)):
        bases.append(baseline())
        g, g_eps = per_iteration("gceps", T)
        gs.append(g)
        if args.repeat > 1:
            print(f"  measurement {r + 1}: baseline {bases[-1]:.3f} s, GCEPS {g:.3f} s "
                  f"({g / bases[-1]:.2f} x)", flush=True)
    base, g = min(bases), min(gs)
    # The same GCEPS iterations on every CPU the process was given (rollouts on threads, see
    # ceps_tuner.tuning.batched_rollouts): what `tune` and `reproduce` run by default.
    g_all = None
    if len(cpus) > 1 and _common.unpin(cpus):
        g_all = min(per_iteration("gceps", T, threads=len(cpus))[0] for _ in range(max(1, args.repeat)))
        _common.pin_one_core()
    lb, lb_eps = per_iteration("lceps", sets["B"][None])
    ls, ls_eps = per_iteration("lceps", sets["B"][None], weighting="share", reference_targets=L)
    lp, lp_eps = per_iteration("lceps", sets["B"][None], weighting="protected", reference_targets=L)
    # a sweep's first 30 targets (on some the mean policy's episode matches nothing: 1 episode each)
    lt, lt_eps = per_iteration("lceps", T, iterations=30)
    rows = [("baseline: 9,494 episodes, one shared theta", base, len(targets), 1.0),
            ("GCEPS iteration over T (N + 1 thetas x 94)", g, g_eps, g / base),
            *([(f"GCEPS iteration over T, {len(cpus)} threads on {len(cpus)} CPUs", g_all, g_eps,
                g_all / base)] if g_all is not None else []),
            ("LCEPS iteration on B, binary", lb, lb_eps, lb / base),
            ("LCEPS iteration on B, share (+ 50 L episodes)", ls, ls_eps, ls / base),
            ("LCEPS iteration on B, protected (+ 50 L episodes)", lp, lp_eps, lp / base),
            ("LCEPS iteration sweeping T, binary (30 iterations)", lt, lt_eps, lt / base)]
    print(_common.table([(name, f"{t:.3f}", f"{eps:.0f}", f"{eps / t:.0f}", f"{r:.2f}")
                         for name, t, eps, r in rows],
                        ["per iteration", "s", "episodes", "episodes/s", "x baseline"]))
    print(f"\ngoal: <= 10 s per GCEPS iteration at N = 100 over T on one core: "
          f"{'met' if g <= 10 else 'NOT met'} ({g:.2f} s)")
    print(f"machine-independent form (the goal's machine: baseline 8.1 s, so <= 1.23 x baseline): "
          f"{'met' if g / base <= 10 / 8.1 else 'NOT met'} ({g / base:.2f} x baseline {base:.2f} s)")
    print(f"budget goal: experiment 3 (100 GCEPS iterations) in <= 5 min: "
          f"{'met' if 100 * g <= 300 else 'NOT met'} on one core ({100 * g / 60:.1f} min)"
          + ("" if g_all is None else f"; {'met' if 100 * g_all <= 300 else 'NOT met'} on {len(cpus)} "
                                      f"CPUs ({100 * g_all / 60:.1f} min, {g / g_all:.2f}x one core)"))
    print("wall time of the paper's budgets at these rates (the paper ran 230 min of tuning):")
    print(_common.table([("GCEPS, 100 iterations over T", f"{100 * g / 60:.1f}"),
                         *([(f"GCEPS, 100 iterations over T, {len(cpus)} CPUs", f"{100 * g_all / 60:.1f}")]
                           if g_all is not None else []),
                         ("LCEPS, one sweep of T (94 iterations)", f"{94 * lt / 60:.1f}"),
                         ("LCEPS on B, 1,000 iterations (binary)", f"{1000 * lb / 60:.1f}"),
                         ("LCEPS, the GCEPS-100 episode budget (9,306 iterations)", f"{9306 * lt / 60:.1f}")],
                        ["budget", "minutes"]))


if __name__ == "__main__":
    main()
