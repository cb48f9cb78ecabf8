"""Speed and accuracy of the XCSF learner core, against the `xcsf` C library when installed.

Runs on one core (BLAS limited to one thread; the C library with omp_num_threads=1), n = m = 6,
population 500, on a smooth map [-1, 1]^6 -> R^6. Prints CPU time per learning iteration, per
single-state prediction, per state of a batched prediction (B = 1000) and of predict_with_params
(B = 1000 states over S = 100 parameter vectors), and held-out errors, with ratios to the C
library run in the same process. Not a test.

    python benchmarks/bench_xcsf_core.py [--iterations 100000] [--seed 0]
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from xcsf_policy.xcsf import XCSF, XCSFParams  # noqa: E402

N_IN = N_OUT = 6


def target(X):
    """Smooth map [-1, 1]^6 -> R^6 (X (B, 6) -> (B, 6))."""
    return np.stack([np.sin(2.0 * X[:, 0] + X[:, 1]), np.cos(X[:, 2] * X[:, 3]),
                     X[:, 4] ** 2 - X[:, 5], np.tanh(X.sum(axis=1)), X[:, 0] * X[:, 5],
                     np.sin(X[:, 1] - X[:, 3]) * X[:, 2]], axis=1)


def cpu_per_call(fn, calls, repeats=5):
    """CPU seconds per call of fn(): best of repeats blocks of calls (after a warm-up call)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - start) / calls)
    return best


def rmse(P, Y):
    return float(np.sqrt(np.mean((P - Y) ** 2)))


def bench_ours(params, X, Y, Xt, Yt, iterations, seed, label):
    """Figures of our learner with params; returns a dict of them."""
    warm = XCSF(params, N_IN, N_OUT, np.random.default_rng(seed))
    warm.fit(X, Y, 1000)  # compiles (or loads) the kernels
    warm.predict(Xt[:1])
    warm.predict(Xt)
    model = XCSF(params, N_IN, N_OUT, np.random.default_rng(seed))
    start = time.process_time()
    model.fit(X, Y, iterations)
    learn = (time.process_time() - start) / iterations
    single = cpu_per_call(lambda: model.predict(Xt[7]), 1000)
    batch = cpu_per_call(lambda: model.predict(Xt[:1000]), 10) / 1000
    rng = np.random.default_rng(seed + 1)
    theta = model.get_param_vector()
    thetas = theta[None] + rng.normal(0.0, 0.05, (100, theta.size))
    index = np.repeat(np.arange(100), 10)
    with_params = cpu_per_call(lambda: model.predict_with_params(Xt[:1000], thetas, index),
                               10) / 1000
    matched = model.match(Xt[:1000]).sum(axis=1).mean()
    return {"label": label, "learn": learn, "single": single, "batch": batch,
            "with_params": with_params, "rmse": rmse(model.predict(Xt), Yt),
            "train_rmse": rmse(model.predict(X[:2000]), Y[:2000]), "n_active": model.n_active,
            "matched": matched}


def bench_c_library(X, Y, Xt, Yt, iterations, seed, beta):
    """The same figures for the `xcsf` C library (axis-aligned ellipsoids, RLS), or None."""
    try:
        import xcsf
    except ImportError:
        return None
    model = xcsf.XCS(
        x_dim=N_IN, y_dim=N_OUT, n_actions=1, omp_num_threads=1, random_state=seed,
        pop_size=500, max_trials=iterations, perf_trials=iterations, loss_func="mae", e0=0.01,
        alpha=1.0, beta=beta, nu=5, delta=0.1, theta_del=20, init_fitness=0.01,
        set_subsumption=False,
        ea={"select_type": "tournament", "select_size": 0.4, "theta_ea": 50, "lambda": 2,
            "p_crossover": 0.8, "err_reduc": 1.0, "fit_reduc": 0.1, "subsumption": False,
            "pred_reset": False},
        condition={"type": "hyperellipsoid",
                   "args": {"min": -1.0, "max": 1.0, "spread_min": 0.1, "eta": 0}},
        prediction={"type": "rls_linear", "args": {"x0": 1, "scale_factor": 1000, "lambda": 1}})
    start = time.process_time()
    model.fit(X, Y, verbose=False)
    learn = (time.process_time() - start) / iterations
    x1 = np.ascontiguousarray(Xt[7:8])
    single = cpu_per_call(lambda: model.predict(x1), 1000)
    batch = cpu_per_call(lambda: model.predict(Xt[:1000]), 10) / 1000
    return {"label": f"xcsf C library (beta {beta})", "learn": learn, "single": single,
            "batch": batch, "with_params": float("nan"), "rmse": rmse(model.predict(Xt), Yt),
            "train_rmse": rmse(model.predict(X[:2000]), Y[:2000]),
            "n_active": model.pset_size(), "matched": float("nan")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    X = rng.uniform(-1.0, 1.0, (5000, N_IN))
    Xt = rng.uniform(-1.0, 1.0, (2000, N_IN))
    Y, Yt = target(X), target(Xt)
    print(f"n = m = 6, population 500, {args.iterations} iterations, 5000 training samples, "
          f"2000 held out; held-out target std {Yt.std():.4f}; CPU time, one core")
    rows = [bench_ours(XCSFParams(), X, Y, Xt, Yt, args.iterations, args.seed, "ours (default)"),
            bench_ours(XCSFParams(condition="axis"), X, Y, Xt, Yt, args.iterations, args.seed,
                       "ours (axis-aligned)"),
            bench_ours(XCSFParams.paper(), X, Y, Xt, Yt, args.iterations, args.seed,
                       "ours (paper: beta 1)"),
            bench_ours(XCSFParams(error_timing="after", mutation_centre_step=1.0), X, Y, Xt, Yt,
                       args.iterations, args.seed, "ours (error after update)")]
    base = bench_c_library(X, Y, Xt, Yt, args.iterations, args.seed, 0.1)
    if base is not None:
        rows += [base, bench_c_library(X, Y, Xt, Yt, args.iterations, args.seed, 1.0)]
    else:
        print("(xcsf C library not installed: `pip install xcsf` for the baseline)")
    header = (f"{'':28s} {'learn us/it':>11s} {'single us':>9s} {'batch us/st':>11s} "
              f"{'params us/st':>12s} {'held-out':>9s} {'train':>7s} {'na':>4s} {'|M|':>5s}")
    print(header)
    for r in rows:
        print(f"{r['label']:28s} {r['learn'] * 1e6:11.2f} {r['single'] * 1e6:9.2f} "
              f"{r['batch'] * 1e6:11.3f} {r['with_params'] * 1e6:12.3f} {r['rmse']:9.4f} "
              f"{r['train_rmse']:7.4f} {r['n_active']:4d} {r['matched']:5.1f}")
    if base is not None:
        ours = rows[0]
        print(f"ratio ours/C library: learning {ours['learn'] / base['learn']:.2f}, single "
              f"prediction {ours['single'] / base['single']:.2f}, batched prediction "
              f"{ours['batch'] / base['batch']:.2f}, held-out rmse "
              f"{ours['rmse'] / base['rmse']:.2f}")


if __name__ == "__main__":
    main()
