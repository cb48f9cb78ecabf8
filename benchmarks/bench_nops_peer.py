"""Peer benchmark of the NOPS inner problem: CasADi + IPOPT (optional extra, `pip install casadi`).

The fixed-duration open-loop problem (same plant, cost, terminal rest at the target, joint ranges) on
A, B, the L centre and five T edge targets, at our duration search's N*: ours (compiled backend,
solve_fixed_duration, cold) against CasADi's Opti with direct multiple shooting over the 10 ms control
steps (the five 2 ms semi-implicit Euler substeps inside each, no stops: the joint ranges are bounds
on the shooting states), IPOPT, exact terminal rest. Printed per target: time per solve (median of
--repeat) and the discounted effort E (s) of both, and J_plan = alpha E - beta gamma^(N-1).
Ours is timed after one warm-up call (numba compiled and cached).

Run from the repository root:  python benchmarks/bench_nops_peer.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402,F401

import numpy as np  # noqa: E402

from arm_sim import ArmParams, inverse_kinematics, make_target_sets, start_state  # noqa: E402
from nops_planner import NOPSSettings, optimal_duration, solve_fixed_duration  # noqa: E402
from nops_planner.arm_model import pack_state  # noqa: E402


def casadi_solve(p: ArmParams, x0: np.ndarray, q_target: np.ndarray, N: int):
    """(effort E, seconds) of the problem solved by CasADi/IPOPT multiple shooting."""
    import casadi as ca
    k1, k2, k3 = p.inertia_constants
    (b11, b12), (b21, b22) = p.damping
    G = p.torque_map
    dt = p.dt

    def control_step(x, u):
        tau = ca.mtimes(G.T, u)
        q1, q2, w1, w2 = x[0], x[1], x[2], x[3]
        for _ in range(p.substeps):
            ks, kc = k2 * ca.sin(q2), k2 * ca.cos(q2)
            r1 = tau[0] + ks * w2 * (2 * w1 + w2) - b11 * w1 - b12 * w2
            r2 = tau[1] - ks * w1 * w1 - b21 * w1 - b22 * w2
            m11, m12 = k1 + 2 * kc, k3 + kc
            det = m11 * k3 - m12 * m12
            w1 = w1 + dt * (k3 * r1 - m12 * r2) / det
            w2 = w2 + dt * (m11 * r2 - m12 * r1) / det
            q1 = q1 + dt * w1
            q2 = q2 + dt * w2
        return ca.vertcat(q1, q2, w1, w2)

    opti = ca.Opti()
    X = opti.variable(4, N + 1)
    U = opti.variable(6, N)
    disc = p.gamma ** np.arange(N) * p.dt_control
    opti.minimize(sum(disc[k] * ca.sumsqr(U[:, k]) for k in range(N)))
    opti.subject_to(X[:, 0] == x0)
    for k in range(N):
        opti.subject_to(X[:, k + 1] == control_step(X[:, k], U[:, k]))
    opti.subject_to(opti.bounded(0, U, 1))
    opti.subject_to(opti.bounded(p.q_min[0], X[0, :], p.q_max[0]))
    opti.subject_to(opti.bounded(p.q_min[1], X[1, :], p.q_max[1]))
    opti.subject_to(X[:, N] == np.r_[q_target, 0.0, 0.0])
    opti.set_initial(U, 0.0)
    opti.set_initial(X, np.repeat(x0[:, None], N + 1, axis=1))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 3000})
    t0 = time.perf_counter()
    sol = opti.solve()
    elapsed = time.perf_counter() - t0
    u = np.asarray(sol.value(U)).T
    return float(np.sum(disc * np.sum(u * u, axis=1))), elapsed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    try:
        import casadi  # noqa: F401
    except ImportError:
        print("casadi is not installed (pip install casadi): nothing to compare")
        return 1
    p = ArmParams()
    sets = make_target_sets(p)
    x0 = pack_state(p, start_state(p))[0]
    T = sets["T"]
    edge = T[np.argsort(-np.linalg.norm(T - np.array([0.30, 0.50]), axis=1))[:5]]
    targets = [("A", sets["A"]), ("B", sets["B"]), ("L centre", np.array([0.0, 0.44]))]
    targets += [(f"T edge {i}", t) for i, t in enumerate(edge)]
    settings = NOPSSettings()
    solve_fixed_duration(p, x0, sets["A"], [25], settings)
    print(f"{'target':>10} {'x':>7} {'y':>6} {'N':>4} | {'ours s':>8} {'E ours':>11} | "
          f"{'ipopt s':>8} {'E ipopt':>11} | {'J_plan ours':>11} {'J_plan ipopt':>12}")
    for name, t in targets:
        N = optimal_duration(p, t, None, settings).n_steps
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            ours = solve_fixed_duration(p, x0, t, [N], settings)[0]
            times.append(time.perf_counter() - t0)
        q = inverse_kinematics(p, t[None])[0]
        peer = [casadi_solve(p, x0, q, N) for _ in range(args.repeat)]
        E_peer = peer[0][0]
        reward = p.beta * p.gamma ** (N - 1)
        print(f"{name:>10} {t[0]:7.3f} {t[1]:6.3f} {N:4d} | {np.median(times):8.4f} {ours.effort:11.4e} | "
              f"{np.median([s for _, s in peer]):8.4f} {E_peer:11.4e} | "
              f"{p.alpha * ours.effort - reward:11.6f} {p.alpha * E_peer - reward:12.6f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
