#!/usr/bin/env python3
"""CEPS updater overhead: wall time per iteration (ask + tell) at N = 100, D = 21,000, no rollouts.

Every search runs with a trivially cheap evaluate (O(S M) arithmetic), so what is timed is the tuner's
own work: sampling, batching, elite selection, the update and the bookkeeping. Baseline, measured in
the same run: drawing the N x D standard normals alone (the least any sampler of this size does).
Reference for scale: one reaching episode of 200 control steps at 20-50 us per XCSF prediction (the
design notes' measurement of the xcsf peer) costs 4-10 ms, i.e. 0.4-1 s for the N episodes of one
LCEPS iteration on one target.
Run: python benchmarks/bench_ceps_core.py [--samples N] [--dim D] [--targets M] [--repeats R]
"""

import argparse
import time

import _common
import numpy as np

from ceps_tuner import CEM, GCEPS, LCEPS, CEMSettings, SearchSettings


def median_time(fn, repeats):
    """Median wall time (s) of fn() over repeats calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def cheap_evaluate(thetas, targets):
    """(S, M) costs from one column of theta: O(S M), negligible next to the updater."""
    return thetas[:, :1] + targets[:, 0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100, help="N")
    ap.add_argument("--dim", type=int, default=21_000, help="D = n_classifiers * 6 * 7")
    ap.add_argument("--targets", type=int, default=8, help="M for GCEPS")
    ap.add_argument("--repeats", type=int, default=30, help="timed iterations per row")
    args = ap.parse_args()
    n, dim, r = args.samples, args.dim, args.repeats
    print(f"bench_ceps_core: {_common.pin_one_core()}, N = {n}, D = {dim}, M = {args.targets}")
    settings = CEMSettings(n_samples=n)
    rng = np.random.default_rng(0)
    theta0 = rng.normal(0.0, 0.1, size=dim)
    targets = rng.uniform(-0.3, 0.3, size=(args.targets, 2))

    base = median_time(lambda: rng.standard_normal((n, dim)), r)

    cem = CEM(theta0, settings)
    x = cem.ask(rng)
    costs = rng.normal(size=n)
    ask = median_time(lambda: cem.ask(rng), r)
    tell = median_time(lambda: cem.tell(x, costs), r)
    w10 = np.zeros(dim)
    w10[: dim // 10] = 1.0
    ask10 = median_time(lambda: cem.ask(rng, w10), r)
    tell10 = median_time(lambda: cem.tell(x, costs, w10), r)

    def run_gceps():
        GCEPS(theta0, targets, settings, SearchSettings(max_iterations=r)).run(
            cheap_evaluate, np.random.default_rng(1))

    def run_lceps(w):
        LCEPS(theta0, targets, settings, SearchSettings(max_iterations=r)).run(
            cheap_evaluate, lambda theta, target: w, np.random.default_rng(1))

    gceps = median_time(run_gceps, 3) / r
    lceps = median_time(lambda: run_lceps(np.ones(dim)), 3) / r
    lceps10 = median_time(lambda: run_lceps(w10), 3) / r

    rows = [
        ("baseline: N x D normals", base),
        ("CEM ask", ask), ("CEM tell", tell), ("CEM ask + tell", ask + tell),
        ("CEM ask + tell, w > 0 on 10 %", ask10 + tell10),
        ("GCEPS iteration (M targets, + mean row)", gceps),
        ("LCEPS iteration, w = 1", lceps),
        ("LCEPS iteration, w > 0 on 10 %", lceps10),
    ]
    print(_common.table([(name, f"{t * 1e3:.2f}", f"{t / base:.2f}", f"{t / n * 1e6:.0f}")
                         for name, t in rows],
                        ["per iteration", "ms", "x baseline", "us per sample"]))
    episode = 200 * 20e-6  # s: 200 control steps at the fastest measured XCSF prediction
    print(f"\nLCEPS overhead per iteration {lceps * 1e3:.1f} ms against >= {n * episode:.2f} s of "
          f"rollouts for its N = {n} episodes: {lceps / (n * episode) * 100:.1f} % at most.")


if __name__ == "__main__":
    main()
