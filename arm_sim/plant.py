"""Batched dynamics of the planar 2-joint, 6-muscle arm.

Notation (shapes carry a leading batch axis B; a batch of one is B = 1):
    q   (B, 2)  joint angles (rad): q1 shoulder from +x, q2 elbow relative to the upper arm (> 0 flexion)
    qd  (B, 2)  joint velocities (rad/s)
    u   (B, 6)  muscle commands in [0, 1], clipped before use, order = params.MUSCLE_NAMES
    a   (B, 6)  muscle activations; the linear law has no muscle state and stores a = u
    xy  (B, 2)  hand position (m)
Rigid body:  M(q) qdd + C(q, qd) + B qd = tau, with
    M = [[k1 + 2 k2 cos q2, k3 + k2 cos q2], [k3 + k2 cos q2, k3]],
    C = k2 sin q2 (-qd2 (2 qd1 + qd2), qd1^2).
Linear law: tau = A diag(F_max) u.  Hill law (Li & Todorov 2004): tau = A T(a, l, v) with first-order
activation dynamics.  Integration: semi-implicit Euler at params.dt, qd += dt qdd then q += dt qd, then
the joint stops clamp the angle and zero that joint's velocity.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .params import ArmParams


class PlantState(NamedTuple):
    """Batched plant state: q (B, 2), qd (B, 2), a (B, 6)."""

    q: np.ndarray
    qd: np.ndarray
    a: np.ndarray

    @property
    def batch(self) -> int:
        return self.q.shape[0]

    def take(self, rows) -> "PlantState":
        """The sub-batch at ``rows`` (an index array or a boolean mask)."""
        if isinstance(rows, np.ndarray):
            # np.take: a few times faster than fancy or boolean indexing of (B, 2) and (B, 6) rows.
            idx = np.flatnonzero(rows) if rows.dtype == bool else rows
            return PlantState(*(np.take(x, idx, axis=0) for x in self))
        return PlantState(self.q[rows], self.qd[rows], self.a[rows])

    def copy(self) -> "PlantState":
        return PlantState(self.q.copy(), self.qd.copy(), self.a.copy())


# ---------------------------------------------------------------------------------------------------
# Kinematics
# ---------------------------------------------------------------------------------------------------
def hand_position(p: ArmParams, q: np.ndarray) -> np.ndarray:
    """Hand position (B, 2) in m from joint angles q (B, 2)."""
    return np.stack(hand_xy(p, q), axis=-1)


def hand_xy(p: ArmParams, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """hand_position as two columns (x (B,), y (B,)), for callers that work column by column."""
    q = np.asarray(q, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return p.l1 * np.cos(q1) + p.l2 * np.cos(q12), p.l1 * np.sin(q1) + p.l2 * np.sin(q12)


def elbow_position(p: ArmParams, q: np.ndarray) -> np.ndarray:
    """Elbow position (B, 2) in m."""
    q = np.asarray(q, dtype=float)
    return np.stack([p.l1 * np.cos(q[..., 0]), p.l1 * np.sin(q[..., 0])], axis=-1)


def jacobian(p: ArmParams, q: np.ndarray) -> np.ndarray:
    """Hand Jacobian d(xy)/dq, shape (B, 2, 2)."""
    q = np.asarray(q, dtype=float)
    s1, c1 = np.sin(q[..., 0]), np.cos(q[..., 0])
    s12, c12 = np.sin(q[..., 0] + q[..., 1]), np.cos(q[..., 0] + q[..., 1])
    jac = np.empty(q.shape[:-1] + (2, 2))
    jac[..., 0, 0] = -p.l1 * s1 - p.l2 * s12
    jac[..., 0, 1] = -p.l2 * s12
    jac[..., 1, 0] = p.l1 * c1 + p.l2 * c12
    jac[..., 1, 1] = p.l2 * c12
    return jac


def hand_velocity(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Hand velocity J(q) qd, shape (B, 2) in m/s."""
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    w1, w12 = qd[..., 0], qd[..., 0] + qd[..., 1]
    return np.stack([-p.l1 * np.sin(q1) * w1 - p.l2 * np.sin(q12) * w12,
                     p.l1 * np.cos(q1) * w1 + p.l2 * np.cos(q12) * w12], axis=-1)


def hand_kinematics(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, ...]:
    """(x, y, vx, vy), each (B,): hand_position and hand_velocity, bit for bit, from one evaluation
    of the sines and cosines (they dominate the cost of the goal test)."""
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    w1, w12 = qd[..., 0], qd[..., 0] + qd[..., 1]
    c1, s1, c12, s12 = np.cos(q1), np.sin(q1), np.cos(q12), np.sin(q12)
    return (p.l1 * c1 + p.l2 * c12, p.l1 * s1 + p.l2 * s12,
            -p.l1 * s1 * w1 - p.l2 * s12 * w12, p.l1 * c1 * w1 + p.l2 * c12 * w12)


def hand_kinematics_single(p: ArmParams, q1: float, q2: float, w1: float, w2: float
                           ) -> tuple[float, float, float, float]:
    """hand_kinematics of one arm in scalar arithmetic, (x, y, vx, vy) as floats: the same expressions
    in the same order, with math's cosine and sine (numpy's per-call overhead dominates at B = 1: ~3
    vs ~25 us; the tests check the two agree)."""
    q12, w12 = q1 + q2, w1 + w2
    c1, s1, c12, s12 = math.cos(q1), math.sin(q1), math.cos(q12), math.sin(q12)
    return (p.l1 * c1 + p.l2 * c12, p.l1 * s1 + p.l2 * s12,
            -p.l1 * s1 * w1 - p.l2 * s12 * w12, p.l1 * c1 * w1 + p.l2 * c12 * w12)


def _ik_angles(p: ArmParams, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elbow-flexed IK without checks: (q1 wrapped to [-pi, pi), q2, cos q2 before clipping)."""
    x, y = xy[..., 0], xy[..., 1]
    c2 = (x * x + y * y - p.l1 ** 2 - p.l2 ** 2) / (2.0 * p.l1 * p.l2)
    q2 = np.arccos(np.clip(c2, -1.0, 1.0))
    q1 = np.arctan2(y, x) - np.arctan2(p.l2 * np.sin(q2), p.l1 + p.l2 * np.cos(q2))
    q1 = (q1 + math.pi) % (2.0 * math.pi) - math.pi
    return q1, q2, c2


def reachable(p: ArmParams, xy: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """True where a hand position lies in the reachable workspace (the joint ranges' image).

    xy: (B, 2) or (2,) in m.  Returns a bool array of shape (B,) or ().
    """
    xy = np.asarray(xy, dtype=float)
    finite = np.all(np.isfinite(xy), axis=-1)
    safe = np.where(finite[..., None], xy, 0.0)
    q1, q2, c2 = _ik_angles(p, safe)
    inside = (c2 <= 1.0 + tol) & (c2 >= -1.0 - tol)
    inside &= (q1 >= p.q_min[0] - tol) & (q1 <= p.q_max[0] + tol)
    inside &= (q2 >= p.q_min[1] - tol) & (q2 <= p.q_max[1] + tol)
    return inside & finite


def inverse_kinematics(p: ArmParams, xy: np.ndarray) -> np.ndarray:
    """Joint angles (B, 2) of the elbow-flexed branch reaching hand positions xy (B, 2).

    Raises ValueError naming the first unreachable (or non-finite) position.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.shape[-1] != 2:
        raise ValueError(f"hand positions must have a last axis of size 2, got shape {xy.shape}")
    ok = reachable(p, xy)
    if not np.all(ok):
        bad = np.asarray(xy).reshape(-1, 2)[np.flatnonzero(~np.asarray(ok).reshape(-1))[0]]
        raise ValueError(
            f"target ({bad[0]:.4f}, {bad[1]:.4f}) m is outside the reachable workspace "
            f"(hand radius {reach_radii(p)[0]:.3f}-{reach_radii(p)[1]:.3f} m, shoulder "
            f"{math.degrees(p.q_min[0]):.0f}..{math.degrees(p.q_max[0]):.0f} deg, elbow "
            f"{math.degrees(p.q_min[1]):.0f}..{math.degrees(p.q_max[1]):.0f} deg)")
    q1, q2, _ = _ik_angles(p, xy)
    q = np.stack([q1, q2], axis=-1)
    return np.clip(q, p.q_min_array, p.q_max_array)


def reach_radii(p: ArmParams) -> tuple[float, float]:
    """Smallest and largest hand distance from the shoulder over the elbow range (m)."""
    c = np.cos(np.linspace(p.q_min[1], p.q_max[1], 2001))
    r = np.sqrt(p.l1 ** 2 + p.l2 ** 2 + 2 * p.l1 * p.l2 * c)
    return float(r.min()), float(r.max())


# ---------------------------------------------------------------------------------------------------
# Dynamics
# ---------------------------------------------------------------------------------------------------
def mass_matrix(p: ArmParams, q: np.ndarray) -> np.ndarray:
    """M(q), shape (B, 2, 2)."""
    k1, k2, k3 = p.inertia_constants
    c2 = np.cos(np.asarray(q, dtype=float)[..., 1])
    m = np.empty(c2.shape + (2, 2))
    m[..., 0, 0] = k1 + 2.0 * k2 * c2
    m[..., 0, 1] = m[..., 1, 0] = k3 + k2 * c2
    m[..., 1, 1] = k3
    return m


def coriolis(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Centripetal and Coriolis torques C(q, qd), shape (B, 2)."""
    _, k2, _ = p.inertia_constants
    s2 = np.sin(np.asarray(q, dtype=float)[..., 1])
    qd = np.asarray(qd, dtype=float)
    return np.stack([-k2 * s2 * qd[..., 1] * (2.0 * qd[..., 0] + qd[..., 1]),
                     k2 * s2 * qd[..., 0] ** 2], axis=-1)


def linear_torque(p: ArmParams, u: np.ndarray) -> np.ndarray:
    """Joint torques (B, 2) of the linear muscle law, tau = A diag(F_max) clip(u, 0, 1)."""
    return np.clip(u, 0.0, 1.0) @ p.torque_map


def muscle_lengths(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hill law normalised muscle lengths l (B, 6) and their rates v = dl/dt (B, 6).

    Each length is linear in the joint angles it spans, from its value at the lower joint limits to its
    value at the upper ones; a biarticular muscle's position in the range is the mean of both joints'.
    """
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    span = p.q_max_array - p.q_min_array
    frac = (q - p.q_min_array) / span            # (B, 2) position in each joint's range, 0..1
    dfrac = qd / span
    lr = np.asarray(p.length_range)               # (6, 2): length at lower, upper limit
    dl = lr[:, 1] - lr[:, 0]
    # Which joint fraction each muscle follows: shoulder, shoulder, elbow, elbow, mean, mean.
    sel = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.5, 0.5], [0.5, 0.5]])
    f = frac @ sel.T
    v = (dfrac @ sel.T) * dl
    return lr[:, 0] + f * dl, v


def hill_tension(p: ArmParams, a: np.ndarray, length: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Muscle tensions T (B, 6) in N of the Li & Todorov 2004 model."""
    a = np.clip(a, 0.0, 1.0)
    length = np.maximum(length, 1e-3)
    nf = 2.11 + 4.16 * (1.0 / length - 1.0)
    af = 1.0 - np.exp(-np.power(a / (0.56 * nf), nf))
    fl = np.exp(-np.abs((np.power(length, 1.93) - 1.0) / 1.03) ** 1.87)
    fv_short = (-5.72 - v) / (-5.72 + (1.38 + 2.09 * length) * v)
    fv_long = (0.62 - (-3.12 + 4.21 * length - 2.67 * length ** 2) * v) / (0.62 + v)
    fv = np.where(v <= 0.0, fv_short, fv_long)
    fp = -0.02 * np.exp(13.8 - 18.7 * length)
    return p.f_max_array * af * (fl * fv + fp)


def hill_torque(p: ArmParams, q: np.ndarray, qd: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Joint torques (B, 2) of the hill law from the activation state a (B, 6)."""
    length, v = muscle_lengths(p, q, qd)
    return hill_tension(p, a, length, v) @ p.moment_arm_array.T


def activation_rate(p: ArmParams, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """da/dt (B, 6) = (u - a)/t, t = t_deact + u (t_act - t_deact) when u > a, else t_deact."""
    u = np.clip(u, 0.0, 1.0)
    t = np.where(u > a, p.t_deact + u * (p.t_act - p.t_deact), p.t_deact)
    return (u - a) / t


def accelerations(p: ArmParams, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Joint accelerations (B, 2) solving M(q) qdd = tau - C(q, qd) - B qd (2x2 solve, no inverse)."""
    k1, k2, k3 = p.inertia_constants
    bm = p.damping_array
    q2 = q[..., 1]
    c2, s2 = np.cos(q2), np.sin(q2)
    w1, w2 = qd[..., 0], qd[..., 1]
    r1 = tau[..., 0] + k2 * s2 * w2 * (2.0 * w1 + w2) - bm[0, 0] * w1 - bm[0, 1] * w2
    r2 = tau[..., 1] - k2 * s2 * w1 * w1 - bm[1, 0] * w1 - bm[1, 1] * w2
    m11 = k1 + 2.0 * k2 * c2
    m12 = k3 + k2 * c2
    det = m11 * k3 - m12 * m12
    return np.stack([(k3 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det], axis=-1)


def forward_dynamics(p: ArmParams, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Joint accelerations (B, 2) under the linear muscle law, without joint stops.

    q (B, 2) rad, qd (B, 2) rad/s, u (B, 6) commands (clipped to [0, 1]).
    """
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    return accelerations(p, q, qd, linear_torque(p, np.asarray(u, dtype=float)))


def apply_joint_stops(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> None:
    """Clamp q to the joint ranges and zero the velocity of a joint at its stop, in place."""
    lo, hi = p.q_min_array, p.q_max_array
    below, above = q < lo, q > hi
    if below.any() or above.any():
        np.clip(q, lo, hi, out=q)
        qd[below | above] = 0.0


def plant_step(p: ArmParams, state: PlantState, u: np.ndarray) -> PlantState:
    """One semi-implicit Euler step of params.dt under commands u (B, 6); returns a new state."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    q, qd, a = state
    if p.muscle_law == "linear":
        tau = u @ p.torque_map
        a_new = u
    else:
        tau = hill_torque(p, q, qd, a)
        a_new = a + p.dt * activation_rate(p, u, a)
    qd_new = qd + p.dt * accelerations(p, q, qd, tau)
    q_new = q + p.dt * qd_new
    apply_joint_stops(p, q_new, qd_new)
    return PlantState(q_new, qd_new, a_new)


def control_step(p: ArmParams, state: PlantState, u: np.ndarray) -> PlantState:
    """One control period: u (B, 6) held for params.substeps plant steps; returns a new state."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    if p.muscle_law != "linear":
        for _ in range(p.substeps):
            state = plant_step(p, state, u)
        return state
    if state.batch == 1:
        return _control_step_single(p, state, u)
    # Linear law: the torque is constant over the period, so the loop needs only the rigid body;
    # it runs compiled, row by row, in _control_step_single's arithmetic.
    k1, k2, k3 = p.inertia_constants
    (b11, b12), (b21, b22) = p.damping
    (lo1, lo2), (hi1, hi2) = p.q_min, p.q_max
    tau = u @ p.torque_map
    q, qd = np.empty((state.batch, 2)), np.empty((state.batch, 2))
    # imported here: importing numba costs ~100 MB and a second, which every process that only
    # records or converts (the recorder child, the command line) would otherwise pay
    from ._plant_kernels import linear_control_steps
    linear_control_steps(np.ascontiguousarray(state.q, dtype=float),
                         np.ascontiguousarray(state.qd, dtype=float), np.ascontiguousarray(tau),
                         k1, k2, k3, b11, b12, b21, b22, p.dt, lo1, lo2, hi1, hi2, p.substeps, q, qd)
    return PlantState(q, qd, u)


def _control_step_single(p: ArmParams, state: PlantState, u: np.ndarray) -> PlantState:
    """control_step for one arm under the linear law in scalar arithmetic (numpy's per-call overhead
    dominates at B = 1); the same equations as the batched loop, checked equal by the tests."""
    k1, k2, k3 = p.inertia_constants
    (b11, b12), (b21, b22) = p.damping
    dt = p.dt
    t1, t2 = (u @ p.torque_map)[0].tolist()
    q1, q2 = state.q[0].tolist()
    w1, w2 = state.qd[0].tolist()
    (lo1, lo2), (hi1, hi2) = p.q_min, p.q_max
    cos, sin = math.cos, math.sin
    for _ in range(p.substeps):
        c2, s2 = cos(q2), sin(q2)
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
            q1, w1 = min(max(q1, lo1), hi1), 0.0
        if q2 < lo2 or q2 > hi2:
            q2, w2 = min(max(q2, lo2), hi2), 0.0
    return PlantState(np.array([[q1, q2]]), np.array([[w1, w2]]), u)


def rest_state(p: ArmParams, q: np.ndarray) -> PlantState:
    """The arm at rest at joint angles q (B, 2): zero velocity, zero activation."""
    q = np.array(q, dtype=float, ndmin=2)
    return PlantState(q, np.zeros_like(q), np.zeros((q.shape[0], 6)))


def start_state(p: ArmParams, batch: int = 1) -> PlantState:
    """The default start: hand at rest at params.start_xy, repeated over a batch."""
    q0 = inverse_kinematics(p, np.asarray(p.start_xy, dtype=float)[None, :])
    return rest_state(p, np.repeat(q0, batch, axis=0))


def kinetic_energy(p: ArmParams, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Kinetic energy 0.5 qd^T M(q) qd, shape (B,) in J."""
    m = mass_matrix(p, q)
    return 0.5 * np.einsum("bi,bij,bj->b", qd, m, qd)
