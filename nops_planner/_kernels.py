"""Compiled kernels of the NOPS inner problem (numba ``njit(cache=True)``), linear muscle law only.

The same algorithm as the numpy reference (:mod:`nops_planner.ilqr`, :mod:`nops_planner.inner`,
:mod:`nops_planner.arm_model`), one problem at a time instead of a padded batch: control-limited iLQR
with the box QP in the backward pass, the forward pass and line search, the augmented-Lagrangian loop
on the terminal constraint.  Notation as in those modules:

    x (4,) = (q1, q2, qd1, qd2)    u (6,) commands in [0, 1]    N control steps    n_pad the horizon
    X (N+1, 4), U (N, 6), K (N, 6, 4) feedback gains, k (N, 6) feed-forward steps
    wu (N,) effort weights gamma^k dt_c / E_s;  h = hs * (x_N - x*) the scaled terminal residual

``pp`` holds the plant constants at the P_* indices, ``fs``/``si`` the float and integer solver
settings at the F_* / S_* indices.  ``n_pad`` is the horizon of the reference's padded batch: its
gradient criterion averages over the padded horizon, so passing it keeps the two decisions equal.
The line search tries the step sizes in order and stops at the first accepted one (the reference
evaluates them together and keeps the first accepted: the same choice, fewer rollouts).
Every kernel releases the GIL (nogil): the realtime planner's re-plan runs in a worker thread while
the control thread waits for it with a deadline, and a kernel holding the GIL would hold that thread
past its deadline.
"""

import math

import numpy as np
from numba import njit

from arm_sim._plant_kernels import linear_substeps

NX = 4
NU = 6
ND = NX + NU

P_K1, P_K2, P_K3, P_B11, P_B12, P_B21, P_B22, P_DT = 0, 1, 2, 3, 4, 5, 6, 7
P_LO1, P_LO2, P_HI1, P_HI2 = 8, 9, 10, 11
P_L1, P_L2, P_GOAL_R, P_GOAL_V, P_GAMMA, P_DTC, P_ALPHA, P_BETA = 12, 13, 14, 15, 16, 17, 18, 19
N_PP = 20

F_TOL_REL, F_TOL_ABS, F_TOL_GRAD, F_REG_INIT, F_REG_MIN, F_REG_MAX, F_REG_FACTOR = 0, 1, 2, 3, 4, 5, 6
F_ARMIJO, F_QP_TOL, F_AL_GROWTH, F_AL_PMAX, F_AL_SHRINK, F_CTOL, F_BARRIER = 7, 8, 9, 10, 11, 12, 13
F_HS0 = 14           # F_HS0 .. F_HS0 + 3: the terminal residual scale diag(S)
N_FS = 18
S_MAX_IT, S_QP_MAX_IT, S_AL_MAX_OUTER, S_MAX_TOTAL, S_SUBSTEPS = 0, 1, 2, 3, 4
N_SI = 5

I_COST, I_ITER, I_CONV, I_HNORM = 0, 1, 2, 3
N_INFO = 4

# Step sizes of the box QP's projected backtracking (ilqr._QP_STEPS).
_QP_STEPS = 0.5 ** np.arange(12)


# ---------------------------------------------------------------------------------------------------
# Dynamics and Jacobians
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline='always')
def step(pp, G, substeps, x, u, out):
    """out (4,) = control_step of x (4,) under u (6,) (clipped to [0, 1]), as _control_step_single."""
    k1, k2, k3 = pp[P_K1], pp[P_K2], pp[P_K3]
    b11, b12, b21, b22 = pp[P_B11], pp[P_B12], pp[P_B21], pp[P_B22]
    dt = pp[P_DT]
    lo1, lo2, hi1, hi2 = pp[P_LO1], pp[P_LO2], pp[P_HI1], pp[P_HI2]
    t1 = 0.0
    t2 = 0.0
    for j in range(NU):
        uj = min(max(u[j], 0.0), 1.0)
        t1 += uj * G[j, 0]
        t2 += uj * G[j, 1]
    q1, q2, w1, w2 = linear_substeps(x[0], x[1], x[2], x[3], t1, t2, k1, k2, k3, b11, b12, b21, b22,
                                     dt, lo1, lo2, hi1, hi2, substeps)
    out[0] = q1
    out[1] = q2
    out[2] = w1
    out[3] = w2


@njit(cache=True, nogil=True, inline='always')
def linearize(pp, G, substeps, x, u, fx, fu):
    """Exact Jacobians fx (4, 4) and fu (4, 6) of step at (x, u) (arm_model.linearize_analytic):
    the substeps' Jacobians chained; a joint at its stop has its angle and velocity rows zeroed.

    jac (4, 6) = d(substate) / d(x_k, tau) is carried in fx (columns 0-3) and in the first two
    columns of fu (tau).  A substep maps (q, w) to w' = w + dt a(q, w, tau), q' = q + dt w', so the
    velocity rows of the new jac are L_w jac + dt M^-1 [0 | I] and its angle rows jac_q + dt jac_w'.
    """
    k1, k2, k3 = pp[P_K1], pp[P_K2], pp[P_K3]
    b11, b12, b21, b22 = pp[P_B11], pp[P_B12], pp[P_B21], pp[P_B22]
    dt = pp[P_DT]
    lo1, lo2, hi1, hi2 = pp[P_LO1], pp[P_LO2], pp[P_HI1], pp[P_HI2]
    t1 = 0.0
    t2 = 0.0
    for j in range(NU):
        uj = min(max(u[j], 0.0), 1.0)
        t1 += uj * G[j, 0]
        t2 += uj * G[j, 1]
    q1, q2, w1, w2 = x[0], x[1], x[2], x[3]
    for i in range(NX):
        for j in range(NX + 2):
            fu[i, j] = 1.0 if i == j else 0.0
    jac = fu
    for _ in range(substeps):
        c2 = math.cos(q2)
        s2 = math.sin(q2)
        ks = k2 * s2
        kc = k2 * c2
        r1 = t1 + ks * w2 * (2.0 * w1 + w2) - b11 * w1 - b12 * w2
        r2 = t2 - ks * w1 * w1 - b21 * w1 - b22 * w2
        m11 = k1 + 2.0 * kc
        m12 = k3 + kc
        det = m11 * k3 - m12 * m12
        i11 = k3 / det
        i12 = -m12 / det
        i22 = m11 / det
        a1 = i11 * r1 + i12 * r2
        a2 = i12 * r1 + i22 * r2
        r1w1 = 2.0 * ks * w2 - b11
        r1w2 = 2.0 * ks * (w1 + w2) - b12
        r2w1 = -2.0 * ks * w1 - b21
        r2w2 = -b22
        e1 = kc * w2 * (2.0 * w1 + w2) + 2.0 * ks * a1 + ks * a2
        e2 = -kc * w1 * w1 + ks * a1
        # Velocity rows of the substep's Jacobian with respect to (q1, q2, w1, w2) (q1 column 0).
        v21 = dt * (i11 * e1 + i12 * e2)
        v22 = 1.0 + dt * (i11 * r1w1 + i12 * r2w1)
        v23 = dt * (i11 * r1w2 + i12 * r2w2)
        v31 = dt * (i12 * e1 + i22 * e2)
        v32 = dt * (i12 * r1w1 + i22 * r2w1)
        v33 = 1.0 + dt * (i12 * r1w2 + i22 * r2w2)
        w1 = w1 + dt * a1
        w2 = w2 + dt * a2
        q1 = q1 + dt * w1
        q2 = q2 + dt * w2
        hit1 = q1 < lo1 or q1 > hi1
        hit2 = q2 < lo2 or q2 > hi2
        for j in range(NX + 2):
            n2 = v21 * jac[1, j] + v22 * jac[2, j] + v23 * jac[3, j]
            n3 = v31 * jac[1, j] + v32 * jac[2, j] + v33 * jac[3, j]
            if j == NX:
                n2 += dt * i11
                n3 += dt * i12
            elif j == NX + 1:
                n2 += dt * i12
                n3 += dt * i22
            n0 = jac[0, j] + dt * n2
            n1 = jac[1, j] + dt * n3
            if hit1:
                n0 = 0.0
                n2 = 0.0
            if hit2:
                n1 = 0.0
                n3 = 0.0
            jac[0, j] = n0
            jac[1, j] = n1
            jac[2, j] = n2
            jac[3, j] = n3
        if hit1:
            q1 = min(max(q1, lo1), hi1)
            w1 = 0.0
        if hit2:
            q2 = min(max(q2, lo2), hi2)
            w2 = 0.0
    for i in range(NX):
        for j in range(NX):
            fx[i, j] = jac[i, j]
    for i in range(NX):
        ja = jac[i, NX]
        jb = jac[i, NX + 1]
        for j in range(NU):
            fu[i, j] = ja * G[j, 0] + jb * G[j, 1]


@njit(cache=True, nogil=True)
def linearize_batch(pp, G, substeps, X, U, fx, fu):
    """fx (B, 4, 4), fu (B, 4, 6) of step at every row of X (B, 4), U (B, 6)."""
    for b in range(X.shape[0]):
        linearize(pp, G, substeps, X[b], U[b], fx[b], fu[b])


@njit(cache=True, nogil=True)
def step_batch(pp, G, substeps, X, U, out):
    """out (B, 4) = step of every row of X (B, 4) under U (B, 6)."""
    for b in range(X.shape[0]):
        step(pp, G, substeps, X[b], U[b], out[b])


# ---------------------------------------------------------------------------------------------------
# Box QP
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _solve_free_lu(H, b, free, nrhs, sol, idx, A, R):
    """sol[free] = H_ff^-1 b_f (Gaussian elimination, partial pivoting), sol[~free] = b (H_f is the
    identity there, as in ilqr.box_qp); a numerically singular H_ff gets ilqr's relative jitter.
    idx (6,) int, A (6, 6), R (6, nrhs): work space."""
    nf = 0
    for i in range(NU):
        if free[i]:
            idx[nf] = i
            nf += 1
    for i in range(NU):
        if not free[i]:
            for c in range(nrhs):
                sol[i, c] = b[i, c]
    if nf == 0:
        return
    for attempt in range(2):
        jitter = 0.0
        if attempt == 1:
            dmax = 0.0
            for i in range(nf):
                dmax = max(dmax, abs(H[idx[i], idx[i]]))
            jitter = 1e-13 * dmax
        for i in range(nf):
            for j in range(nf):
                A[i, j] = H[idx[i], idx[j]]
            A[i, i] += jitter
            for c in range(nrhs):
                R[i, c] = b[idx[i], c]
        singular = False
        for col in range(nf):
            piv = col
            best = abs(A[col, col])
            for r in range(col + 1, nf):
                if abs(A[r, col]) > best:
                    best = abs(A[r, col])
                    piv = r
            if best == 0.0:
                singular = True
                break
            if piv != col:
                for j in range(nf):
                    A[col, j], A[piv, j] = A[piv, j], A[col, j]
                for c in range(nrhs):
                    R[col, c], R[piv, c] = R[piv, c], R[col, c]
            inv = 1.0 / A[col, col]
            for r in range(col + 1, nf):
                f = A[r, col] * inv
                if f != 0.0:
                    for j in range(col + 1, nf):
                        A[r, j] -= f * A[col, j]
                    for c in range(nrhs):
                        R[r, c] -= f * R[col, c]
        if singular:
            continue
        for r in range(nf - 1, -1, -1):
            for c in range(nrhs):
                s = R[r, c]
                for j in range(r + 1, nf):
                    s -= A[r, j] * R[j, c]
                R[r, c] = s / A[r, r]
        break
    for i in range(nf):
        for c in range(nrhs):
            sol[idx[i], c] = R[i, c]


@njit(cache=True, nogil=True, inline='always')
def _solve_free(H, b, free, nrhs, sol, idx, A, R):
    """sol[free] = H_ff^-1 b_f, sol[~free] = b (H_f is the identity there, as in ilqr.box_qp), by
    Cholesky (H is symmetric positive definite); Gaussian elimination with partial pivoting and
    ilqr's relative jitter if Cholesky fails.  idx (6,) int, A (6, 6), R (6, nrhs): work space."""
    nf = 0
    for i in range(NU):
        if free[i]:
            idx[nf] = i
            nf += 1
        else:
            for c in range(nrhs):
                sol[i, c] = b[i, c]
    if nf == 0:
        return
    for i in range(nf):
        for j in range(i + 1):
            s = H[idx[i], idx[j]]
            for l in range(j):
                s -= A[i, l] * A[j, l]
            if j == i:
                if not s > 0.0:
                    _solve_free_lu(H, b, free, nrhs, sol, idx, A, R)
                    return
                A[i, i] = math.sqrt(s)
            else:
                A[i, j] = s / A[j, j]
    for c in range(nrhs):
        for i in range(nf):
            s = b[idx[i], c]
            for l in range(i):
                s -= A[i, l] * R[l, c]
            R[i, c] = s / A[i, i]
        for i in range(nf - 1, -1, -1):
            s = R[i, c]
            for l in range(i + 1, nf):
                s -= A[l, i] * R[l, c]
            R[i, c] = s / A[i, i]
        for i in range(nf):
            sol[idx[i], c] = R[i, c]


@njit(cache=True, nogil=True, inline='always')
def box_qp(H, g, lower, upper, x0, rhs, max_iterations, tol, x, gain, wf, wb, ws, wi):
    """min 0.5 x'Hx + g'x on lower <= x <= upper by projected Newton (ilqr.box_qp for one problem).

    H (6, 6), g, lower, upper, x0 (6,), rhs (6, 4); writes x (6,) and gain (6, 4) = -H_ff^-1 rhs_f on
    the free set (zero rows elsewhere).  Returns the iterations done.  Work space: wf (4, 6),
    wb (2, 6) bool, ws (4, 6, 6), wi (6,) int.
    """
    nrhs = 1 + NX
    for i in range(NU):
        x[i] = min(max(x0[i], lower[i]), upper[i])
    gn = 0.0
    for i in range(NU):
        gn += g[i] * g[i]
    scale2 = (tol * (1.0 + math.sqrt(gn))) ** 2
    grad, direction, xn, cand = wf[0], wf[1], wf[2], wf[3]
    free, new_free = wb[0], wb[1]
    b, sol, A, R = ws[0], ws[1], ws[2], ws[3]
    for i in range(NU):
        s = g[i]
        for j in range(NU):
            s += H[i, j] * x[j]
        grad[i] = s
    for i in range(NU):
        free[i] = (x[i] > lower[i] or grad[i] <= 0.0) and (x[i] < upper[i] or grad[i] >= 0.0)
    iterations = 0
    for it in range(max_iterations):
        gf2 = 0.0
        for i in range(NU):
            gi = grad[i] if free[i] else 0.0
            gf2 += gi * gi
            b[i, 0] = gi
            for c in range(NX):
                b[i, c + 1] = rhs[i, c]
        _solve_free(H, b, free, nrhs, sol, wi, A, R)
        for i in range(NU):
            for c in range(NX):
                gain[i, c] = -sol[i, c + 1] if free[i] else 0.0
        if gf2 <= scale2:
            break
        iterations += 1
        clipped = False
        for i in range(NU):
            direction[i] = -sol[i, 0]
            xt = x[i] + direction[i]
            xn[i] = min(max(xt, lower[i]), upper[i])
            if xn[i] != xt:
                clipped = True
        converged = False
        if clipped:
            found = False
            for si in range(_QP_STEPS.size):
                a = _QP_STEPS[si]
                predc = 0.0
                for i in range(NU):
                    cand[i] = min(max(x[i] + a * direction[i], lower[i]), upper[i])
                    predc += (cand[i] - x[i]) * grad[i]
                quad = 0.0
                for i in range(NU):
                    di = cand[i] - x[i]
                    s = 0.0
                    for j in range(NU):
                        s += H[i, j] * (cand[j] - x[j])
                    quad += di * s
                change = predc + 0.5 * quad
                if change <= 0.1 * predc and predc < 0.0:
                    found = True
                    for i in range(NU):
                        xn[i] = cand[i]
                    break
            if not found:
                for i in range(NU):
                    xn[i] = x[i]
                converged = True
        for i in range(NU):
            x[i] = xn[i]
        for i in range(NU):
            s = g[i]
            for j in range(NU):
                s += H[i, j] * x[j]
            grad[i] = s
        same = True
        for i in range(NU):
            new_free[i] = (x[i] > lower[i] or grad[i] <= 0.0) and (x[i] < upper[i] or grad[i] >= 0.0)
            if new_free[i] != free[i]:
                same = False
            free[i] = new_free[i]
        if converged or (not clipped and same):
            break
    return iterations


# ---------------------------------------------------------------------------------------------------
# Cost of the inner problem (inner.ReachProblem)
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline='always')
def _violation(q, lo, hi):
    """Signed distance of q outside [lo, hi] (negative below, zero inside)."""
    return min(q - lo, 0.0) + max(q - hi, 0.0)


@njit(cache=True, nogil=True)
def trajectory_cost(X, U, N, wu, qlo, qhi, bw, xt, hs, mult, pen):
    """Scaled effort + joint-range penalty + augmented-Lagrangian terminal term of (X, U)."""
    effort = 0.0
    for k in range(N):
        s = 0.0
        for j in range(NU):
            s += U[k, j] * U[k, j]
        effort += wu[k] * s
    bar = 0.0
    for k in range(1, N + 1):
        for i in range(2):
            v = _violation(X[k, i], qlo[i], qhi[i])
            bar += v * v
    lin = 0.0
    quad = 0.0
    for i in range(NX):
        h = hs[i] * (X[N, i] - xt[i])
        lin += mult[i] * h
        quad += h * h
    return effort + bw * bar + lin + 0.5 * pen * quad


@njit(cache=True, nogil=True)
def _rollout(pp, G, substeps, x0, U, N, X):
    X[0, :] = x0
    for k in range(N):
        step(pp, G, substeps, X[k], U[k], X[k + 1])


# ---------------------------------------------------------------------------------------------------
# iLQR
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def backward_pass(fx, fu, X, U, N, wu, qlo, qhi, bw, xt, hs, mult, pen, reg, k_warm,
                  qp_max_iterations, qp_tol, k_out, K_out):
    """Riccati-like sweep with a box QP per step (ilqr._backward_pass); writes k (N, 6), K (N, 6, 4);
    returns (dV1, dV2)."""
    Vx = np.zeros(NX)
    Vxx = np.zeros((NX, NX))
    # Terminal term: joint-range penalty at x_N plus the augmented Lagrangian.
    wb = 2.0 * bw
    for i in range(2):
        v = _violation(X[N, i], qlo[i], qhi[i])
        Vx[i] = wb * v
        Vxx[i, i] = wb if v != 0.0 else 0.0
    for i in range(NX):
        h = hs[i] * (X[N, i] - xt[i])
        Vx[i] += hs[i] * (mult[i] + pen * h)
        Vxx[i, i] += pen * hs[i] * hs[i]
    F = np.empty((NX, ND))
    VF = np.empty((NX, ND))
    Q = np.empty((ND, ND + 1))
    H = np.empty((NU, NU))
    Hux = np.empty((NU, NX))
    g = np.empty(NU)
    lower = np.empty(NU)
    upper = np.empty(NU)
    kx = np.empty(NU)
    gain = np.empty((NU, NX))
    Kk = np.empty((NU, NX + 1))
    QK = np.empty((NU, NX + 1))
    T1 = np.empty((NU, NX + 1))
    S = np.empty((NX, NX + 1))
    wf = np.empty((4, NU))
    wbool = np.empty((2, NU), np.bool_)
    ws = np.empty((4, NU, NU))
    wi = np.empty(NU, np.int64)
    dV1 = 0.0
    dV2 = 0.0
    for t in range(N - 1, -1, -1):
        for i in range(NX):
            for j in range(NX):
                F[i, j] = fx[t, i, j]
            for j in range(NU):
                F[i, NX + j] = fu[t, i, j]
        for i in range(NX):
            for j in range(ND):
                s = 0.0
                for l in range(NX):
                    s += Vxx[i, l] * F[l, j]
                VF[i, j] = s
        # Q = laug + F' [Vxx F | Vx] (F' Vxx F is symmetric: the upper triangle, mirrored)
        for i in range(ND):
            for j in range(i, ND):
                s = 0.0
                for l in range(NX):
                    s += F[l, i] * VF[l, j]
                Q[i, j] = s
                Q[j, i] = s
            s = 0.0
            for l in range(NX):
                s += F[l, i] * Vx[l]
            Q[i, ND] = s
        # Stage cost: effort 2 wu u (lu), 2 wu I (luu); penalty on q_t (t >= 1), lux = 0.
        w2 = 2.0 * wu[t]
        for j in range(NU):
            Q[NX + j, NX + j] += w2
            Q[NX + j, ND] += w2 * U[t, j]
        if t >= 1:
            for i in range(2):
                v = _violation(X[t, i], qlo[i], qhi[i])
                Q[i, ND] += wb * v
                if v != 0.0:
                    Q[i, i] += wb
        # Regularised Q_uu, Q_ux: + mu [f_u'f_x | f_u'f_u].
        for i in range(NU):
            g[i] = Q[NX + i, ND]
            for j in range(NX):
                Hux[i, j] = Q[NX + i, j]
            for j in range(NU):
                H[i, j] = Q[NX + i, NX + j]
            lower[i] = -U[t, i]
            upper[i] = 1.0 - U[t, i]
        if reg != 0.0:
            for i in range(NU):
                for j in range(ND):
                    s = 0.0
                    for l in range(NX):
                        s += F[l, NX + i] * F[l, j]
                    if j < NX:
                        Hux[i, j] += reg * s
                    else:
                        H[i, j - NX] += reg * s
        box_qp(H, g, lower, upper, k_warm[t], Hux, qp_max_iterations, qp_tol, kx, gain, wf, wbool,
               ws, wi)
        for i in range(NU):
            for c in range(NX):
                Kk[i, c] = gain[i, c]
            Kk[i, NX] = kx[i]
        # QK = Q_uu [K | k] (unregularised)
        for i in range(NU):
            for c in range(NX + 1):
                s = 0.0
                for j in range(NU):
                    s += Q[NX + i, NX + j] * Kk[j, c]
                QK[i, c] = s
        # T1 = QK + [Q_ux | Q_u]
        for i in range(NU):
            for c in range(NX):
                T1[i, c] = QK[i, c] + Q[NX + i, c]
            T1[i, NX] = QK[i, NX] + Q[NX + i, ND]
        # S = [Q_xx | Q_x] + K' T1 + Q_ux' [K | k]
        for i in range(NX):
            for c in range(NX + 1):
                s = Q[i, c] if c < NX else Q[i, ND]
                a = 0.0
                for j in range(NU):
                    a += Kk[j, i] * T1[j, c]
                bb = 0.0
                for j in range(NU):
                    bb += Q[NX + j, i] * Kk[j, c]
                S[i, c] = s + a + bb
        for i in range(NX):
            for j in range(NX):
                Vxx[i, j] = 0.5 * (S[i, j] + S[j, i])
            Vx[i] = S[i, NX]
        for i in range(NU):
            k_out[t, i] = kx[i]
            for c in range(NX):
                K_out[t, i, c] = gain[i, c]
            dV1 += kx[i] * g[i]
            dV2 += 0.5 * kx[i] * QK[i, NX]
    return dV1, dV2


@njit(cache=True, nogil=True)
def _forward(pp, G, substeps, X, U, k, K, alpha, N, Xn, Un):
    """Roll out u = U + alpha k + K (x - X), clipped to [0, 1]."""
    Xn[0, :] = X[0]
    dx = np.empty(NX)
    for t in range(N):
        for i in range(NX):
            dx[i] = Xn[t, i] - X[t, i]
        for j in range(NU):
            s = 0.0
            for i in range(NX):
                s += K[t, j, i] * dx[i]
            u = U[t, j] + alpha * k[t, j] + s
            Un[t, j] = min(max(u, 0.0), 1.0)
        step(pp, G, substeps, Xn[t], Un[t], Xn[t + 1])


@njit(cache=True, nogil=True)
def ilqr(pp, G, fs, si, alphas, x0, N, n_pad, wu, qlo, qhi, xt, hs, mult, pen, max_iterations,
         reg0, X, U, k_ff, K_fb, out):
    """Control-limited iLQR on one inner problem (ilqr.ilqr for one row).

    U (N, 6) the initial controls (clipped to [0, 1]) and the result; X (N+1, 4) written; k_ff (N, 6)
    the box-QP warm start and the result; K_fb (N, 6, 4) the last feedback gains.  out[0] = cost,
    out[1] = iterations, out[2] = converged, out[3] = final regularisation.
    """
    substeps = si[S_SUBSTEPS]
    bw = fs[F_BARRIER]
    for t in range(N):
        for j in range(NU):
            U[t, j] = min(max(U[t, j], 0.0), 1.0)
    _rollout(pp, G, substeps, x0, U, N, X)
    J = trajectory_cost(X, U, N, wu, qlo, qhi, bw, xt, hs, mult, pen)
    reg = reg0
    delta = 1.0
    d0 = fs[F_REG_FACTOR]
    converged = False
    iterations = 0
    K_fb[:, :, :] = 0.0
    fx = np.empty((N, NX, NX))
    fu = np.empty((N, NX, NU))
    kb = np.empty((N, NU))
    Xc = np.empty((N + 1, NX))
    Uc = np.empty((N, NU))
    stale = True
    for _ in range(max_iterations):
        if converged:
            break
        iterations += 1
        if stale:
            for t in range(N):
                linearize(pp, G, substeps, X[t], U[t], fx[t], fu[t])
            stale = False
        dV1, dV2 = backward_pass(fx, fu, X, U, N, wu, qlo, qhi, bw, xt, hs, mult, pen, reg, k_ff,
                                 si[S_QP_MAX_IT], fs[F_QP_TOL], kb, K_fb)
        k_ff[:, :] = kb
        # Tassa's gradient criterion, averaged over the reference's padded horizon.
        gsum = 0.0
        for t in range(N):
            mx = 0.0
            for j in range(NU):
                v = abs(kb[t, j]) / (abs(U[t, j]) + 1.0)
                if v > mx:
                    mx = v
            gsum += mx
        if gsum / n_pad < fs[F_TOL_GRAD] and reg < 1e-5:
            converged = True
            break
        found = False
        Jc = 0.0
        for a in range(alphas.size):
            alpha = alphas[a]
            _forward(pp, G, substeps, X, U, kb, K_fb, alpha, N, Xc, Uc)
            Jc = trajectory_cost(Xc, Uc, N, wu, qlo, qhi, bw, xt, hs, mult, pen)
            expected = -(alpha * dV1 + alpha * alpha * dV2)
            actual = J - Jc
            if expected > 0.0:
                z = actual / expected
            else:
                z = 1.0 if actual > 0.0 else -1.0
            if actual > 0.0 and z > fs[F_ARMIJO] and math.isfinite(Jc):
                found = True
                break
        if found:
            dJ = J - Jc
            X[:, :] = Xc
            U[:, :] = Uc
            J = Jc
            delta = min(1.0 / d0, delta / d0)
            reg = reg * delta if reg * delta > fs[F_REG_MIN] else 0.0
            if dJ < fs[F_TOL_REL] * abs(J) + fs[F_TOL_ABS]:
                converged = True
            stale = True
        else:
            delta = max(d0, delta * d0)
            reg = max(fs[F_REG_MIN], reg * delta)
            if reg > fs[F_REG_MAX]:
                converged = True
    out[0] = J
    out[1] = iterations
    out[2] = 1.0 if converged else 0.0
    out[3] = reg


@njit(cache=True, nogil=True)
def solve_al(pp, G, fs, si, alphas, x0, N, n_pad, wu, qlo, qhi, xt, hs, mult, pen, X, U, K, info):
    """The inner problem by iLQR on the augmented Lagrangian (ilqr.solve_augmented_lagrangian for one
    problem).  U (N, 6) initial controls and result, X (N+1, 4), K (N, 6, 4) written; mult (4,) and
    pen (1,) the warm start and final values; info[I_*] = cost, iterations, converged, |h|_inf."""
    max_iterations = si[S_MAX_IT]
    k_warm = np.zeros((N, NU))
    res = np.empty(4)
    reg = fs[F_REG_INIT]
    done = False
    stopped = False
    total = 0
    prev_norm = np.inf
    hnorm = 0.0
    h = np.empty(NX)
    for _ in range(si[S_AL_MAX_OUTER]):
        ilqr(pp, G, fs, si, alphas, x0, N, n_pad, wu, qlo, qhi, xt, hs, mult, pen[0],
             max_iterations, reg, X, U, k_warm, K, res)
        total += int(res[1])
        reg = min(res[3], fs[F_REG_INIT])
        hnorm = 0.0
        for i in range(NX):
            h[i] = hs[i] * (X[N, i] - xt[i])
            hnorm = max(hnorm, abs(h[i]))
        done = hnorm <= fs[F_CTOL] and res[2] > 0.0
        stopped = (not done) and total >= si[S_MAX_TOTAL]
        if done or stopped:
            break
        for i in range(NX):
            mult[i] += pen[0] * h[i]
        if hnorm > fs[F_AL_SHRINK] * prev_norm:
            pen[0] = min(pen[0] * fs[F_AL_GROWTH], fs[F_AL_PMAX])
        prev_norm = hnorm
    cost = res[0]
    if not done:
        # The multipliers changed after the last solve: the cost of the final controls under them.
        cost = trajectory_cost(X, U, N, wu, qlo, qhi, fs[F_BARRIER], xt, hs, mult, pen[0])
    info[I_COST] = cost
    info[I_ITER] = total
    info[I_CONV] = 1.0 if done else 0.0
    info[I_HNORM] = hnorm


# ---------------------------------------------------------------------------------------------------
# Plan summary (inner.solve_fixed_duration's task costs)
# ---------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline='always')
def _hand(pp, x):
    """(x, y, vx, vy) of the hand at planner state x (plant.hand_kinematics_single)."""
    l1, l2 = pp[P_L1], pp[P_L2]
    q1, w1 = x[0], x[2]
    q12 = x[0] + x[1]
    w12 = x[2] + x[3]
    c1, s1, c12, s12 = math.cos(q1), math.sin(q1), math.cos(q12), math.sin(q12)
    return (l1 * c1 + l2 * c12, l1 * s1 + l2 * s12,
            -l1 * s1 * w1 - l2 * s12 * w12, l1 * c1 * w1 + l2 * c12 * w12)


@njit(cache=True, nogil=True, inline='always')
def in_goal(pp, x, tx, ty):
    """True if planner state x (4,) is in the goal set of target (tx, ty) (arm_sim.task.in_goal)."""
    hx, hy, vx, vy = _hand(pp, x)
    dx = hx - tx
    dy = hy - ty
    return (dx * dx + dy * dy <= pp[P_GOAL_R] ** 2) and (vx * vx + vy * vy <= pp[P_GOAL_V] ** 2)


@njit(cache=True, nogil=True)
def summarize(pp, X, U, N, tx, ty, out):
    """Task costs of a plan: out = (effort E(N), reached, distance, speed, reach step K or 0,
    J_plan, J_episode) (inner.InnerResult)."""
    gamma, dtc, alpha, beta = pp[P_GAMMA], pp[P_DTC], pp[P_ALPHA], pp[P_BETA]
    effort = 0.0
    reach = 0
    eff_reach = 0.0
    for k in range(N):
        s = 0.0
        for j in range(NU):
            s += U[k, j] * U[k, j]
        effort += gamma ** k * s * dtc
        if reach == 0 and in_goal(pp, X[k + 1], tx, ty):
            reach = k + 1
            eff_reach = effort
    reached = in_goal(pp, X[N], tx, ty)
    hx, hy, vx, vy = _hand(pp, X[N])
    out[0] = effort
    out[1] = 1.0 if reached else 0.0
    out[2] = math.sqrt((hx - tx) ** 2 + (hy - ty) ** 2)
    out[3] = math.sqrt(vx * vx + vy * vy)
    out[4] = reach
    out[5] = alpha * effort - (beta * gamma ** (N - 1) if reached else 0.0)
    out[6] = alpha * eff_reach - beta * gamma ** (reach - 1) if reach > 0 else alpha * effort


@njit(cache=True, nogil=True)
def solve_batch(pp, G, fs, si, alphas, x0, xt, qlo, qhi, targets, n_steps, n_pad, disc, scale,
                U, mult, pen, X, K, info, summary):
    """solve_al and summarize for P problems in one call (padded arrays, problem p uses its first
    n_steps[p] steps): x0, xt (P, 4), qlo, qhi, targets (P, 2), n_steps (P,), disc (n_pad,) the
    discount gamma^k dt_c, scale (P,) E_s; U (P, n_pad, 6), mult (P, 4), pen (P, 1) in and out;
    X (P, n_pad+1, 4), K (P, n_pad, 6, 4), info (P, N_INFO), summary (P, 7) written."""
    hs = np.empty(NX)
    for i in range(NX):
        hs[i] = fs[F_HS0 + i]
    for p in range(n_steps.size):
        n = n_steps[p]
        wu = disc[:n] / scale[p]
        Xp = X[p, :n + 1]
        Up = U[p, :n]
        solve_al(pp, G, fs, si, alphas, x0[p], n, n_pad, wu, qlo[p], qhi[p], xt[p], hs, mult[p],
                 pen[p], Xp, Up, K[p, :n], info[p])
        summarize(pp, Xp, Up, n, targets[p, 0], targets[p, 1], summary[p])
