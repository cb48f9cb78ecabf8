"""Identification of a changed arm from recorded episodes: payload, damping scale, muscle force scales.

The model is the nominal arm (base ArmParams) changed by a PlantChange (arm_sim.perturbation):
    (M0(q) + m_p Mp(q)) qdd + C0(q, qd) + m_p Cp(q, qd) + d B0 qd = sum_i f_i G0_i u_i
with Mp, Cp the payload's inertia and Coriolis terms per kg, d the damping scale, f_i the force scale
of muscle i and G0_i its nominal torque row (params.torque_map).  It is linear in
theta = (m_p, d, f_1..f_6), so:
1. Equation error: with qdd the mean acceleration over a control period ((qd_{k+1} - qd_k) / dt_c) and
   the state at the period's midpoint, every recorded step gives two linear equations y = Phi theta
   (y = M0 qdd + C0).  Linear least squares on the column-scaled Phi gives a first estimate, and its
   singular values say whether the data determine theta at all (rank, condition): a muscle that was
   never commanded, or movements too slow to show the inertia, leave a direction undetermined, and
   the fit is refused with that reason rather than returning a guess.
2. Output error: the midpoint rule is only second-order accurate over the 10 ms period, so the
   estimate is refined by Gauss-Newton on the exact one-step prediction (arm_sim.plant.control_step,
   batched over every recorded step) of the next joint velocities.  Its Jacobian gives the covariance
   sigma^2 (J^T J)^-1 and the standard errors.
Steps that end at a joint stop (the stop clamps the angle and zeroes the velocity, which the model
does not explain) are left out.  Only the linear muscle law is supported.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence

import numpy as np

from .params import MUSCLE_NAMES, ArmParams
from .perturbation import MAX_DAMPING_SCALE, MAX_FORCE_SCALE, MAX_PAYLOAD_KG, PlantChange, payload_inertia_terms
from .plant import PlantState, control_step

PARAMETER_NAMES = ("payload_kg", "damping_scale") + tuple(f"force_scale.{m}" for m in MUSCLE_NAMES)
#: Refuse when the column-scaled regressor's condition number exceeds this: beyond it, the data cannot
#: tell some combination of the parameters from another within the accuracy of double precision and the
#: midpoint model (measured: well-excited episodes give 5-60).
MAX_CONDITION = 1e4
#: Refuse when a parameter's standard error exceeds this (payload: kg; scales: absolute).
MAX_STD_ERROR = 0.05
#: A muscle whose largest command over the data stays below this is "never commanded".
MIN_COMMAND = 1e-3


class NotIdentifiable(ValueError):
    """The data do not determine the parameters; the message says which and why."""


@dataclass
class StepData:
    """Recorded transitions: state k (q, qd), command u_k held for a control period, state k+1."""

    q0: np.ndarray      # (N, 2)
    qd0: np.ndarray     # (N, 2)
    u: np.ndarray       # (N, 6)
    q1: np.ndarray      # (N, 2)
    qd1: np.ndarray     # (N, 2)
    episodes: int = 0
    dropped_at_stops: int = 0

    @property
    def n(self) -> int:
        return int(self.u.shape[0])


@dataclass
class IdentificationResult:
    """An estimate of the change, its uncertainty and how well the data determined it."""

    change: PlantChange                 # the estimate, clipped into PlantChange's ranges
    theta: np.ndarray                   # (8,) raw estimate, order PARAMETER_NAMES
    std_error: np.ndarray               # (8,) standard errors
    covariance: np.ndarray              # (8, 8)
    fitted: tuple                       # names of the parameters estimated (the rest held nominal)
    condition: float                    # of the column-scaled equation-error regressor
    rms_residual: float                 # one-step prediction error of qd (rad/s), after refinement
    samples: int
    episodes: int
    dropped_at_stops: int
    linear_theta: np.ndarray            # (8,) the equation-error (first) estimate
    notes: list = field(default_factory=list)

    def params(self, base: ArmParams) -> ArmParams:
        """The identified arm."""
        return self.change.apply(base)

    def to_dict(self) -> dict:
        return {"class": "IdentificationResult", "version": 1, "change": self.change.to_dict(),
                "parameters": {n: {"estimate": float(v), "std_error": float(s), "fitted": n in self.fitted}
                               for n, v, s in zip(PARAMETER_NAMES, self.theta, self.std_error)},
                "covariance": self.covariance.tolist(), "condition": self.condition,
                "rms_residual": self.rms_residual, "samples": self.samples, "episodes": self.episodes,
                "dropped_at_stops": self.dropped_at_stops, "linear_estimate": self.linear_theta.tolist(),
                "notes": list(self.notes)}


# ---------------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------------
def steps_from_episodes(p: ArmParams, episodes: Iterable, stop_tol: float = 1e-9) -> StepData:
    """Every whole recorded step (state, command, next state) of bags.Episode-like objects (fields q,
    qd, u), without the steps that end at a joint stop."""
    parts = {k: [] for k in ("q0", "qd0", "u", "q1", "qd1")}
    n_ep = dropped = 0
    lo, hi = p.q_min_array, p.q_max_array
    for e in episodes:
        q, qd, u = (np.asarray(x, dtype=float) for x in (e.q, e.qd, e.u))
        k = min(u.shape[0], q.shape[0] - 1)
        if k < 1:
            continue
        n_ep += 1
        q0, qd0, uu, q1, qd1 = q[:k], qd[:k], u[:k], q[1:k + 1], qd[1:k + 1]
        ok = np.all(np.isfinite(np.hstack([q0, qd0, uu, q1, qd1])), axis=1)
        at_stop = np.any((q1 <= lo + stop_tol) | (q1 >= hi - stop_tol), axis=1)
        dropped += int((ok & at_stop).sum())
        keep = ok & ~at_stop
        for name, arr in zip(parts, (q0, qd0, uu, q1, qd1)):
            parts[name].append(arr[keep])
    if not n_ep:
        raise NotIdentifiable("no recorded steps: the episodes hold no command followed by a state")
    data = {k: np.vstack(v) for k, v in parts.items()}
    return StepData(**data, episodes=n_ep, dropped_at_stops=dropped)


# ---------------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------------
def params_from_theta(base: ArmParams, theta: np.ndarray) -> ArmParams:
    """base changed by theta (PARAMETER_NAMES order) without PlantChange's range checks (an estimate
    on its way may leave them: a payload of -1 g while the truth is none)."""
    mp, d = float(theta[0]), float(theta[1])
    m2 = base.m2 + mp
    return dataclasses.replace(base, m2=m2, s2=(base.m2 * base.s2 + mp * base.l2) / m2,
                               i2=base.i2 + mp * base.l2 ** 2, damping=base.damping_array * d,
                               f_max=base.f_max_array * np.asarray(theta[2:], dtype=float))


def regressor(base: ArmParams, data: StepData) -> tuple[np.ndarray, np.ndarray]:
    """(Phi (2N, 8), y (2N,)) of the equation error y = Phi theta at each step's midpoint."""
    dt = base.dt_control
    q = 0.5 * (data.q0 + data.q1)
    qd = 0.5 * (data.qd0 + data.qd1)
    acc = (data.qd1 - data.qd0) / dt
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    w1, w2 = qd[:, 0], qd[:, 1]
    a1, a2 = acc[:, 0], acc[:, 1]

    def inertial(k1, k2, k3):
        # M(k) acc + C(k): the rigid-body torques of inertia constants k
        return np.stack([(k1 + 2 * k2 * c2) * a1 + (k3 + k2 * c2) * a2 - k2 * s2 * w2 * (2 * w1 + w2),
                         (k3 + k2 * c2) * a1 + k3 * a2 + k2 * s2 * w1 * w1], axis=-1)

    y = inertial(*base.inertia_constants)                          # (N, 2)
    n = data.n
    phi = np.empty((n, 2, 8))
    phi[:, :, 0] = -inertial(*payload_inertia_terms(base))
    phi[:, :, 1] = -(qd @ base.damping_array.T)
    u = np.clip(data.u, 0.0, 1.0)
    phi[:, :, 2:] = (u[:, :, None] * base.torque_map[None, :, :]).transpose(0, 2, 1)
    return phi.reshape(2 * n, 8), y.reshape(2 * n)


def predict_next_qd(base: ArmParams, theta: np.ndarray, data: StepData) -> np.ndarray:
    """The joint velocities (N, 2) one control period after each recorded state, under theta."""
    p = params_from_theta(base, theta)
    state = PlantState(data.q0.copy(), data.qd0.copy(), np.zeros((data.n, 6)))
    return control_step(p, state, data.u).qd


# ---------------------------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------------------------
def _check_fit(fit: Optional[Sequence[str]]) -> tuple:
    if fit is None:
        return PARAMETER_NAMES
    aliases = {"payload": "payload_kg", "damping": "damping_scale", "forces": "force_scale"}
    out = []
    for name in fit:
        name = aliases.get(name, name)
        if name == "force_scale":
            out.extend(PARAMETER_NAMES[2:])
        elif name in MUSCLE_NAMES:
            out.append(f"force_scale.{name}")
        elif name in PARAMETER_NAMES:
            out.append(name)
        else:
            raise ValueError(f"unknown parameter {name!r} to fit (payload, damping, forces, a muscle name, "
                             f"or one of {', '.join(PARAMETER_NAMES)})")
    return tuple(n for n in PARAMETER_NAMES if n in set(out))


def identify(base: ArmParams, episodes: Iterable, fit: Optional[Sequence[str]] = None,
             max_condition: float = MAX_CONDITION, max_std_error: float = MAX_STD_ERROR,
             refine_iterations: int = 8) -> IdentificationResult:
    """Estimate the PlantChange that turned base into the arm the episodes were recorded on.

    episodes: bags.Episode-like objects (q (K+1, 2), qd (K+1, 2), u (K, 6)).  fit: the parameters to
    estimate (PARAMETER_NAMES, or 'payload', 'damping', 'forces', a muscle's name); the others are held
    at their nominal values.  Raises NotIdentifiable (a ValueError) with the reason when the data do
    not determine them: too few steps, a muscle never commanded, a condition number above
    max_condition, or a standard error above max_std_error.
    """
    if base.muscle_law != "linear":
        raise ValueError(f"identification supports the linear muscle law only (this arm: {base.muscle_law!r})")
    names = _check_fit(fit)
    free = np.array([n in names for n in PARAMETER_NAMES])
    data = steps_from_episodes(base, episodes)
    notes = []
    if data.n * 2 < 4 * free.sum():
        raise NotIdentifiable(f"{data.n} usable steps from {data.episodes} episode(s) cannot determine "
                              f"{int(free.sum())} parameters (at least {2 * free.sum()} steps needed)")
    umax = np.clip(data.u, 0, 1).max(axis=0)
    idle = [MUSCLE_NAMES[i] for i in range(6) if free[2 + i] and umax[i] < MIN_COMMAND]
    if idle:
        raise NotIdentifiable(f"the force scale of {', '.join(idle)} is not determined: that muscle was never "
                              f"commanded in the data (largest command < {MIN_COMMAND}); fit without it "
                              f"(--fit) or record episodes that use it")
    theta0 = np.r_[0.0, 1.0, np.ones(6)]
    phi, y = regressor(base, data)
    # Held parameters move to the left-hand side at their nominal values.
    y_free = y - phi[:, ~free] @ theta0[~free]
    a = phi[:, free]
    scale = np.linalg.norm(a, axis=0)
    if np.any(scale == 0):
        bad = [n for n, s in zip(np.array(PARAMETER_NAMES)[free], scale) if s == 0]
        raise NotIdentifiable(f"{', '.join(bad)}: no information in the data (its regressor is zero)")
    sv = np.linalg.svd(a / scale, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if not condition <= max_condition:
        _, _, vt = np.linalg.svd(a / scale)
        v = vt[-1]
        worst = np.argsort(-np.abs(v))[:3]
        combo = " and ".join(np.array(PARAMETER_NAMES)[free][worst])
        raise NotIdentifiable(f"the data do not determine the parameters: condition number {condition:.3g} "
                              f"> {max_condition:g}; {combo} cannot be told apart (movements too slow or too "
                              f"alike; record more varied episodes or fit fewer parameters)")
    sol, *_ = np.linalg.lstsq(a / scale, y_free, rcond=None)
    theta_lin = theta0.copy()
    theta_lin[free] = sol / scale
    # Gauss-Newton on the exact one-step prediction of qd (a few iterations: the midpoint estimate is
    # already close, and the model is nearly linear in theta).
    theta = theta_lin.copy()
    idx = np.flatnonzero(free)
    target = data.qd1.reshape(-1)
    steps = np.array([1e-4 if i == 0 else 1e-5 for i in idx])
    jac = None
    resid = predict_next_qd(base, theta, data).reshape(-1) - target
    for _ in range(max(0, int(refine_iterations))):
        jac = np.empty((resid.size, idx.size))
        for j, (i, h) in enumerate(zip(idx, steps)):
            t = theta.copy()
            t[i] += h
            jac[:, j] = (predict_next_qd(base, t, data).reshape(-1) - target - resid) / h
        delta, *_ = np.linalg.lstsq(jac, -resid, rcond=None)
        theta[idx] += delta
        new = predict_next_qd(base, theta, data).reshape(-1) - target
        converged = np.all(np.abs(delta) < 1e-10 * np.maximum(1.0, np.abs(theta[idx])))
        resid = new
        if converged:
            break
    if jac is None:
        jac = np.empty((resid.size, idx.size))
        for j, (i, h) in enumerate(zip(idx, steps)):
            t = theta.copy()
            t[i] += h
            jac[:, j] = (predict_next_qd(base, t, data).reshape(-1) - target - resid) / h
    dof = max(1, resid.size - idx.size)
    sigma2 = float(resid @ resid) / dof
    cov_free = sigma2 * np.linalg.pinv(jac.T @ jac)
    cov = np.zeros((8, 8))
    cov[np.ix_(idx, idx)] = cov_free
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    too_loose = [f"{n} +- {s:.3g}" for n, s in zip(PARAMETER_NAMES, std) if s > max_std_error]
    if too_loose:
        raise NotIdentifiable(f"the data leave the parameters too uncertain: {', '.join(too_loose)} "
                              f"(limit {max_std_error:g}); record more or more varied episodes")
    clipped = np.r_[np.clip(theta[0], 0, MAX_PAYLOAD_KG), np.clip(theta[1], 0, MAX_DAMPING_SCALE),
                    np.clip(theta[2:], 0, MAX_FORCE_SCALE)]
    if np.any(np.abs(clipped - theta) > 3 * std + 1e-12):
        notes.append("the estimate left the ranges of a PlantChange and was clipped into them")
    return IdentificationResult(
        change=PlantChange.from_vector(clipped), theta=theta, std_error=std, covariance=cov, fitted=names,
        condition=condition, rms_residual=float(np.sqrt(np.mean(resid ** 2))), samples=data.n,
        episodes=data.episodes, dropped_at_stops=data.dropped_at_stops, linear_theta=theta_lin, notes=notes)


def base_params_of(episodes: Sequence) -> ArmParams:
    """The nominal arm of recorded episodes: their info's plant_base (a changed arm's bags), else the
    params they were recorded with; ValueError if the episodes disagree."""
    bases = set()
    for e in episodes:
        info = getattr(e, "info", {}) or {}
        d = info.get("plant_base") or info.get("params")
        bases.add(ArmParams.from_dict(d) if d else ArmParams())
    if len(bases) > 1:
        raise ValueError("the episodes were recorded on different nominal arms; identify them separately")
    return bases.pop() if bases else ArmParams()


def recorded_change(episodes: Sequence) -> Optional[PlantChange]:
    """The change the simulator recorded in the episodes' bags (the truth, to compare an estimate
    with), if every episode recorded the same one; None otherwise."""
    seen = set()
    for e in episodes:
        d = (getattr(e, "info", {}) or {}).get("plant_change")
        if d is None:
            return None
        seen.add(PlantChange.from_dict(d))
    return seen.pop() if len(seen) == 1 else None
