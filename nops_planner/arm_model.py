"""The arm's discrete dynamics x_{k+1} = f(x_k, u_k) for the planner, and its Jacobians.

Notation (leading batch axis B):
    x  (B, n)   planner state: (q1, q2, qd1, qd2) under the linear muscle law (n = 4), and
                (q1, q2, qd1, qd2, a_1..a_6) under the hill law (n = 10); rad, rad/s, activations
    u  (B, 6)   muscle commands in [0, 1]
    f           arm_sim.plant.control_step: u held for params.substeps semi-implicit Euler steps of
                params.dt (10 ms in all), joint stops applied after each step
    f_x (B, n, n), f_u (B, n, 6)   Jacobians of f, returned as ilqr.Linearization(fx, fu)
Under the linear law the torque tau = u G (G = params.torque_map, (6, 2)) is constant over the control
period, so f_u = (d x_{k+1} / d tau) G' and both Jacobians follow exactly from chaining the Jacobians of
the substeps (:func:`linearize_analytic`).  :func:`linearize_fd` gives batched central differences of
control_step for either law, all perturbations of all rows in one control_step call.
"""

from __future__ import annotations

import numpy as np

from arm_sim.params import ArmParams
from arm_sim.plant import PlantState, control_step

from .ilqr import Linearization


def state_size(params: ArmParams) -> int:
    """n: 4 for the linear muscle law, 10 for the hill law (activations are state)."""
    return 4 if params.muscle_law == "linear" else 10


def pack_state(params: ArmParams, state: PlantState) -> np.ndarray:
    """The planner state x (B, n) of a PlantState."""
    parts = [state.q, state.qd] + ([] if params.muscle_law == "linear" else [state.a])
    return np.concatenate([np.asarray(p, dtype=float) for p in parts], axis=1)


def unpack_state(params: ArmParams, x: np.ndarray) -> PlantState:
    """The PlantState of planner states x (B, n) (zero activations under the linear law)."""
    x = np.asarray(x, dtype=float)
    a = np.zeros((x.shape[0], 6)) if params.muscle_law == "linear" else x[:, 4:10].copy()
    return PlantState(x[:, 0:2].copy(), x[:, 2:4].copy(), a)


#: Batches up to this size are stepped one row at a time: control_step's scalar path for one arm is
#: faster than its vectorised loop for a few arms (numpy's per-call overhead dominates).
ROW_LOOP_MAX = 8


def step(params: ArmParams, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """x_{k+1} (B, n) = control_step of x (B, n) under u (B, 6)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if params.muscle_law == "linear" and 1 < x.shape[0] <= ROW_LOOP_MAX:
        out = np.empty_like(x)
        zeros = np.zeros((1, 6))
        for i in range(x.shape[0]):
            s = control_step(params, PlantState(x[i:i + 1, 0:2], x[i:i + 1, 2:4], zeros), u[i:i + 1])
            out[i, 0:2], out[i, 2:4] = s.q[0], s.qd[0]
        return out
    s = control_step(params, unpack_state(params, x), u)
    return pack_state(params, s)


def linearize_analytic(params: ArmParams, x: np.ndarray, u: np.ndarray) -> Linearization:
    """Exact Jacobians fx (B, 4, 4) and fu (B, 4, 6) of control_step under the linear muscle law.

    Each substep maps (q, qd) with constant tau to qd' = qd + dt qdd(q, qd, tau), q' = q + dt qd'; its
    Jacobian is built from qdd = M^-1 r, r = tau - C - B qd, d qdd = M^-1 (dr - dM qdd).  A joint that
    hits its stop has its angle and velocity rows zeroed (both become constants).
    """
    if params.muscle_law != "linear":
        raise ValueError("linearize_analytic needs the linear muscle law; use linearize_fd")
    x = np.asarray(x, dtype=float)
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    B = x.shape[0]
    k1, k2, k3 = params.inertia_constants
    (b11, b12), (b21, b22) = params.damping
    (lo1, lo2), (hi1, hi2) = params.q_min, params.q_max
    dt = params.dt
    tau = u @ params.torque_map
    t1, t2 = tau[:, 0], tau[:, 1]
    q1, q2, w1, w2 = (x[:, i].copy() for i in range(4))
    # Jacobian of the current substate (q1, q2, w1, w2) with respect to (x_k, tau): (B, 4, 6).
    jac = np.zeros((B, 4, 6))
    jac[:, 0, 0] = jac[:, 1, 1] = jac[:, 2, 2] = jac[:, 3, 3] = 1.0
    local = np.zeros((B, 4, 4))
    for _ in range(params.substeps):
        c2, s2 = np.cos(q2), np.sin(q2)
        ks, kc = k2 * s2, k2 * c2
        r1 = t1 + ks * w2 * (2.0 * w1 + w2) - b11 * w1 - b12 * w2
        r2 = t2 - ks * w1 * w1 - b21 * w1 - b22 * w2
        m11 = k1 + 2.0 * kc
        m12 = k3 + kc
        det = m11 * k3 - m12 * m12
        i11, i12, i22 = k3 / det, -m12 / det, m11 / det      # M^-1
        a1 = i11 * r1 + i12 * r2
        a2 = i12 * r1 + i22 * r2
        # dr/dqd and the right-hand side of d qdd / d q2 = M^-1 (dr/dq2 - dM/dq2 qdd).
        r1w1 = 2.0 * ks * w2 - b11
        r1w2 = 2.0 * ks * (w1 + w2) - b12
        r2w1 = -2.0 * ks * w1 - b21
        r2w2 = -b22
        e1 = kc * w2 * (2.0 * w1 + w2) + 2.0 * ks * a1 + ks * a2
        e2 = -kc * w1 * w1 + ks * a1
        # Velocity rows: d qd' = dt d qdd + d qd.
        dq2_1 = dt * (i11 * e1 + i12 * e2)
        dq2_2 = dt * (i12 * e1 + i22 * e2)
        dw11 = 1.0 + dt * (i11 * r1w1 + i12 * r2w1)
        dw12 = dt * (i11 * r1w2 + i12 * r2w2)
        dw21 = dt * (i12 * r1w1 + i22 * r2w1)
        dw22 = 1.0 + dt * (i12 * r1w2 + i22 * r2w2)
        dt11, dt12, dt22 = dt * i11, dt * i12, dt * i22
        w1 = w1 + dt * a1
        w2 = w2 + dt * a2
        q1 = q1 + dt * w1
        q2 = q2 + dt * w2
        # local (B, 4, 4): d(q1', q2', w1', w2') / d(q1, q2, w1, w2); torque columns separately.
        local[:, 2, 0] = 0.0
        local[:, 2, 1] = dq2_1
        local[:, 2, 2] = dw11
        local[:, 2, 3] = dw12
        local[:, 3, 0] = 0.0
        local[:, 3, 1] = dq2_2
        local[:, 3, 2] = dw21
        local[:, 3, 3] = dw22
        local[:, 0] = dt * local[:, 2]
        local[:, 1] = dt * local[:, 3]
        local[:, 0, 0] += 1.0
        local[:, 1, 1] += 1.0
        ltau = np.empty((B, 4, 2))
        ltau[:, 2, 0], ltau[:, 2, 1] = dt11, dt12
        ltau[:, 3, 0], ltau[:, 3, 1] = dt12, dt22
        ltau[:, 0] = dt * ltau[:, 2]
        ltau[:, 1] = dt * ltau[:, 3]
        hit1 = (q1 < lo1) | (q1 > hi1)
        hit2 = (q2 < lo2) | (q2 > hi2)
        if hit1.any() or hit2.any():
            q1, q2 = np.clip(q1, lo1, hi1), np.clip(q2, lo2, hi2)
            w1, w2 = np.where(hit1, 0.0, w1), np.where(hit2, 0.0, w2)
            keep = np.stack([~hit1, ~hit2, ~hit1, ~hit2], axis=1)[:, :, None]
            local = np.where(keep, local, 0.0)
            ltau = np.where(keep, ltau, 0.0)
        new = local @ jac
        new[:, :, 4:] += ltau
        jac = new
    return Linearization(fx=jac[:, :, :4].copy(), fu=jac[:, :, 4:] @ params.torque_map.T)


def linearize_fd(params: ArmParams, x: np.ndarray, u: np.ndarray, eps: float = 1e-6) -> Linearization:
    """Central-difference Jacobians fx (B, n, n), fu (B, n, 6) of control_step, for either muscle law.

    All 2 (n + 6) perturbations of all B rows go through one batched control_step call.  A command
    perturbation is centred at clip(u, eps, 1 - eps) so both sides stay inside [0, 1].
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    B, n = x.shape
    m = u.shape[1]
    d = n + m
    uc = np.clip(u, eps, 1.0 - eps)
    z = np.concatenate([x, uc], axis=1)                       # (B, d)
    pert = np.concatenate([np.eye(d), -np.eye(d)], axis=0) * eps   # (2d, d)
    zz = (z[:, None, :] + pert[None, :, :]).reshape(-1, d)
    # State perturbations use the unshifted command.
    state_rows = np.tile(np.arange(2 * d) % d < n, B)
    zz[state_rows, n:] = np.repeat(u, 2 * d, axis=0)[state_rows]
    out = step(params, zz[:, :n], zz[:, n:]).reshape(B, 2 * d, n)
    jac = (out[:, :d] - out[:, d:]) / (2.0 * eps)             # (B, d, n): row = input perturbed
    jac = jac.swapaxes(1, 2)                                  # (B, n, d)
    return Linearization(fx=jac[:, :, :n].copy(), fu=jac[:, :, n:].copy())
