"""Compiled kernels of the XCSF learner in :mod:`xcsf_policy.xcsf` (numba ``njit(cache=True)``).

Everything sequential (the learning loop: matching, covering, RLS, fitness, GA, subsumption,
deletion) and the per-row sparse work of batched prediction runs here (with, for CEPS rollouts,
predict_params_fixed_kernel: rows whose leading inputs are fixed per group, matched on each
group's slice of the population without the GEMM); dense batched matching is
one float32 BLAS GEMM done by the caller (phi'(X) @ gemm_coefficients), after which each row
keeps the classifiers not certainly outside and recomputes d^2 directly for those within the
rounding band, so every path matches exactly like the direct formula. The notation is the one
of :mod:`xcsf_policy.xcsf`:

    n   inputs, m outputs, n1 = n + 1, K = n (n - 1) / 2 Givens angles
    nq  = n (n + 1) / 2 + n + 1 quadratic features phi(x) = (x_i x_j for i <= j, x, 1)
    N   slots (max_population), na active classifiers, stored in slots 0 .. na - 1
    thr = -ln(theta_m): classifier i matches x iff d_i^2(x) = |u|^2 <= thr,
          u = affine_i (x - c_i),  affine_i = diag(1 / s_i) R_i^T

The population is the tuple ``pop`` (slot is the leading axis of every array):

    0 centre (N, n)        1 stretch (N, n)        2 angles (N, K)
    3 affine (N, n, n)     cached diag(1/s) R^T
    4 qform (nq, N)        cached expanded form, d_i^2(x) = phi(x) . qform[:, i] (transposed:
                           the loop over classifiers vectorises, and X phi @ qform is a GEMM)
    5 qband (2, N)         rounding band of the expanded form at x:
                           qband[0, i] (n max(1, |x|_inf))^2 + qband[1, i]
    6 weights (N, m, n1)   7 gain (N, n1, n1)
    8 error (N,)           9 fitness (N,)           10 numerosity (N,) int64
    11 experience (N,) int64                        12 setsize (N,)
    13 timestamp (N,) int64

``counters`` is int64 [n_active, time, numerosity_sum]; ``fp``/``ip`` hold the float and integer
parameters at the F_* / I_* indices below. ``dims`` = ((0,) * n, (0,) * m): the hot kernels read
n and m as tuple lengths, which numba knows at compile time (one specialisation per (n, m),
cached), so their small loops get fully unrolled (about 2x faster than with run-time bounds).
"""

import math

import numpy as np
from numba import njit

F_BETA = 0
F_EPS0 = 1
F_ALPHA = 2
F_NU = 3
F_DELTA = 4
F_FITNESS_INIT = 5
F_CHILD_FITNESS = 6
F_S_MIN = 7
F_COVER_RANGE = 8
F_THR = 9
F_P0 = 10
F_FORGET = 11
F_TOURNAMENT = 12
F_MUTATION = 13
F_CROSSOVER = 14
F_CENTRE_STEP = 15
F_STRETCH_STEP = 16
N_FPARAMS = 17

I_MAX_POP = 0
I_THETA_DEL = 1
I_THETA_GA = 2
I_THETA_SUB = 3
I_SUBSUMPTION = 4
I_ROTATING = 5
I_INHERIT_GAIN = 6
I_ERROR_BEFORE = 7
N_IPARAMS = 8

C_ACTIVE = 0
C_TIME = 1
C_NUMSUM = 2

# Relative width of the band around thr inside which the expanded quadratic form is not trusted and
# d^2 is recomputed directly: ~2000x the rounding-error bound of a 28-term dot product.
BAND_RTOL = 2e-11
# The band of a float32 GEMM (inputs rounded to float32, ~30-term float32 sums: error bound
# ~2e-6 of the terms' magnitude), relative to the float64 band (5x margin), plus a floor
# F32_BAND_FLOOR (1 + thr) for the rounding of the folded constant.
F32_BAND_SCALE = 1e6
F32_BAND_FLOOR = 1e-5
# Largest |qform| entry for which the float32 GEMM is used (far from float32 overflow).
F32_MAX_QFORM = 1e30
# Subsumption containment tolerance on the normalised squared distance (boundary at 1).
CONTAIN_TOL = 1e-12


@njit(cache=True)
def rotation_into(angles, out):
    """Write R = G(0,1)(a_0) G(0,2)(a_1) ... G(n-2,n-1)(a_{K-1}) into out (n, n).

    G(i,j)(a) is the identity except G_ii = G_jj = cos a, G_ij = -sin a, G_ji = sin a; the pairs
    (i < j) run in lexicographic order, angle k belongs to the k-th pair.
    """
    n = out.shape[0]
    for r in range(n):
        for q in range(n):
            out[r, q] = 0.0
        out[r, r] = 1.0
    k = 0
    for i in range(n - 1):
        for j in range(i + 1, n):
            co = math.cos(angles[k])
            si = math.sin(angles[k])
            for r in range(n):
                a = out[r, i]
                b = out[r, j]
                out[r, i] = co * a + si * b
                out[r, j] = co * b - si * a
            k += 1


@njit(cache=True)
def set_condition(pop, slot, c, s, ang, rot):
    """Store condition (c, s, ang) in slot and rebuild its cached affine map and quadratic form."""
    centre = pop[0]
    stretch = pop[1]
    angles = pop[2]
    affine = pop[3]
    qform = pop[4]
    qband = pop[5]
    n = c.shape[0]
    for j in range(n):
        centre[slot, j] = c[j]
        stretch[slot, j] = s[j]
    for k in range(ang.shape[0]):
        angles[slot, k] = ang[k]
    rotation_into(ang, rot)
    sumsq = 0.0
    for k in range(n):
        inv = 1.0 / s[k]
        for j in range(n):
            v = rot[j, k] * inv  # affine = diag(1/s) R^T
            affine[slot, k, j] = v
            sumsq += v * v
    # d^2 = (x - c)^T H (x - c), H = affine^T affine
    q = 0
    for i in range(n):
        for j in range(i, n):
            h = 0.0
            for k in range(n):
                h += affine[slot, k, i] * affine[slot, k, j]
            qform[q, slot] = h if i == j else 2.0 * h
            q += 1
    for i in range(n):
        hc = 0.0
        for j in range(n):
            h = 0.0
            for k in range(n):
                h += affine[slot, k, i] * affine[slot, k, j]
            hc += h * c[j]
        qform[q + i, slot] = -2.0 * hc  # linear term -2 H c
    cc = 0.0
    for k in range(n):
        v = 0.0
        for j in range(n):
            v += affine[slot, k, j] * c[j]
        cc += v * v
    qform[q + n, slot] = cc  # constant term c^T H c = |affine c|^2
    c1 = 0.0
    for j in range(n):
        c1 += abs(c[j])
    # |sum of terms| <= |H|_F (|x|_1 + |c|_1)^2 <= 2 |H|_F ((n |x|_inf)^2 + |c|_1^2)
    qband[0, slot] = BAND_RTOL * sumsq
    qband[1, slot] = BAND_RTOL * sumsq * (c1 + 1.0) ** 2


@njit(cache=True)
def rebuild_caches(pop, na):
    """Recompute affine and qform of slots 0 .. na-1 from centre, stretch and angles."""
    n = pop[0].shape[1]
    rot = np.empty((n, n))
    c = np.empty(n)
    s = np.empty(n)
    a = np.empty(pop[2].shape[1])
    for i in range(na):
        c[:] = pop[0][i]
        s[:] = pop[1][i]
        a[:] = pop[2][i]
        set_condition(pop, i, c, s, a, rot)


@njit(cache=True, inline='always')
def copy_slot(pop, src, dst):
    """Copy every array row of slot src into slot dst."""
    pop[0][dst] = pop[0][src]
    pop[1][dst] = pop[1][src]
    pop[2][dst] = pop[2][src]
    pop[3][dst] = pop[3][src]
    for q in range(pop[4].shape[0]):
        pop[4][q, dst] = pop[4][q, src]
    pop[5][0, dst] = pop[5][0, src]
    pop[5][1, dst] = pop[5][1, src]
    pop[6][dst] = pop[6][src]
    pop[7][dst] = pop[7][src]
    pop[8][dst] = pop[8][src]
    pop[9][dst] = pop[9][src]
    pop[10][dst] = pop[10][src]
    pop[11][dst] = pop[11][src]
    pop[12][dst] = pop[12][src]
    pop[13][dst] = pop[13][src]


@njit(cache=True, inline='always')
def d2_direct(affine, centre, i, x, dx, thr, dims):
    """d_i^2(x) = |affine_i (x - c_i)|^2, summed axis by axis; stops early once it exceeds thr.

    The partial sums only grow, so the returned value is <= thr exactly when the full sum is.
    """
    n = len(dims[0])
    for j in range(n):
        dx[j] = x[j] - centre[i, j]
    d2 = 0.0
    for k in range(n):
        v = 0.0
        for j in range(n):
            v += affine[i, k, j] * dx[j]
        d2 += v * v
        if d2 > thr:
            break
    return d2


@njit(cache=True, inline='always')
def _band_radius(x, dims):
    """r = (n max(1, |x|_inf))^2, the input factor of the rounding band."""
    n = len(dims[0])
    mx = 1.0
    for j in range(n):
        if abs(x[j]) > mx:
            mx = abs(x[j])
    return (n * mx) ** 2


@njit(cache=True, inline='always')
def f32_band(qb0, qb1, r, thr):
    """Rounding band of d^2 - thr summed by the float32 GEMM (see gemm_coefficients)."""
    return F32_BAND_SCALE * (qb0 * r + qb1) + F32_BAND_FLOOR * (1.0 + thr)


@njit(cache=True)
def quad_features(X, out, dims):
    """phi(x) = (x_i x_j for i <= j, x, 1) and r for each row: X (B, n) -> out (B, nq + 1).

    r = (n max(1, |x|_inf))^2 multiplies the band coefficient of gemm_coefficients.
    """
    B = X.shape[0]
    n = len(dims[0])
    for b in range(B):
        q = 0
        for i in range(n):
            for j in range(i, n):
                out[b, q] = X[b, i] * X[b, j]
                q += 1
        for i in range(n):
            out[b, q + i] = X[b, i]
        out[b, q + n] = 1.0
        out[b, q + n + 1] = _band_radius(X[b], dims)


@njit(cache=True)
def gemm_coefficients(qform, qband, na, thr, out):
    """Float32 GEMM coefficients out (nq + 1, na): phi'(x) . out[:, i] = d_i^2 - thr - band_i.

    The constant row absorbs -thr - F32_BAND_SCALE qband[1, i] - floor and the last row is
    -F32_BAND_SCALE qband[0, i] (times r), so a row of the GEMM is <= 0 for every classifier
    not certainly outside, and a plain sign test selects the candidates.
    """
    nq = qform.shape[0]
    for k in range(nq - 1):
        for i in range(na):
            out[k, i] = qform[k, i]
    for i in range(na):
        out[nq - 1, i] = qform[nq - 1, i] - thr - f32_band(0.0, qband[1, i], 0.0, thr)
        out[nq, i] = -F32_BAND_SCALE * qband[0, i]


@njit(cache=True, inline='always')
def quad_d2(x, qform, na, phi, d2, dims):
    """Expanded-form d_i^2(x) for i < na into d2 (phi (nq,) is scratch)."""
    n = len(dims[0])
    q = 0
    for i in range(n):
        for j in range(i, n):
            phi[q] = x[i] * x[j]
            q += 1
    for i in range(n):
        phi[q + i] = x[i]
    nq = q + n + 1
    for i in range(na):
        d2[i] = qform[nq - 1, i]  # times phi = 1
    for k in range(nq - 1):
        pk = phi[k]
        for i in range(na):
            d2[i] += pk * qform[k, i]


@njit(cache=True, inline='always')
def select_matching(x, d2, centre, affine, qband, na, thr, idx, dx, dims):
    """Write to idx the i < na with d_i^2(x) <= thr, given float64 expanded-form values d2.

    Values within the rounding band of thr are recomputed directly (d2_direct), so the result
    is that of the direct formula. Returns the count.
    """
    r = _band_radius(x, dims)
    qb0 = qband[0]
    qb1 = qband[1]
    cnt = 0
    for i in range(na):  # candidates: not certainly outside (hot loop, free of calls and branches)
        idx[cnt] = i
        cnt += not d2[i] - thr > qb0[i] * r + qb1[i]
    kept = 0
    for q in range(cnt):
        i = idx[q]
        e = d2[i] - thr
        if not e < -(qb0[i] * r + qb1[i]):
            e = d2_direct(affine, centre, i, x, dx, thr, dims) - thr  # in the band: recompute
        if e <= 0.0:
            idx[kept] = i
            kept += 1
    return kept


@njit(cache=True, inline='always')
def select_matching_gemm(x, g, centre, affine, qband, na, thr, idx, dx, dims):
    """Like select_matching, from a float32 GEMM row g[i] = d_i^2 - thr - band_i (f32_band)."""
    cnt = 0
    for i in range(na):  # candidates: a sign test (branch-free: each i is written, kept if it passes)
        idx[cnt] = i
        cnt += not g[i] > 0.0
    r = _band_radius(x, dims)
    kept = 0
    for q in range(cnt):
        i = idx[q]
        band = f32_band(qband[0, i], qband[1, i], r, thr)
        if not g[i] + band < -band:
            if d2_direct(affine, centre, i, x, dx, thr, dims) > thr:  # in the band: recompute
                continue
        idx[kept] = i
        kept += 1
    return kept


@njit(cache=True, inline='always')
def _row_match(X, b, G, use_gemm, pop_cond, na, thr, ws, dims):
    """Matched classifiers of row b of X into ws[0]; returns their count.

    use_gemm: G[b] (float32) is row b of the GEMM phi'(X) gemm_coefficients; otherwise the
    expanded form is summed here in float64. pop_cond = (centre, affine, qform, qband);
    ws = (idx (na,), dx (n,), phi (nq,), d2 (na,)).
    """
    centre, affine, qform, qband = pop_cond
    idx, dx, phi, d2 = ws
    if use_gemm:
        return select_matching_gemm(X[b], G[b], centre, affine, qband, na, thr, idx, dx, dims)
    quad_d2(X[b], qform, na, phi, d2, dims)
    return select_matching(X[b], d2, centre, affine, qband, na, thr, idx, dx, dims)


@njit(cache=True)
def _row_workspace(n, nq, na):
    """Scratch of _row_match: (idx (na,), dx (n,), phi (nq,), d2 (na,))."""
    return (np.empty(max(na, 1), np.int64), np.empty(n), np.empty(nq), np.empty(max(na, 1)))


@njit(cache=True, inline='always')
def _fitness_norm(idx, cnt, fitness):
    """(plain, norm) of a match set of cnt > 0: the prediction's divisor sum_i F_i, or (if every
    matched fitness is 0) cnt with plain weights."""
    fsum = 0.0
    for q in range(cnt):
        fsum += fitness[idx[q]]
    plain = not fsum > 0.0
    return plain, (cnt if plain else fsum)


@njit(cache=True, inline='always')
def _weighted_prediction(x, idx, cnt, centre, W, s, fitness, out, z, dims):
    """out (m,) = sum_i F_i W_i z_i / sum_i F_i over the cnt matched i; zeros if none.

    W (S, N m n1): row s holds every W_i (m, n1) in C order; z_i = (1, x - c_i) (z (n1,) is
    scratch). If every matched fitness is 0 the plain mean is used.
    """
    n = len(dims[0])
    m = len(dims[1])
    n1 = n + 1
    for k in range(m):
        out[k] = 0.0
    if cnt == 0:
        return
    plain, norm = _fitness_norm(idx, cnt, fitness)
    Ws = W[s]
    z[0] = 1.0
    for q in range(cnt):
        i = idx[q]
        f = 1.0 if plain else fitness[i]
        for j in range(n):
            z[j + 1] = x[j] - centre[i, j]
        base = i * m * n1
        for k in range(m):
            p = 0.0
            for j in range(n1):
                p += Ws[base + k * n1 + j] * z[j]
            out[k] += f * p
    for k in range(m):
        out[k] /= norm


@njit(cache=True, inline='always')
def f32_gemv(x, coef, phi, g, dims):
    """g (na,) float32 = phi'(x) @ coef: one row of the GEMM of XCSF._gemm_chunks, summed here.

    The float32 sums carry the same rounding-error bound as the GEMM's, so select_matching_gemm
    applies to g unchanged. The coefficients (nq + 1, na) are read once, in order.
    """
    n = len(dims[0])
    na = g.shape[0]
    q = 0
    for i in range(n):
        for j in range(i, n):
            phi[q] = x[i] * x[j]
            q += 1
    for i in range(n):
        phi[q + i] = x[i]
    phi[q + n] = 1.0
    phi[q + n + 1] = _band_radius(x, dims)
    for i in range(na):
        g[i] = 0.0
    for k in range(coef.shape[0]):
        pk = phi[k]
        for i in range(na):
            g[i] += pk * coef[k, i]


@njit(cache=True, nogil=True)
def predict_gemv_kernel(X, coef, centre, affine, qband, W, fitness, na, thr, out, dims):
    """predict_kernel for a few rows: each matched from its own float32 GEMV (f32_gemv)."""
    n = X.shape[1]
    idx = np.empty(max(na, 1), np.int64)
    dx = np.empty(n)
    z = np.empty(n + 1)
    phi = np.empty(coef.shape[0], np.float32)
    g = np.empty(na, np.float32)
    Wf = W.reshape((1, W.size))
    for b in range(X.shape[0]):
        f32_gemv(X[b], coef, phi, g, dims)
        cnt = select_matching_gemm(X[b], g, centre, affine, qband, na, thr, idx, dx, dims)
        _weighted_prediction(X[b], idx, cnt, centre, Wf, 0, fitness, out[b], z, dims)


@njit(cache=True, nogil=True)
def policy_command_kernel(s, scal, relative, coef, centre, affine, qband, W, fitness, na, thr,
                          out, dims):
    """One policy command into out (6,) from the state s = (q1, q2, w1, w2, tx, ty).

    The inputs are xcsf_policy.policy.Features.single's, in its order and scalar arithmetic
    (scal = (l1, l2, cx, cy, hx, hy, error_gain, velocity_bound)); the prediction is
    predict_gemv_kernel's, clipped to [0, 1]. Returns False (out untouched) if an input is not
    finite.
    """
    l1, l2, cx, cy, hx, hy, gain, vb = (scal[0], scal[1], scal[2], scal[3], scal[4], scal[5],
                                        scal[6], scal[7])
    q1 = s[0]
    q12 = s[0] + s[1]
    x = np.empty(6)
    x[0] = (s[4] - cx) / hx
    x[1] = (s[5] - cy) / hy
    x[2] = (l1 * math.cos(q1) + l2 * math.cos(q12) - cx) / hx
    x[3] = (l1 * math.sin(q1) + l2 * math.sin(q12) - cy) / hy
    x[4] = s[2] / vb
    x[5] = s[3] / vb
    if relative:
        x[0] = (x[0] - x[2]) * gain
        x[1] = (x[1] - x[3]) * gain
    for j in range(6):
        if not math.isfinite(x[j]):
            return False
    res = np.zeros((1, out.shape[0]))
    predict_gemv_kernel(x.reshape((1, 6)), coef, centre, affine, qband, W, fitness, na, thr,
                        res, dims)
    for k in range(out.shape[0]):
        out[k] = min(max(res[0, k], 0.0), 1.0)
    return True


@njit(cache=True, nogil=True)
def predict_kernel(X, G, use_gemm, pop_cond, W, fitness, na, thr, out, dims):
    """Fitness-weighted prediction for each row of X (B, n) into out (B, m); W (N, m, n1)."""
    ws = _row_workspace(X.shape[1], pop_cond[2].shape[0], na)
    z = np.empty(X.shape[1] + 1)
    Wf = W.reshape((1, W.size))
    for b in range(X.shape[0]):
        cnt = _row_match(X, b, G, use_gemm, pop_cond, na, thr, ws, dims)
        _weighted_prediction(X[b], ws[0], cnt, pop_cond[0], Wf, 0, fitness, out[b], z, dims)


@njit(cache=True, nogil=True)
def predict_params_kernel(X, G, use_gemm, sample_index, thetas, pop_cond, fitness, na, thr,
                          out, dims):
    """Like predict_kernel, row b using weights thetas[sample_index[b]] (S, na m n1)."""
    ws = _row_workspace(X.shape[1], pop_cond[2].shape[0], na)
    z = np.empty(X.shape[1] + 1)
    for b in range(X.shape[0]):
        cnt = _row_match(X, b, G, use_gemm, pop_cond, na, thr, ws, dims)
        _weighted_prediction(X[b], ws[0], cnt, pop_cond[0], thetas, sample_index[b], fitness,
                             out[b], z, dims)


# ---------------------------------------------------------------------------------------------------
# Prediction with fixed leading inputs (CEPS rollouts: the target inputs of an episode never change)
# ---------------------------------------------------------------------------------------------------
# Relative width of the band around thr inside which the sliced expanded form (slice_select) is not
# trusted and d^2 is recomputed directly: as BAND_RTOL, ~1e5 x the rounding-error bound of the form
# and of the direct formula, times the bound on their terms (XCSF.fixed_input_index).
SLICE_RTOL = 2e-11
# Most rows per block of predict_params_fixed_kernel (they share one candidate selection): blocks
# of fewer rows have smaller bounding boxes, so fewer candidates per row, but more selections
# (measured on GCEPS batches, 101 rows per group: 16 to 128 rows within 10 %, 64 the fastest).
FIXED_BLOCK = 64


@njit(cache=True, inline='always')
def _reserve(buf, used, need):
    """buf, or a larger copy of its first used entries, with room for need more."""
    if used + need <= buf.shape[0]:
        return buf
    grown = np.empty(2 * buf.shape[0] + need, buf.dtype)
    grown[:used] = buf[:used]
    return grown


@njit(cache=True, inline='always')
def free_features(x, phi, dims, fdims):
    """phi (nc,) = (y_a y_b for a <= b, y, 1) of the free inputs y = x[nf:]; returns |y|^2."""
    n = len(dims[0])
    nf = len(fdims)
    q = 0
    r2 = 0.0
    for a in range(nf, n):
        r2 += x[a] * x[a]
        for b in range(a, n):
            phi[q] = x[a] * x[b]
            q += 1
    for a in range(nf, n):
        phi[q] = x[a]
        q += 1
    phi[q] = 1.0
    return r2


@njit(cache=True, inline='always')
def block_candidates(X, rows, e0, e1, box, coef, band, cand, ws, dims, fdims):
    """Copy the candidates e0 <= e < e1 whose box (box[2a, e], box[2a+1, e]: lower and upper
    bound of free input a) meets the bounding box of the rows X[rows] into the block arrays of
    ws = (inside, sel, bcoef (., nc), bband (2, .), bcand, ylo, yhi); returns their count."""
    n = len(dims[0])
    nf = len(fdims)
    nc = coef.shape[1]
    inside, sel, bcoef, bband, bcand, ylo, yhi = ws
    for a in range(n - nf):
        ylo[a] = X[rows[0], nf + a]
        yhi[a] = ylo[a]
    for u in range(1, rows.shape[0]):
        for a in range(n - nf):
            v = X[rows[u], nf + a]
            ylo[a] = min(ylo[a], v)
            yhi[a] = max(yhi[a], v)
    for e in range(e0, e1):  # branch-free: the loop vectorises
        ok = True
        for a in range(n - nf):
            ok &= box[2 * a, e] <= yhi[a]
            ok &= box[2 * a + 1, e] >= ylo[a]
        inside[e - e0] = ok
    nsel = 0
    for e in range(e0, e1):
        sel[nsel] = e
        nsel += inside[e - e0]
    for q in range(nsel):
        e = sel[q]
        for k in range(nc):
            bcoef[q, k] = coef[e, k]
        bband[0, q] = band[e, 0]
        bband[1, q] = band[e, 1]
        bcand[q] = cand[e]
    return nsel


@njit(cache=True, inline='always')
def slice_select(x, g, r2, nsel, bcand, bband, centre, affine, thr, idx, near, dx, dims):
    """Matched classifiers among the nsel candidates bcand[:nsel] (ascending) into idx; the count.

    g[q] = f - thr - band, f the expanded form of candidate q's d^2 on the slice at x (see
    fixed_input_index), band = bband[0, q] + bband[1, q] |x[nf:]|^2 (r2) a bound on its
    rounding error and that of the direct formula: values within the band of thr are
    recomputed directly (d2_direct), so the result is that of the direct formula. The
    candidates not certainly outside (g <= 0) are listed (near, branch free) before the few of
    them are looked at.
    """
    cnt = 0
    for q in range(nsel):
        near[cnt] = q
        cnt += not g[q] > 0.0
    kept = 0
    for c in range(cnt):
        q = near[c]
        if not g[q] < -2.0 * (bband[0, q] + bband[1, q] * r2):  # f - thr within the band
            if d2_direct(affine, centre, bcand[q], x, dx, thr, dims) > thr:
                continue
        idx[kept] = bcand[q]
        kept += 1
    return kept


@njit(cache=True, nogil=True)
def predict_params_fixed_kernel(X, group, gvals, ptr, cand, coef, band, box, sample_index,
                                thetas, pop_cond, fitness, na, thr, out, dims, fdims):
    """predict_params_kernel for rows whose first nf inputs are fixed per group.

    Matching goes group by group: the rows of group g whose first nf inputs equal gvals[g]
    exactly, sorted by their first free input, are split into blocks of at most FIXED_BLOCK
    rows. A block keeps those of the group's candidates e in ptr[g]:ptr[g+1] (classifier
    cand[e], ascending) whose box (see block_candidates) meets the block's bounding box; one
    small GEMM gives d^2 - thr - band of every (row, kept candidate) (coef[e] (nc + 1,): the
    coefficients of free_features and |y|^2, see fixed_input_index) and slice_select matches
    each row exactly. Any other row (inputs differ from its group's values, or group out of
    range) is matched on the full float64 expanded form (select_matching). The predictions
    are made afterwards, in row order (thetas (S, na m n1) as in predict_params_kernel): the
    rows of one parameter vector, consecutive in a CEPS batch, then read its weights one after
    the other (and the matching may visit the rows in any order). Returns the number of rows
    matched on the full form.
    """
    n = len(dims[0])
    nf = len(fdims)
    ny = n - nf
    ng = gvals.shape[0]
    nc = coef.shape[1] - 1
    B = X.shape[0]
    ws = _row_workspace(n, pop_cond[2].shape[0], na)
    idx, dx = ws[0], ws[1]
    centre = pop_cond[0]
    affine = pop_cond[1]
    nog = np.zeros((1, 1), dtype=np.float32)
    # Rows by group (a counting sort); the others are matched at once.
    first = np.zeros(ng + 1, np.int64)
    own = np.empty(B, np.bool_)
    for b in range(B):
        g = group[b]
        ok = g >= 0 and g < ng
        if ok:
            for j in range(nf):
                if X[b, j] != gvals[g, j]:
                    ok = False
        own[b] = ok
        if ok:
            first[g + 1] += 1
    for g in range(ng):
        first[g + 1] += first[g]
    fill = first[:ng].copy()
    members = np.empty(first[ng], np.int64)
    # The match set of row b: midx[mstart[b]:mstart[b] + mcnt[b]], ascending.
    mstart = np.empty(B, np.int64)
    mcnt = np.empty(B, np.int64)
    midx = np.empty(8 * B + na, np.int64)
    used = 0
    fallback = 0
    for b in range(B):
        if own[b]:
            members[fill[group[b]]] = b
            fill[group[b]] += 1
            continue
        fallback += 1
        cnt = _row_match(X, b, nog, False, pop_cond, na, thr, ws, dims)
        midx = _reserve(midx, used, cnt)
        midx[used:used + cnt] = idx[:cnt]
        mstart[b] = used
        mcnt[b] = cnt
        used += cnt
    most = 1
    for g in range(ng):
        most = max(most, ptr[g + 1] - ptr[g])
    bws = (np.empty(most, np.bool_), np.empty(most, np.int64), np.empty((most, nc + 1)),
           np.empty((2, most)), np.empty(most, np.int64), np.empty(ny), np.empty(ny))
    bcoef, bband, bcand = bws[2], bws[3], bws[4]
    near = np.empty(most, np.int64)
    feats = np.empty((FIXED_BLOCK, nc + 1))
    r2 = np.empty(FIXED_BLOCK)
    key = np.empty(max(first[ng], 1))
    for g in range(ng):
        nr = first[g + 1] - first[g]
        if nr == 0:
            continue
        rows = members[first[g]:first[g + 1]]
        for u in range(nr):
            key[u] = X[rows[u], nf]
        rows = rows[np.argsort(key[:nr])]  # neighbours in one block: smaller bounding boxes
        nblocks = (nr + FIXED_BLOCK - 1) // FIXED_BLOCK
        t = 0
        for blk in range(1, nblocks + 1):
            stop = nr * blk // nblocks  # blocks of equal sizes
            nsel = block_candidates(X, rows[t:stop], ptr[g], ptr[g + 1], box, coef, band, cand,
                                    bws, dims, fdims)
            midx = _reserve(midx, used, (stop - t) * nsel)
            for u in range(t, stop):
                r2[u - t] = free_features(X[rows[u]], feats[u - t], dims, fdims)
                feats[u - t, nc] = r2[u - t]
            G = np.dot(feats[:stop - t], bcoef[:nsel].T)  # (rows, nsel): d^2 - thr - band
            for u in range(t, stop):
                b = rows[u]
                cnt = slice_select(X[b], G[u - t], r2[u - t], nsel, bcand, bband, centre, affine,
                                   thr, midx[used:], near, dx, dims)
                mstart[b] = used
                mcnt[b] = cnt
                used += cnt
            t = stop
    z = np.empty(n + 1)
    for b in range(B):
        _weighted_prediction(X[b], midx[mstart[b]:], mcnt[b], centre, thetas, sample_index[b],
                             fitness, out[b], z, dims)
    return fallback


@njit(cache=True)
def match_kernel(X, G, use_gemm, pop_cond, na, thr, mask, dims):
    """mask (B, na) bool: classifier i matches row b."""
    ws = _row_workspace(X.shape[1], pop_cond[2].shape[0], na)
    for b in range(X.shape[0]):
        cnt = _row_match(X, b, G, use_gemm, pop_cond, na, thr, ws, dims)
        for q in range(cnt):
            mask[b, ws[0][q]] = True


@njit(cache=True)
def contains(centre_p, affine_p, stretch_p, c, s, ang, thr, rot):
    """True if the child ellipsoid (c, s, ang) lies inside the parent ellipsoid (certified).

    Child region: c + sqrt(thr) R diag(s) u, |u| <= 1. It is inside the parent iff
    max_{|u|<=1} |a + M u|^2 <= 1 with a = affine_p (c - c_p) / sqrt(thr),
    M = affine_p R diag(s). With H = M^T M = V diag(h) V^T and g' = V^T M^T a, the maximum equals
    min over lam > max(h) of D(lam) = |a|^2 + lam + sum_k g'_k^2 / (lam - h_k) (trust-region
    duality); D is convex and bounds the maximum from above at every lam, so bisection on
    D' = 1 - sum_k g'_k^2 / (lam - h_k)^2 certifies containment when some D(lam) <= 1.
    """
    n = c.shape[0]
    lv = 0.0
    for k in range(n):
        lv += math.log(s[k]) - math.log(stretch_p[k])
    if lv > 1e-12:
        return False  # child volume larger than the parent's
    rotation_into(ang, rot)
    r = math.sqrt(thr)
    a = np.empty(n)
    for k in range(n):
        v = 0.0
        for j in range(n):
            v += affine_p[k, j] * (c[j] - centre_p[j])
        a[k] = v / r
    M = np.empty((n, n))
    for k in range(n):
        for q in range(n):
            v = 0.0
            for j in range(n):
                v += affine_p[k, j] * rot[j, q]
            M[k, q] = v * s[q]
    H = M.T @ M
    g = M.T @ a
    h, V = np.linalg.eigh(H)
    gp = V.T @ g
    aa = 0.0
    gn = 0.0
    for k in range(n):
        aa += a[k] * a[k]
        gn += g[k] * g[k]
    gn = math.sqrt(gn)
    hmax = h[n - 1]
    if gn == 0.0:
        return aa + hmax <= 1.0 + CONTAIN_TOL
    lo = hmax
    hi = hmax + gn
    best = np.inf
    lam = hi
    for _ in range(200):
        phi = 0.0
        dval = aa + lam
        for k in range(n):
            den = lam - h[k]
            if den <= 0.0:
                phi = np.inf
                dval = np.inf
                break
            phi += gp[k] * gp[k] / (den * den)
            dval += gp[k] * gp[k] / den
        if dval < best:
            best = dval
        if best <= 1.0 + CONTAIN_TOL:
            return True
        if phi > 1.0:
            lo = lam
        else:
            hi = lam
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        lam = mid
    return best <= 1.0 + CONTAIN_TOL


@njit(cache=True, inline='always')
def deletion_votes_into(pop, na, numsum, fp, ip, votes):
    """votes[i] = setsize_i num_i, times meanF / (F_i / num_i) if experienced and unfit.

    meanF = sum F / sum num; a classifier is unfit when F_i / num_i < delta meanF and
    experience_i > theta_del. The boost is capped at 1e12 so that F_i = 0 stays finite.
    Returns the sum of the votes.
    """
    fitness = pop[9]
    num = pop[10]
    exp_ = pop[11]
    setsize = pop[12]
    fsum = 0.0
    for i in range(na):
        fsum += fitness[i]
    meanf = fsum / numsum
    delta = fp[F_DELTA]
    theta_del = ip[I_THETA_DEL]
    total = 0.0
    for i in range(na):
        v = setsize[i] * num[i]
        if exp_[i] > theta_del and fitness[i] < delta * meanf * num[i]:
            v *= meanf / max(fitness[i] / num[i], 1e-12 * meanf)
        votes[i] = v
        total += v
    return total


@njit(cache=True, inline='always')
def _delete_one(pop, counters, fp, ip, rng, votes):
    """Roulette deletion of one micro-classifier. Returns (slot, removed, moved_from).

    removed: the macro-classifier in slot vanished; moved_from: the slot whose content was moved
    into slot to keep the active slots packed (-1 if none).
    """
    na = counters[C_ACTIVE]
    num = pop[10]
    total = deletion_votes_into(pop, na, counters[C_NUMSUM], fp, ip, votes)
    pick = na - 1
    if total > 0.0 and np.isfinite(total):
        r = rng.random() * total
        acc = 0.0
        for i in range(na):
            acc += votes[i]
            if acc > r:
                pick = i
                break
    else:
        pick = min(int(rng.random() * na), na - 1)
    counters[C_NUMSUM] -= 1
    if num[pick] > 1:
        num[pick] -= 1
        return pick, False, -1
    last = na - 1
    counters[C_ACTIVE] = last
    if pick != last:
        copy_slot(pop, last, pick)
        return pick, True, last
    return pick, True, -1


@njit(cache=True, inline='always')
def _make_room(pop, counters, fp, ip, rng, votes, t1, t2):
    """Delete until one more micro-classifier fits; returns tracked slots t1, t2 (-1 = gone)."""
    while counters[C_NUMSUM] >= ip[I_MAX_POP]:
        slot, removed, moved = _delete_one(pop, counters, fp, ip, rng, votes)
        if removed:
            if t1 == slot:
                t1 = -1
            elif t1 == moved:
                t1 = slot
            if t2 == slot:
                t2 = -1
            elif t2 == moved:
                t2 = slot
    return t1, t2


@njit(cache=True)
def _insert(pop, counters, c, s, ang, w, gain_v, err, fit, setsize_v, t, rot):
    """Add one micro-classifier: numerosity + 1 of an identical condition, else a new slot."""
    centre = pop[0]
    stretch = pop[1]
    angles = pop[2]
    n = c.shape[0]
    nk = ang.shape[0]
    na = counters[C_ACTIVE]
    for i in range(na):
        same = True
        for j in range(n):
            if centre[i, j] != c[j] or stretch[i, j] != s[j]:
                same = False
                break
        if same:
            for k in range(nk):
                if angles[i, k] != ang[k]:
                    same = False
                    break
        if same:
            pop[10][i] += 1
            counters[C_NUMSUM] += 1
            return i
    slot = na
    set_condition(pop, slot, c, s, ang, rot)
    pop[6][slot] = w
    pop[7][slot] = gain_v
    pop[8][slot] = err
    pop[9][slot] = fit
    pop[10][slot] = 1
    pop[11][slot] = 0
    pop[12][slot] = setsize_v
    pop[13][slot] = t
    counters[C_ACTIVE] = na + 1
    counters[C_NUMSUM] += 1
    return slot


@njit(cache=True, inline='always')
def _reset_gain(out, p0):
    """out (n1, n1) = p0 I."""
    for a in range(out.shape[0]):
        for b in range(out.shape[1]):
            out[a, b] = p0 if a == b else 0.0


@njit(cache=True, inline='always')
def _rls_update(i, x, y, pop, lam, before, z, pz, g, dims):
    """Rank-1 RLS step of classifier i on (x, y); returns sum_k |y_k - W_i z|.

    The error is that of the model after the step, or before it if before is True.

    g = P z / (lam + z^T P z);  W <- W + (y - W z) g^T;  P <- (P - g z^T P) / lam.
    """
    centre = pop[0]
    W = pop[6]
    P = pop[7]
    n = len(dims[0])
    m = len(dims[1])
    n1 = n + 1
    z[0] = 1.0
    for j in range(n):
        z[j + 1] = x[j] - centre[i, j]
    denom = lam
    for a in range(n1):
        v = 0.0
        for b in range(n1):
            v += P[i, a, b] * z[b]
        pz[a] = v
        denom += z[a] * v
    for a in range(n1):
        g[a] = pz[a] / denom
    err = 0.0
    for k in range(m):
        p = 0.0
        for j in range(n1):
            p += W[i, k, j] * z[j]
        e = y[k] - p
        p = 0.0
        for j in range(n1):
            W[i, k, j] += e * g[j]
            p += W[i, k, j] * z[j]
        err += abs(e) if before else abs(y[k] - p)
    for a in range(n1):
        for b in range(a, n1):
            v = (P[i, a, b] - g[a] * pz[b]) / lam
            P[i, a, b] = v
            P[i, b, a] = v
    return err


@njit(cache=True)
def _update_fitness(mset, nm, pop, fp, logk):
    """F_i <- F_i + beta (kappa_i num_i / sum_M kappa num - F_i) over the match set.

    kappa = 1 if eps <= eps0 else alpha (eps / eps0)^-nu, evaluated in logs relative to the
    largest kappa of the set (the ratio is unchanged and nothing underflows to 0/0).
    """
    eps = pop[8]
    fitness = pop[9]
    num = pop[10]
    eps0 = fp[F_EPS0]
    la = math.log(fp[F_ALPHA])
    nu = fp[F_NU]
    beta = fp[F_BETA]
    lmax = -np.inf
    for q in range(nm):
        e = eps[mset[q]]
        lk = 0.0 if e <= eps0 else la - nu * math.log(e / eps0)
        logk[q] = lk
        if lk > lmax:
            lmax = lk
    ksum = 0.0
    for q in range(nm):
        logk[q] = math.exp(logk[q] - lmax) * num[mset[q]]
        ksum += logk[q]
    for q in range(nm):
        i = mset[q]
        fitness[i] += beta * (logk[q] / ksum - fitness[i])


@njit(cache=True, inline='always')
def _tournament(mset, nm, pop, tau, rng, micro):
    """Tournament of ceil(tau |M|) micro-classifiers drawn without replacement from M.

    The winner is the one of highest micro-fitness F / num (first drawn on ties).
    """
    fitness = pop[9]
    num = pop[10]
    nmicro = 0
    for q in range(nm):
        i = mset[q]
        for _ in range(num[i]):
            micro[nmicro] = i
            nmicro += 1
    k = min(max(1, int(math.ceil(tau * nmicro))), nmicro)
    best = micro[0]
    bestf = -np.inf
    for j in range(k):
        r = min(j + int(rng.random() * (nmicro - j)), nmicro - 1)
        tmp = micro[j]
        micro[j] = micro[r]
        micro[r] = tmp
        i = micro[j]
        f = fitness[i] / num[i]
        if f > bestf:
            best = i
            bestf = f
    return best


@njit(cache=True, inline='always')
def _wrap_angle(a):
    """Angle wrapped to [-pi, pi)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def _mutate(c, s, ang, mu, centre_step, stretch_step, thr, rotating, rng, rot, shift):
    """Mutate one child in place, each allele with probability mu.

    Centre: shifted along the ellipsoid's own axis k by U(-1, 1) centre_step sqrt(thr) s_k
    (relative to the shape: centre_step = 1 reaches the boundary). Stretch: multiplied or
    divided (1/2 each) by 1 + U(0, stretch_step) (stretch_step = 1: a factor in [0.5, 2], even
    in log scale). Angle: + U(-pi/4, pi/4), wrapped to [-pi, pi).
    """
    n = c.shape[0]
    rotation_into(ang, rot)
    r = math.sqrt(thr)
    for j in range(n):
        shift[j] = 0.0
    for k in range(n):
        if rng.random() < mu:
            u = (2.0 * rng.random() - 1.0) * centre_step * r * s[k]
            for j in range(n):
                shift[j] += rot[j, k] * u
    for j in range(n):
        c[j] += shift[j]
    for k in range(n):
        if rng.random() < mu:
            f = 1.0 + stretch_step * rng.random()
            if rng.random() < 0.5:
                s[k] *= f
            else:
                s[k] /= f
    if rotating:
        for k in range(ang.shape[0]):
            if rng.random() < mu:
                ang[k] = _wrap_angle(ang[k] + (2.0 * rng.random() - 1.0) * 0.25 * math.pi)


@njit(cache=True)
def _add_recentred_model(W, P, src, c_src, c_new, weight, inherit, cw, cp):
    """cw += weight W_src and cp += weight P_src, both re-expressed on z = (1, x - c_new).

    With e = c_new - c_src: W' = W T^-1 and P' = T^-T P T^-1, T^-1 = [[1, 0], [e, I]], so
    W' z_new = W z_src for every x (the same affine function) and P' is the same covariance.
    """
    m = cw.shape[0]
    n1 = cw.shape[1]
    for k in range(m):
        v = W[src, k, 0]
        for j in range(n1 - 1):
            v += W[src, k, j + 1] * (c_new[j] - c_src[j])
        cw[k, 0] += weight * v
        for j in range(1, n1):
            cw[k, j] += weight * W[src, k, j]
    if not inherit:
        return
    col = np.empty(n1)
    for a in range(n1):
        v = P[src, a, 0]
        for j in range(n1 - 1):
            v += P[src, a, j + 1] * (c_new[j] - c_src[j])
        col[a] = v  # (P T^-1)[a, 0]
    corner = col[0]
    for j in range(n1 - 1):
        corner += (c_new[j] - c_src[j]) * col[j + 1]
    cp[0, 0] += weight * corner
    for a in range(1, n1):
        cp[a, 0] += weight * col[a]
        cp[0, a] += weight * col[a]
        for b in range(1, n1):
            cp[a, b] += weight * P[src, a, b]


@njit(cache=True)
def _run_ga(mset, nm, pop, counters, fp, ip, rng, ws):
    """One GA event in the match set: select, cross, mutate, subsume or insert two children.

    Parents: two tournaments in M. Children copy their parent's condition; with probability
    crossover_prob the two swap each centre, stretch and angle allele with probability 1/2 and
    then both take the mean of the parents' error, micro-fitness and set size, and the mean of
    their models. A child's model is its parent's (or that mean) re-expressed on its mutated
    centre; its RLS gain is reset to rls_p0 I, or inherited the same way; its fitness is
    child_fitness_factor x the micro-fitness. Each child then needs room (deletion), and is
    absorbed by an experienced accurate parent whose condition contains it (GA subsumption)
    or inserted.
    """
    (_mset, micro, votes, _logk, _dx, _z, _pz, _g, rot, shift, cc, cs, ca, cw, cval, cp,
     _phi, _d2) = ws
    centre = pop[0]
    stretch = pop[1]
    angles = pop[2]
    affine = pop[3]
    eps = pop[8]
    fitness = pop[9]
    num = pop[10]
    exp_ = pop[11]
    setsize = pop[12]
    ts = pop[13]
    t = counters[C_TIME]
    n = centre.shape[1]
    nk = angles.shape[1]
    rotating = ip[I_ROTATING] != 0
    inherit = ip[I_INHERIT_GAIN] != 0
    thr = fp[F_THR]
    for q in range(nm):
        ts[mset[q]] = t
    p1 = _tournament(mset, nm, pop, fp[F_TOURNAMENT], rng, micro)
    p2 = _tournament(mset, nm, pop, fp[F_TOURNAMENT], rng, micro)
    for k in range(2):
        p = p1 if k == 0 else p2
        cc[k] = centre[p]
        cs[k] = stretch[p]
        ca[k] = angles[p]
        cval[k, 0] = eps[p]
        cval[k, 1] = fitness[p] / num[p]
        cval[k, 2] = setsize[p]
    crossed = rng.random() < fp[F_CROSSOVER]
    if crossed:
        for j in range(n):
            if rng.random() < 0.5:
                tmp = cc[0, j]
                cc[0, j] = cc[1, j]
                cc[1, j] = tmp
        for j in range(n):
            if rng.random() < 0.5:
                tmp = cs[0, j]
                cs[0, j] = cs[1, j]
                cs[1, j] = tmp
        if rotating:
            for j in range(nk):
                if rng.random() < 0.5:
                    tmp = ca[0, j]
                    ca[0, j] = ca[1, j]
                    ca[1, j] = tmp
        for v in range(3):
            mean = 0.5 * (cval[0, v] + cval[1, v])
            cval[0, v] = mean
            cval[1, v] = mean
    for k in range(2):
        cval[k, 1] *= fp[F_CHILD_FITNESS]
        _mutate(cc[k], cs[k], ca[k], fp[F_MUTATION], fp[F_CENTRE_STEP], fp[F_STRETCH_STEP], thr,
                rotating, rng, rot, shift)
        cw[k] = 0.0
        if inherit:
            cp[k] = 0.0
        else:
            _reset_gain(cp[k], fp[F_P0])
        if crossed:
            _add_recentred_model(pop[6], pop[7], p1, centre[p1], cc[k], 0.5, inherit, cw[k],
                                 cp[k])
            _add_recentred_model(pop[6], pop[7], p2, centre[p2], cc[k], 0.5, inherit, cw[k],
                                 cp[k])
        else:
            p = p1 if k == 0 else p2
            _add_recentred_model(pop[6], pop[7], p, centre[p], cc[k], 1.0, inherit, cw[k],
                                 cp[k])
    subsume = ip[I_SUBSUMPTION] != 0
    theta_sub = ip[I_THETA_SUB]
    eps0 = fp[F_EPS0]
    for k in range(2):
        p1, p2 = _make_room(pop, counters, fp, ip, rng, votes, p1, p2)
        absorbed = False
        if subsume:
            for side in range(2):
                p = p1 if side == 0 else p2
                if p < 0 or exp_[p] <= theta_sub or eps[p] >= eps0:
                    continue
                if contains(centre[p], affine[p], stretch[p], cc[k], cs[k], ca[k], thr, rot):
                    num[p] += 1
                    counters[C_NUMSUM] += 1
                    absorbed = True
                    break
        if not absorbed:
            _insert(pop, counters, cc[k], cs[k], ca[k], cw[k], cp[k], cval[k, 0], cval[k, 1],
                    cval[k, 2], t, rot)


@njit(cache=True)
def _learn_step(x, y, pop, counters, fp, ip, rng, ws, dims):
    """One XCSF iteration on the sample (x (n,), y (m,))."""
    (mset, _micro, votes, logk, dx, z, pz, g, rot, _shift, cc, cs, ca, cw, _cval, cp, phi,
     d2) = ws
    centre = pop[0]
    affine = pop[3]
    eps = pop[8]
    num = pop[10]
    exp_ = pop[11]
    setsize = pop[12]
    ts = pop[13]
    thr = fp[F_THR]
    t = counters[C_TIME]
    na = counters[C_ACTIVE]
    quad_d2(x, pop[4], na, phi, d2, dims)
    nm = select_matching(x, d2, centre, affine, pop[5], na, thr, mset, dx, dims)
    if nm == 0:
        _make_room(pop, counters, fp, ip, rng, votes, -1, -1)
        for j in range(x.shape[0]):
            cc[0, j] = x[j]
            cs[0, j] = fp[F_S_MIN] + rng.random() * fp[F_COVER_RANGE]
        for k in range(ca.shape[1]):
            ca[0, k] = (2.0 * rng.random() - 1.0) * math.pi if ip[I_ROTATING] != 0 else 0.0
        for k in range(y.shape[0]):
            for j in range(cw.shape[2]):
                cw[0, k, j] = 0.0
            cw[0, k, 0] = y[k]
        _reset_gain(cp[0], fp[F_P0])
        mset[0] = _insert(pop, counters, cc[0], cs[0], ca[0], cw[0], cp[0], 0.0,
                          fp[F_FITNESS_INIT], 1.0, t, rot)
        nm = 1
    nsum = 0
    for q in range(nm):
        nsum += num[mset[q]]
    beta = fp[F_BETA]
    lam = fp[F_FORGET]
    before = ip[I_ERROR_BEFORE] != 0
    for q in range(nm):
        i = mset[q]
        e = _rls_update(i, x, y, pop, lam, before, z, pz, g, dims)
        exp_[i] += 1
        rate = max(beta, 1.0 / exp_[i])  # MAM: plain average over the first 1/beta updates
        eps[i] += rate * (e - eps[i])
        setsize[i] += rate * (nsum - setsize[i])
    _update_fitness(mset, nm, pop, fp, logk)
    tsum = 0.0
    for q in range(nm):
        tsum += float(ts[mset[q]]) * num[mset[q]]
    if t - tsum / nsum >= ip[I_THETA_GA]:
        _run_ga(mset, nm, pop, counters, fp, ip, rng, ws)
    counters[C_TIME] = t + 1


@njit(cache=True)
def learn_kernel(X, Y, order, pop, counters, fp, ip, rng, dims):
    """Run one learning iteration on each sample (X[order[t]], Y[order[t]]), in order."""
    N = ip[I_MAX_POP]
    n = X.shape[1]
    m = Y.shape[1]
    nk = pop[2].shape[1]
    ws = (np.empty(N + 1, np.int64), np.empty(N + 1, np.int64), np.empty(N + 1),
          np.empty(N + 1), np.empty(n), np.empty(n + 1), np.empty(n + 1), np.empty(n + 1),
          np.empty((n, n)), np.empty(n), np.empty((2, n)), np.empty((2, n)),
          np.empty((2, nk)), np.empty((2, m, n + 1)), np.empty((2, 3)),
          np.empty((2, n + 1, n + 1)), np.empty(pop[4].shape[0]), np.empty(N + 1))
    for it in range(order.shape[0]):
        r = order[it]
        _learn_step(X[r], Y[r], pop, counters, fp, ip, rng, ws, dims)
