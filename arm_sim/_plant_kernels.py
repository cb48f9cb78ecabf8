"""Compiled inner loop of :func:`arm_sim.plant.control_step` under the linear muscle law.

The loop is _control_step_single's scalar arithmetic, expression for expression: linear_substeps
for one arm (the planner's compiled step, nops_planner._kernels.step, calls it too), and
linear_control_steps over the rows of a batch in one compiled call (numpy evaluates the same loop
as a few dozen full-batch operations per substep, each a pass over memory).
"""

import math

from numba import njit


@njit(cache=True, nogil=True, inline='always')
def linear_substeps(q1, q2, w1, w2, t1, t2, k1, k2, k3, b11, b12, b21, b22, dt, lo1, lo2, hi1,
                    hi2, substeps):
    """(q1, q2, w1, w2) after `substeps` semi-implicit Euler steps under the constant joint torques
    (t1, t2), with the joint stops (clamp, zero that velocity)."""
    for _ in range(substeps):
        c2 = math.cos(q2)
        s2 = math.sin(q2)
        ks = k2 * s2
        r1 = t1 + ks * w2 * (2.0 * w1 + w2) - b11 * w1 - b12 * w2
        r2 = t2 - ks * w1 * w1 - b21 * w1 - b22 * w2
        m11 = k1 + 2.0 * k2 * c2
        m12 = k3 + k2 * c2
        inv_det = dt / (m11 * k3 - m12 * m12)
        w1 = w1 + (k3 * r1 - m12 * r2) * inv_det
        w2 = w2 + (m11 * r2 - m12 * r1) * inv_det
        q1 = q1 + dt * w1
        q2 = q2 + dt * w2
        if q1 < lo1 or q1 > hi1:
            q1 = min(max(q1, lo1), hi1)
            w1 = 0.0
        if q2 < lo2 or q2 > hi2:
            q2 = min(max(q2, lo2), hi2)
            w2 = 0.0
    return q1, q2, w1, w2


@njit(cache=True, nogil=True)
def linear_control_steps(q, qd, tau, k1, k2, k3, b11, b12, b21, b22, dt, lo1, lo2, hi1, hi2,
                         substeps, q_out, qd_out):
    """q_out, qd_out (B, 2): linear_substeps of each row of q, qd (B, 2) under its torques tau (B, 2)."""
    for b in range(q.shape[0]):
        q1, q2, w1, w2 = linear_substeps(q[b, 0], q[b, 1], qd[b, 0], qd[b, 1], tau[b, 0], tau[b, 1],
                                         k1, k2, k3, b11, b12, b21, b22, dt, lo1, lo2, hi1, hi2,
                                         substeps)
        q_out[b, 0] = q1
        q_out[b, 1] = q2
        qd_out[b, 0] = w1
        qd_out[b, 1] = w2
