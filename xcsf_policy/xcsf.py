"""XCSF learner core: rotating hyperellipsoid conditions, linear RLS predictions, steady-state GA.

XCSF for function approximation after Wilson (2002), Butz, Lanzi & Wilson (2008) and the JavaXCSF
semantics (linear models on the offset from the centre). No ROS here. The sequential learning loop
and the sparse per-row prediction work are numba kernels (:mod:`xcsf_policy._kernels`); numba is
required.

Notation and shapes
    n        input dimension, x in R^n (inputs normalised to about [-1, 1]);  n1 = n + 1
    m        output dimension, y in R^m
    K        n (n - 1) / 2 Givens angles per classifier
    N        max_population: bound on the numerosity sum, and number of macro-classifier slots
    na       number of active macro-classifiers, stored in slots 0 .. na - 1
    B        number of states in a batch;  S  number of parameter vectors theta
    c_i (n) centre, s_i (n) stretches (> 0), a_i (K) angles, R_i = R(a_i) (n, n) rotation
    d_i^2(x) = |R_i^T (x - c_i) / s_i|^2, activity exp(-d_i^2); i matches x iff
             exp(-d_i^2(x)) >= theta_m, i.e. d_i^2(x) <= thr = -ln(theta_m)
    z_i(x) = (1, x - c_i) (n1);  W_i (m, n1) linear model, p_i(x) = W_i z_i(x)
    P_i (n1, n1) RLS gain matrix;  eps_i error;  F_i fitness;  num_i numerosity;  exp_i experience;
    as_i match-set size estimate;  ts_i time of the last GA in a match set holding i
    M(x)     match set;  prediction(x) = sum_{M(x)} F_i p_i(x) / sum_{M(x)} F_i, zeros if M(x) = {}
    theta    flat vector of all active W_i, classifier after classifier, each W_i in C order:
             length na m n1; classifier i owns theta[i m n1 : (i + 1) m n1]
    R(a) = G(0,1)(a_0) G(0,2)(a_1) ... G(n-2,n-1)(a_{K-1}) over the pairs i < j in lexicographic
    order, G(i,j)(a) the identity except G_ii = G_jj = cos a, G_ij = -sin a, G_ji = sin a.
    Columns of R_i are the ellipsoid's axes; the axis-aligned condition keeps every angle at 0.

Errors are summed over the outputs (e = sum_k |y_k - p_k|), in the units of y.

One learning iteration on (x, y): match; if M is empty, cover (centre x, stretches
s_min + U(0, 1) cover_range, random angles in [-pi, pi) or 0, W offset column y, P = rls_p0 I,
deleting first if the population is full); every i in M: RLS step, exp_i += 1, with
rate = max(beta, 1 / exp_i): eps_i += rate (e_i - eps_i), as_i += rate (|M|_num - as_i); fitness
F_i += beta (kappa_i num_i / sum_M kappa num - F_i), kappa = 1 if eps <= eps0 else
alpha (eps / eps0)^-nu; GA in M if time - mean_M(ts) >= theta_ga. The numerosity sum never
exceeds N: room is made (roulette deletion) before anything is added.

Two settings are ours, measured (benchmarks/bench_xcsf_core.py, smooth 6-D -> 6-D map, 100k
iterations, held-out rmse): the error e_i is that of the model before its RLS step on the sample
(error_timing "before": 0.11; "after", which rates a young classifier that fits its few samples
exactly as accurate, 0.28), and mutation shifts the centre by at most 0.3 of the radius along
each axis (mutation_centre_step; 1.0 reaches the boundary: 0.117 vs 0.111). Offspring keep the
parents' model re-centred on their own centre and restart the RLS gain (offspring_gain "reset";
"inherit" gave 0.14).
"""

import contextlib
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from xcsf_policy import _kernels as _k

FORMAT_CLASS = "xcsf_policy.xcsf.XCSF"
FORMAT_VERSION = 1

_GEMM_MIN_ROWS = 8  # batches at least this large match with one float32 GEMM
_CHUNK_ROWS = 1024  # rows per GEMM chunk (bounds the (rows, na) buffer)
_NO_GEMM = np.zeros((1, 1), dtype=np.float32)
_blas_lock = threading.Lock()
_blas = None


def _one_blas_thread():
    """A context in which BLAS runs on one thread (threadpoolctl), for the matching GEMM.

    The GEMM is small (rows x ~30 x population) and called once per control step: a BLAS pool
    that spins while another process holds a core slows it tenfold, and the callers parallelise
    over processes (--jobs) instead.
    """
    global _blas
    with _blas_lock:
        if _blas is None:
            try:
                from threadpoolctl import ThreadpoolController
                _blas = ThreadpoolController()
            except ImportError:
                _blas = False
    return _blas.limit(limits=1, user_api="blas") if _blas else contextlib.nullcontext()


def _param(default, description, bounds=(None, None), unit="", choices=None):
    """Dataclass field with description, inclusive bounds, unit and choices in its metadata."""
    metadata = {"description": description, "bounds": bounds, "unit": unit}
    if choices is not None:
        metadata["choices"] = tuple(choices)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class XCSFParams:
    """Fixed settings of the XCSF learner.

    Defaults: the JavaXCSF values with population 500 and beta 0.1, plus the measured choices
    of the module docstring (error_timing, mutation_centre_step). paper() is Marin & Sigaud's
    profile. Field metadata: description, inclusive bounds, unit, choices.
    """

    max_population: int = _param(
        500, "maximum numerosity sum N (and macro-classifier slots)", (1, 1_000_000),
        "classifiers")
    beta: float = _param(
        0.1, "learning rate of error, set-size estimate and fitness", (1e-6, 1.0))
    eps0: float = _param(
        0.01, "error below which a classifier is accurate (summed over outputs)", (1e-12, 1e12),
        "output units")
    alpha: float = _param(
        1.0, "accuracy scale alpha in kappa = alpha (eps / eps0)^-nu", (1e-12, 1.0))
    nu: float = _param(5.0, "accuracy exponent nu", (0.0, 100.0))
    delta: float = _param(
        0.1, "fraction of the mean fitness under which deletion is boosted", (0.0, 1.0))
    theta_del: int = _param(
        20, "experience above which deletion can be boosted", (0, 10**9), "updates")
    theta_ga: int = _param(
        50, "mean time since the last GA in the match set that triggers the GA", (0, 10**9),
        "iterations")
    theta_sub: int = _param(
        20, "experience above which a classifier may subsume", (0, 10**9), "updates")
    ga_subsumption: bool = _param(
        True, "an experienced accurate parent absorbs a child inside its condition")
    fitness_init: float = _param(0.01, "fitness of a covering classifier", (1e-12, 1.0))
    child_fitness_factor: float = _param(
        0.1, "child fitness = factor x parents' mean fitness per micro-classifier", (1e-12, 1.0))
    s_min: float = _param(
        0.01, "smallest covering stretch; stretch = s_min + U(0,1) cover_range", (1e-9, 1e6),
        "input units")
    cover_range: float = _param(
        0.99, "range of the random part of covering stretches", (0.0, 1e6), "input units")
    theta_m: float = _param(
        math.exp(-1.0), "matching threshold on the activity exp(-d^2)", (1e-12, 0.999999))
    rls_p0: float = _param(1000.0, "initial RLS gain P0 = rls_p0 I", (1e-9, 1e12))
    rls_forget: float = _param(1.0, "RLS forgetting factor lambda", (0.5, 1.0))
    tournament: float = _param(
        0.4, "tournament size as a fraction of the match set's micro-classifiers", (1e-6, 1.0))
    mutation_rate: float = _param(0.1, "probability of mutating each allele", (0.0, 1.0))
    mutation_centre_step: float = _param(
        0.3, "largest centre shift along each ellipsoid axis, as a fraction of its radius",
        (0.0, 10.0))
    mutation_stretch_step: float = _param(
        1.0, "stretch mutation factor 1 + U(0, step), multiplied or divided", (0.0, 10.0))
    crossover_prob: float = _param(0.8, "probability of uniform crossover", (0.0, 1.0))
    error_timing: str = _param(
        "before", "error e of the model after or before its RLS step on the sample",
        choices=("after", "before"))
    offspring_gain: str = _param(
        "reset", "RLS gain of a GA child: the parents' (re-centred) or reset to rls_p0 I",
        choices=("inherit", "reset"))
    condition: str = _param(
        "rotating", "condition shape", choices=("rotating", "axis"))
    compaction: bool = _param(False, "run greedy compaction at the end of fit()")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.generic):
                value = value.item()
            kind = type(f.default)
            if kind is bool:
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name} must be a bool, got {value!r}")
            elif kind is int:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{f.name} must be an int, got {value!r}")
            elif kind is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"{f.name} must be a number, got {value!r}")
                value = float(value)
                if not math.isfinite(value):
                    raise ValueError(f"{f.name} must be finite, got {value!r}")
            elif kind is str:
                if value not in f.metadata["choices"]:
                    raise ValueError(
                        f"{f.name} must be one of {f.metadata['choices']}, got {value!r}")
            lo, hi = f.metadata["bounds"]
            if lo is not None and value < lo:
                raise ValueError(f"{f.name} = {value!r} is below its minimum {lo}")
            if hi is not None and value > hi:
                raise ValueError(f"{f.name} = {value!r} is above its maximum {hi}")
            object.__setattr__(self, f.name, value)

    @classmethod
    def default(cls) -> "XCSFParams":
        """Our defaults (beta 0.1: measured better than the paper's 1.0)."""
        return cls()

    @classmethod
    def paper(cls) -> "XCSFParams":
        """Marin & Sigaud's settings: population 500, beta 1.0, compaction off."""
        return cls(max_population=500, beta=1.0, compaction=False)

    @classmethod
    def from_dict(cls, d: Mapping) -> "XCSFParams":
        """Defaults overridden by d; unknown keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown XCSF parameters: {unknown}")
        return cls(**{k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()})

    def to_dict(self) -> dict:
        """All fields as plain Python scalars."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class FitResult:
    """Summary of one fit() call: iterations run, wall-clock seconds, and the population after
    (macro-classifiers, numerosity sum, learner time = total iterations so far)."""

    iterations: int
    seconds: float
    n_active: int
    numerosity_sum: int
    time: int


def rotation_matrix(angles, n: int) -> np.ndarray:
    """R(a) (n, n) from the K = n (n - 1) / 2 Givens angles a (radians); see the module doc."""
    angles = np.ascontiguousarray(angles, dtype=np.float64)
    if angles.shape != (n * (n - 1) // 2,):
        raise ValueError(f"angles must have shape ({n * (n - 1) // 2},), got {angles.shape}")
    out = np.empty((n, n))
    _k.rotation_into(angles, out)
    return out


def ellipsoid_contains(outer, inner, theta_m: float = math.exp(-1.0)) -> bool:
    """True if the matching region of inner lies inside that of outer (certified, conservative).

    outer, inner: (centre (n,), stretch (n,), angles (K,)) triples; regions d^2 <= -ln(theta_m).
    """
    c_p, s_p, a_p = (np.ascontiguousarray(v, dtype=np.float64) for v in outer)
    c, s, a = (np.ascontiguousarray(v, dtype=np.float64) for v in inner)
    n = c.shape[0]
    affine_p = np.ascontiguousarray((rotation_matrix(a_p, n) / s_p).T)
    return bool(_k.contains(c_p, affine_p, s_p, c, s, a, -math.log(theta_m), np.empty((n, n))))


@dataclass(frozen=True)
class FixedInputIndex:
    """XCSF.fixed_input_index(values): per fixed value g, the candidate classifiers
    cand[ptr[g]:ptr[g+1]] (ascending), their sliced quadratic forms less the threshold and the
    rounding band, coef (nnz, nc + 1) (coefficients of (free_features, |y|^2): the form's
    constant absorbs -thr - band[:, 0], the last column is -band[:, 1]), the rounding bands band
    (nnz, 2) and the boxes of their slices box (2 ny, nnz) (rows 2a, 2a + 1: lower, upper bound
    of free input a; candidate-minor, for a vectorised test), for a population of n_active
    classifiers."""

    values: np.ndarray
    ptr: np.ndarray
    cand: np.ndarray
    coef: np.ndarray
    band: np.ndarray
    box: np.ndarray
    n_active: int
    centre: np.ndarray   # the conditions it was built for (checked on use)
    affine: np.ndarray


class XCSF:
    """XCSF population and learner for y = f(x), x (n,), y (m,); see the module docstring."""

    def __init__(self, params: XCSFParams, n_in: int, n_out: int,
                 rng: Optional[np.random.Generator]):
        """Empty population. rng drives all randomness of learning (None: pass one to fit)."""
        if not isinstance(params, XCSFParams):
            raise ValueError("params must be an XCSFParams")
        for name, v in (("n_in", n_in), ("n_out", n_out)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator or None")
        self.params = params
        self.n_in = n = int(n_in)
        self.n_out = m = int(n_out)
        self._rng = rng
        N = params.max_population
        self._n_angles = n * (n - 1) // 2
        self._nq = n * (n + 1) // 2 + n + 1
        self._thr = -math.log(params.theta_m)
        self._centre = np.zeros((N, n))
        self._stretch = np.ones((N, n))
        self._angles = np.zeros((N, self._n_angles))
        self._affine = np.zeros((N, n, n))
        self._qform = np.zeros((self._nq, N))
        self._qband = np.zeros((2, N))
        self._W = np.zeros((N, m, n + 1))
        self._P = np.zeros((N, n + 1, n + 1))
        self._eps = np.zeros(N)
        self._fitness = np.zeros(N)
        self._num = np.zeros(N, dtype=np.int64)
        self._exp = np.zeros(N, dtype=np.int64)
        self._setsize = np.zeros(N)
        self._ts = np.zeros(N, dtype=np.int64)
        self._pop = (self._centre, self._stretch, self._angles, self._affine, self._qform,
                     self._qband, self._W, self._P, self._eps, self._fitness, self._num,
                     self._exp, self._setsize, self._ts)
        self._cond = (self._centre, self._affine, self._qform, self._qband)
        self._dims = ((0,) * n, (0,) * m)  # n, m as compile-time constants of the kernels
        self._counters = np.zeros(3, dtype=np.int64)  # n_active, time, numerosity sum
        self._fp, self._ip = self._kernel_params(params)
        # The float32 matching coefficients depend on the conditions only: built on first use
        # after every change of them (learning, compaction), kept across predictions.
        self._cond_epoch = 0
        self._coef_cache = (-1, None)

    @staticmethod
    def _kernel_params(p: XCSFParams):
        fp = np.zeros(_k.N_FPARAMS)
        fp[_k.F_BETA] = p.beta
        fp[_k.F_EPS0] = p.eps0
        fp[_k.F_ALPHA] = p.alpha
        fp[_k.F_NU] = p.nu
        fp[_k.F_DELTA] = p.delta
        fp[_k.F_FITNESS_INIT] = p.fitness_init
        fp[_k.F_CHILD_FITNESS] = p.child_fitness_factor
        fp[_k.F_S_MIN] = p.s_min
        fp[_k.F_COVER_RANGE] = p.cover_range
        fp[_k.F_THR] = -math.log(p.theta_m)
        fp[_k.F_P0] = p.rls_p0
        fp[_k.F_FORGET] = p.rls_forget
        fp[_k.F_TOURNAMENT] = p.tournament
        fp[_k.F_MUTATION] = p.mutation_rate
        fp[_k.F_CROSSOVER] = p.crossover_prob
        fp[_k.F_CENTRE_STEP] = p.mutation_centre_step
        fp[_k.F_STRETCH_STEP] = p.mutation_stretch_step
        ip = np.zeros(_k.N_IPARAMS, dtype=np.int64)
        ip[_k.I_MAX_POP] = p.max_population
        ip[_k.I_THETA_DEL] = p.theta_del
        ip[_k.I_THETA_GA] = p.theta_ga
        ip[_k.I_THETA_SUB] = p.theta_sub
        ip[_k.I_SUBSUMPTION] = int(p.ga_subsumption)
        ip[_k.I_ROTATING] = int(p.condition == "rotating")
        ip[_k.I_INHERIT_GAIN] = int(p.offspring_gain == "inherit")
        ip[_k.I_ERROR_BEFORE] = int(p.error_timing == "before")
        return fp, ip

    # ------------------------------------------------------------------ state
    @property
    def n_active(self) -> int:
        """Number of active macro-classifiers na."""
        return int(self._counters[_k.C_ACTIVE])

    @property
    def numerosity_sum(self) -> int:
        """Sum of numerosities (<= max_population)."""
        return int(self._counters[_k.C_NUMSUM])

    @property
    def time(self) -> int:
        """Number of learning iterations done."""
        return int(self._counters[_k.C_TIME])

    @property
    def n_params(self) -> int:
        """Length of theta: na m n1."""
        return self.n_active * self.n_out * (self.n_in + 1)

    def _view(self, a: np.ndarray) -> np.ndarray:
        v = a[:self.n_active]
        v.flags.writeable = False
        return v

    @property
    def centre(self) -> np.ndarray:
        """Read-only view (na, n) of the centres c."""
        return self._view(self._centre)

    @property
    def stretch(self) -> np.ndarray:
        """Read-only view (na, n) of the stretches s."""
        return self._view(self._stretch)

    @property
    def angles(self) -> np.ndarray:
        """Read-only view (na, K) of the rotation angles a (radians)."""
        return self._view(self._angles)

    @property
    def affine(self) -> np.ndarray:
        """Read-only view (na, n, n) of the cached matching maps diag(1/s) R^T."""
        return self._view(self._affine)

    @property
    def weights(self) -> np.ndarray:
        """Read-only view (na, m, n1) of the prediction weights W."""
        return self._view(self._W)

    @property
    def gain(self) -> np.ndarray:
        """Read-only view (na, n1, n1) of the RLS gain matrices P."""
        return self._view(self._P)

    @property
    def error(self) -> np.ndarray:
        """Read-only view (na,) of the error estimates eps."""
        return self._view(self._eps)

    @property
    def fitness(self) -> np.ndarray:
        """Read-only view (na,) of the fitnesses F."""
        return self._view(self._fitness)

    @property
    def numerosity(self) -> np.ndarray:
        """Read-only view (na,) int64 of the numerosities."""
        return self._view(self._num)

    @property
    def experience(self) -> np.ndarray:
        """Read-only view (na,) int64 of the experiences."""
        return self._view(self._exp)

    @property
    def setsize(self) -> np.ndarray:
        """Read-only view (na,) of the match-set size estimates."""
        return self._view(self._setsize)

    @property
    def timestamp(self) -> np.ndarray:
        """Read-only view (na,) int64 of the GA time stamps."""
        return self._view(self._ts)

    # --------------------------------------------------------------- learning
    def _generator(self, rng):
        rng = self._rng if rng is None else rng
        if not isinstance(rng, np.random.Generator):
            raise ValueError("learning needs a numpy.random.Generator (pass rng)")
        return rng

    def _check_xy(self, X, Y):
        X = np.ascontiguousarray(X, dtype=np.float64)
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_in or X.shape[0] < 1:
            raise ValueError(f"X must have shape (B >= 1, {self.n_in}), got {X.shape}")
        if Y.shape != (X.shape[0], self.n_out):
            raise ValueError(f"Y must have shape ({X.shape[0]}, {self.n_out}), got {Y.shape}")
        if not (np.isfinite(X).all() and np.isfinite(Y).all()):
            raise ValueError("X and Y must be finite")
        return X, Y

    def fit(self, X, Y, iterations: int, rng: Optional[np.random.Generator] = None,
            progress: Optional[Callable[[int, int], None]] = None) -> FitResult:
        """Learn for a number of iterations on samples drawn uniformly from (X, Y).

        X (B, n), Y (B, m); rng (default: the constructor's) draws the samples and drives the
        learner; progress(i, iterations) is called after every ~1 % of the iterations. Compacts
        the population at the end if params.compaction.
        """
        start = time.perf_counter()
        self._learn(X, Y, iterations, self._fp, rng, progress)
        if self.params.compaction:
            self.compact()
        return FitResult(int(iterations), time.perf_counter() - start, self.n_active,
                         self.numerosity_sum, self.time)

    def condense(self, X, Y, iterations: int, rng: Optional[np.random.Generator] = None,
                 progress: Optional[Callable[[int, int], None]] = None) -> FitResult:
        """Condensation: learning iterations with the GA's mutation and crossover turned off.

        Wilson's condensation, used by Butz, Lanzi & Wilson (2008) to shrink a final XCSF
        population: the GA still selects in the match sets, but a child is a copy of its
        parent, so it is subsumed (or competes for numerosity) instead of exploring; deletion
        then thins out the weak and inexperienced classifiers, and the survivors' models keep
        training on every sample they match. Covering stays on for a state nothing matches.
        Arguments as for fit().
        """
        fp = self._fp.copy()
        fp[_k.F_MUTATION] = 0.0
        fp[_k.F_CROSSOVER] = 0.0
        start = time.perf_counter()
        self._learn(X, Y, iterations, fp, rng, progress)
        return FitResult(int(iterations), time.perf_counter() - start, self.n_active,
                         self.numerosity_sum, self.time)

    def _learn(self, X, Y, iterations, fp, rng, progress) -> None:
        rng = self._generator(rng)
        X, Y = self._check_xy(X, Y)
        iterations = int(iterations)
        if iterations < 0:
            raise ValueError("iterations must be >= 0")
        step = max(1, -(-iterations // 100))
        done = 0
        while done < iterations:
            k = min(step, iterations - done)
            order = rng.integers(0, X.shape[0], size=k)
            self._cond_epoch += 1
            _k.learn_kernel(X, Y, order, self._pop, self._counters, fp, self._ip, rng,
                            self._dims)
            done += k
            if progress is not None:
                progress(done, iterations)

    def learn_one(self, x, y, rng: Optional[np.random.Generator] = None) -> None:
        """One learning iteration on the sample x (n,), y (m,)."""
        X, Y = self._check_xy(np.reshape(x, (1, -1)), np.reshape(y, (1, -1)))
        self._cond_epoch += 1
        _k.learn_kernel(X, Y, np.zeros(1, dtype=np.int64), self._pop, self._counters,
                        self._fp, self._ip, self._generator(rng), self._dims)

    def compact(self) -> int:
        """Greedy compaction (after Butz, Lanzi & Wilson 2008); returns the number removed.

        Classifiers with experience < theta_sub are dropped; the others, most accurate (lowest
        eps) first, each absorb (add to their numerosity) every remaining less accurate
        classifier whose centre lies in their matching region.
        """
        na = self.n_active
        keep = np.flatnonzero(self._exp[:na] >= self.params.theta_sub)
        keep = keep[np.argsort(self._eps[keep], kind="stable")]
        num = self._num[:na].copy()
        alive = np.ones(keep.size, dtype=bool)
        centres = self._centre[keep]
        for r, i in enumerate(keep):
            if not alive[r]:
                continue
            rest = np.flatnonzero(alive[r + 1:]) + r + 1
            if rest.size == 0:
                break
            u = (centres[rest] - self._centre[i]) @ self._affine[i].T
            inside = rest[np.einsum("ij,ij->i", u, u) <= self._thr]
            num[i] += num[keep[inside]].sum()
            alive[inside] = False
        survivors = np.sort(keep[alive])
        k = survivors.size
        for _, attr, _ in self._ARRAYS:
            a = getattr(self, attr)
            a[:k] = a[survivors]
        self._num[:k] = num[survivors]
        self._counters[_k.C_ACTIVE] = k
        self._counters[_k.C_NUMSUM] = int(self._num[:k].sum())
        _k.rebuild_caches(self._pop, k)
        self._cond_epoch += 1
        return na - k

    def deletion_votes(self) -> np.ndarray:
        """Deletion votes (na,) used by the roulette (setsize num, boosted if unfit)."""
        na = self.n_active
        votes = np.zeros(max(na, 1))
        if na:
            _k.deletion_votes_into(self._pop, na, self.numerosity_sum, self._fp, self._ip, votes)
        return votes[:na]

    # ------------------------------------------------------------- prediction
    def _batch(self, X):
        X = np.ascontiguousarray(X, dtype=np.float64)
        single = X.ndim == 1
        if single:
            X = X.reshape(1, -1)
        if X.ndim != 2 or X.shape[1] != self.n_in:
            raise ValueError(f"X must have shape (B, {self.n_in}) or ({self.n_in},), "
                             f"got {X.shape}")
        if not np.isfinite(X).all():
            raise ValueError("X must be finite")
        return X, single

    def _f32_coefficients(self):
        """The float32 matching coefficients (nq + 1, na) (_kernels.gemm_coefficients) of the
        current conditions, or None when their quadratic forms are too large for float32."""
        epoch, coef = self._coef_cache
        na = self.n_active
        if epoch != self._cond_epoch or (coef is not None and coef.shape[1] != na):
            coef = None
            if na and not np.abs(self._qform[:, :na]).max() > _k.F32_MAX_QFORM:
                coef = np.empty((self._nq + 1, na), dtype=np.float32)
                _k.gemm_coefficients(self._qform, self._qband, na, self._thr, coef)
            self._coef_cache = (self._cond_epoch, coef)
        return coef

    def _gemm_chunks(self, X):
        """(start, stop, G, use_gemm) row blocks, G (rows, na) float32 = phi'(X) coefficients.

        G[b, i] = d_i^2 - thr - band_i (_kernels.gemm_coefficients) from one float32 GEMM, so
        the kernels find the candidates of each row by a sign test and recompute d^2 directly
        near the threshold: matching is exact. Small batches (and populations whose quadratic
        forms are too large for float32) sum the expanded form in float64 inside the kernels
        instead (use_gemm False).
        """
        B = X.shape[0]
        coef = self._f32_coefficients()
        if B < _GEMM_MIN_ROWS or coef is None:
            yield 0, B, _NO_GEMM, False
            return
        for start in range(0, B, _CHUNK_ROWS):
            stop = min(B, start + _CHUNK_ROWS)
            phi = np.empty((stop - start, self._nq + 1), dtype=np.float32)
            _k.quad_features(X[start:stop], phi, self._dims)
            with _one_blas_thread():
                g = phi @ coef
            yield start, stop, g, True

    def predict(self, X) -> np.ndarray:
        """Prediction (B, m) for states X (B, n) (or (m,) for x (n,)); zeros where none match."""
        X, single = self._batch(X)
        out = np.zeros((X.shape[0], self.n_out))
        na = self.n_active
        if na and X.shape[0]:
            for a, b, g, gemm in self._gemm_chunks(X):
                _k.predict_kernel(X[a:b], g, gemm, self._cond, self._W, self._fitness, na,
                                  self._thr, out[a:b], self._dims)
        return out[0] if single else out

    def predict_one(self, x: np.ndarray) -> np.ndarray:
        """predict for one state x (n,) float64 that the caller has checked finite and of size n,
        without predict's batch checks (a controller's per-step call). The state is matched by
        one float32 matrix-vector product with the cached coefficients and the same exact
        selection as a batch row, so the result is predict's."""
        out = np.zeros((1, self.n_out))
        args = self._gemv_args()
        if args is not None:
            _k.predict_gemv_kernel(x.reshape(1, -1), *args, out, self._dims)
        elif self.n_active:
            _k.predict_kernel(x.reshape(1, -1), _NO_GEMM, False, self._cond, self._W,
                              self._fitness, self.n_active, self._thr, out, self._dims)
        return out[0]

    def _gemv_args(self):
        """The population arguments of _kernels.predict_gemv_kernel after its X (coef, centre,
        affine, qband, W, fitness, na, thr), or None when the float32 matching does not apply
        (no classifier, or quadratic forms too large): for compiled callers in this package."""
        na = self.n_active
        coef = self._f32_coefficients() if na else None
        if coef is None:
            return None
        return (coef, self._centre, self._affine, self._qband, self._W, self._fitness, na,
                self._thr)

    def predict_with_params(self, X, thetas, sample_index, fixed=None) -> np.ndarray:
        """Prediction (B, m) where row b of X (B, n) uses theta = thetas[sample_index[b]].

        thetas (S, n_params) as laid out by get_param_vector(); sample_index (B,) ints in
        [0, S). Matching is done once; only matched (row, classifier) pairs are evaluated.
        fixed: optional (FixedInputIndex, group (B,) ints): row b's first nf inputs are the
        index's values[group[b]], and it is matched on that slice's candidates only (a row
        whose inputs differ from its group's values, or whose group is out of range, is matched
        over the whole population instead); the result is the same either way.
        """
        X, _ = self._batch(np.atleast_2d(X))
        na = self.n_active
        thetas = np.asarray(thetas, dtype=np.float64)
        if thetas.ndim != 2 or thetas.shape[1] != self.n_params:
            raise ValueError(f"thetas must have shape (S >= 1, {self.n_params}), "
                             f"got {thetas.shape}")
        if thetas.shape[0] < 1:
            raise ValueError("thetas must hold at least one parameter vector")
        thetas = np.ascontiguousarray(thetas)
        n_samples = thetas.shape[0]
        idx = np.asarray(sample_index)
        if idx.shape != (X.shape[0],) or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"sample_index must be integers of shape ({X.shape[0]},), "
                             f"got {idx.dtype} {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= n_samples):
            raise ValueError(f"sample_index must lie in [0, {n_samples})")
        idx = idx.astype(np.int64, copy=False)
        out = np.zeros((X.shape[0], self.n_out))
        if not (na and X.shape[0]):
            return out
        if fixed is not None:
            index, group = fixed
            if not self.fixed_index_is_current(index):
                raise ValueError("fixed needs a FixedInputIndex of this population's conditions")
            group = np.asarray(group)
            if group.shape != (X.shape[0],) or not np.issubdtype(group.dtype, np.integer):
                raise ValueError(f"the fixed groups must be integers of shape ({X.shape[0]},)")
            _k.predict_params_fixed_kernel(X, group.astype(np.int64, copy=False), index.values,
                                           index.ptr, index.cand, index.coef, index.band,
                                           index.box, idx, thetas, self._cond, self._fitness, na,
                                           self._thr, out, self._dims,
                                           (0,) * index.values.shape[1])
            return out
        for a, b, g, gemm in self._gemm_chunks(X):
            _k.predict_params_kernel(X[a:b], g, gemm, idx[a:b], thetas, self._cond,
                                     self._fitness, na, self._thr, out[a:b], self._dims)
        return out

    def fixed_index_is_current(self, index) -> bool:
        """True if index (a FixedInputIndex) was built for the current conditions."""
        na = self.n_active
        return (isinstance(index, FixedInputIndex) and index.n_active == na
                and np.array_equal(index.centre, self._centre[:na])
                and np.array_equal(index.affine, self._affine[:na]))

    def fixed_input_index(self, values) -> "FixedInputIndex":
        """Match index for rows whose first nf inputs take one of G fixed values (G, nf).

        For each value t and classifier i whose matching region meets the slice x[:nf] = t (a
        conservative test: min over the free inputs of d_i^2 <= thr, with a 1e-3 margin), it
        holds d_i^2 as an expanded quadratic form in the free inputs y = x[nf:], derived from
        the identity affine_i (x - c_i) = w + affine_i[:, nf:] y, w = affine_i[:, :nf] (t - c_i,f)
        - affine_i[:, nf:] c_i,y (no matrix inverse enters the form), and a bound on its
        rounding error. predict_with_params(..., fixed=(index, group)) then matches exactly like
        the direct formula. Valid until the conditions change (the weights may change).
        """
        values = np.ascontiguousarray(np.atleast_2d(values), dtype=np.float64)
        n = self.n_in
        if values.ndim != 2 or not 1 <= values.shape[1] < n:
            raise ValueError(f"values must have shape (G, nf) with 1 <= nf < {n}, "
                             f"got {values.shape}")
        if not np.isfinite(values).all():
            raise ValueError("values must be finite")
        nf, G, na, thr = values.shape[1], values.shape[0], self.n_active, self._thr
        A, c = self._affine[:na], self._centre[:na]
        Af, Ay = A[:, :, :nf], A[:, :, nf:]
        dt = values[:, None, :] - c[None, :, :nf]                       # (G, na, nf)
        # Which slices meet which regions: min_y d^2 = dt^T (Sigma_ff)^-1 dt, Sigma = A^-1 A^-T.
        # The slice at t of region i (Gaussian conditioning of Sigma): (y - y0)^T Sigma_y|f^-1
        # (y - y0) <= thr - qmin, y0 = c_y + Sigma_yf Sigma_ff^-1 dt, Sigma_y|f = Sigma_yy -
        # Sigma_yf Sigma_ff^-1 Sigma_fy; its box has half-widths sqrt((thr - qmin) diag
        # Sigma_y|f). Both tests get margins (1e-3 relative and more, far beyond the rounding
        # of the inverses when cond(Sigma) = cond(A)^2 <= 1e8); other classifiers are always kept.
        ny = n - nf
        s = self._stretch[:na]
        well = s.max(axis=1) <= 1e4 * s.min(axis=1)   # cond(A) = max s / min s
        Ainv = np.linalg.inv(np.where(well[:, None, None], A, np.eye(n)))
        sig = Ainv @ np.transpose(Ainv, (0, 2, 1))
        sff_inv = np.linalg.inv(sig[:, :nf, :nf])
        qmin = np.einsum("gni,nij,gnj->gn", dt, sff_inv, dt)
        keep = ~(qmin > thr * (1.0 + 1e-3) + 1e-9) | ~well[None, :]
        gain = np.einsum("nyf,nfj->nyj", sig[:, nf:, :nf], sff_inv)      # (na, ny, nf)
        y0 = c[None, :, nf:] + np.einsum("nyj,gnj->gny", gain, dt)      # (G, na, ny)
        sig_yy = np.einsum("nyy->ny", sig[:, nf:, nf:])
        cond_var = sig_yy - np.einsum("nyj,nyj->ny", gain, sig[:, nf:, :nf])
        room = np.maximum(thr * (1.0 + 1e-3) + 1e-9 - qmin, 0.0)
        half = (np.sqrt(room[:, :, None] * (np.maximum(cond_var, 0.0) + 1e-6 * sig_yy)[None])
                * (1.0 + 1e-3) + 1e-6)
        half = np.where(well[None, :, None], half, np.inf)
        w = np.einsum("nkj,gnj->gnk", Af, dt) - np.einsum("nkj,nj->nk", Ay, c[:, nf:])[None]
        H = np.einsum("nka,nkb->nab", Ay, Ay)                            # (na, ny, ny)
        pairs = [(a, b) for a in range(ny) for b in range(a, ny)]
        nc = len(pairs) + ny + 1
        gi, ii = np.nonzero(keep)                                        # group-major, i ascending
        coef = np.empty((gi.size, nc))
        for k, (a, b) in enumerate(pairs):
            coef[:, k] = H[ii, a, b] if a == b else 2.0 * H[ii, a, b]
        wk = w[gi, ii]                                                   # (nnz, n)
        coef[:, len(pairs):len(pairs) + ny] = 2.0 * np.einsum("eka,ek->ea", Ay[ii], wk)
        ww = np.einsum("ek,ek->e", wk, wk)
        coef[:, nc - 1] = ww
        # Rounding band: the terms of the expanded form sum to at most 2 |w|^2 + 2 |Ay|_F^2 |y|^2
        # and those of the direct formula to 2 |A|_F^2 (|t|^2 + |y|^2 + |c|^2).
        fa = np.einsum("nkj,nkj->n", A, A)[ii]
        fy = np.einsum("nkj,nkj->n", Ay, Ay)[ii]
        cc = np.einsum("nj,nj->n", c, c)[ii]
        tt = np.einsum("gj,gj->g", values, values)[gi]
        band = np.empty((gi.size, 2))
        band[:, 0] = _k.SLICE_RTOL * (2.0 * ww + 2.0 * fa * (tt + cc) + 1.0 + thr)
        band[:, 1] = _k.SLICE_RTOL * (2.0 * fy + 2.0 * fa)
        # One dot product then gives d^2 - thr - band, so a sign test selects the candidates
        # not certainly outside (the folding's rounding is far inside the band).
        coef[:, nc - 1] -= thr + band[:, 0]
        coef = np.hstack([coef, -band[:, 1:]])
        box = np.empty((2 * ny, gi.size))
        box[0::2] = (y0[gi, ii] - half[gi, ii]).T
        box[1::2] = (y0[gi, ii] + half[gi, ii]).T
        ptr = np.zeros(G + 1, dtype=np.int64)
        np.cumsum(np.bincount(gi, minlength=G), out=ptr[1:])
        return FixedInputIndex(values, ptr, ii.astype(np.int64), coef, band, box, na,
                               c.copy(), A.copy())

    def distance2(self, X) -> np.ndarray:
        """d^2 (B, na) of every state of X (B, n) to every classifier (dense, direct formula)."""
        X, _ = self._batch(np.atleast_2d(X))
        na = self.n_active
        d = X[:, None, :] - self._centre[None, :na, :]
        u = np.einsum("bij,ikj->bik", d, self._affine[:na])
        return np.einsum("bik,bik->bi", u, u)

    def activity(self, X) -> np.ndarray:
        """Activity exp(-d^2) (B, na)."""
        return np.exp(-self.distance2(X))

    def match(self, X) -> np.ndarray:
        """Match matrix (B, na) bool: classifier i matches row b of X (B, n)."""
        X, _ = self._batch(np.atleast_2d(X))
        na = self.n_active
        mask = np.zeros((X.shape[0], na), dtype=bool)
        if na and X.shape[0]:
            for a, b, g, gemm in self._gemm_chunks(X):
                _k.match_kernel(X[a:b], g, gemm, self._cond, na, self._thr, mask[a:b],
                                self._dims)
        return mask

    def matched_classifiers(self, X) -> np.ndarray:
        """Sorted unique indices (int64) of the classifiers matching any row of X (B, n)."""
        return np.flatnonzero(self.match(X).any(axis=0)).astype(np.int64)

    # ------------------------------------------------------ parameter vector
    def get_param_vector(self) -> np.ndarray:
        """theta (n_params,): a view of the active W (valid until the population changes)."""
        return self._W[:self.n_active].reshape(-1)

    def set_param_vector(self, theta) -> None:
        """Write theta (n_params,) into the active W."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (self.n_params,):
            raise ValueError(f"theta must have shape ({self.n_params},), got {theta.shape}")
        if not np.isfinite(theta).all():
            raise ValueError("theta must be finite")
        self._W[:self.n_active] = theta.reshape(self.n_active, self.n_out, self.n_in + 1)

    def param_slices(self) -> list:
        """For each active classifier i, the slice of theta holding its W_i."""
        size = self.n_out * (self.n_in + 1)
        return [slice(i * size, (i + 1) * size) for i in range(self.n_active)]

    # --------------------------------------------------------- serialisation
    _ARRAYS = (("centre", "_centre", "f"), ("stretch", "_stretch", "f"),
               ("angles", "_angles", "f"), ("weights", "_W", "f"), ("gain", "_P", "f"),
               ("error", "_eps", "f"), ("fitness", "_fitness", "f"),
               ("numerosity", "_num", "i"), ("experience", "_exp", "i"),
               ("setsize", "_setsize", "f"), ("timestamp", "_ts", "i"))

    @classmethod
    def union(cls, models: "Sequence[XCSF]", rng: Optional[np.random.Generator] = None) -> "XCSF":
        """One population holding every classifier of several (e.g. learners trained from
        different seeds on the same samples): a seed ensemble that is still one XCSF.

        The prediction stays sum F_i p_i / sum F_i over the match set, now over the classifiers
        of every member, so regions where the members disagree are averaged, weighted by
        fitness. The settings are the first model's with max_population the sum of the
        members'; the learner time is the largest. theta is the members' thetas concatenated.
        """
        models = list(models)
        if not models:
            raise ValueError("union needs at least one model")
        first = models[0]
        for m in models[1:]:
            if (m.n_in, m.n_out) != (first.n_in, first.n_out):
                raise ValueError("union: every model must have the same input and output sizes")
            if m.params.condition != first.params.condition:
                raise ValueError("union: every model must have the same condition shape")
        params = dataclasses.replace(
            first.params, max_population=sum(m.params.max_population for m in models))
        d = {f"params.{k}": v for k, v in params.to_dict().items()}
        d.update({"class": FORMAT_CLASS, "format_version": FORMAT_VERSION, "n_in": first.n_in,
                  "n_out": first.n_out, "time": max(m.time for m in models)})
        for key, attr, _ in cls._ARRAYS:
            d[key] = np.concatenate([getattr(m, attr)[:m.n_active] for m in models])
        return cls.from_dict(d, rng)

    def to_dict(self) -> dict:
        """State as plain numpy arrays and scalars (npz-safe with allow_pickle=False).

        The generator is not saved; the caches (affine maps, quadratic forms) are rebuilt.
        """
        na = self.n_active
        d = {"class": FORMAT_CLASS, "format_version": FORMAT_VERSION, "n_in": self.n_in,
             "n_out": self.n_out, "time": self.time}
        for name, value in self.params.to_dict().items():
            d["params." + name] = value
        for key, attr, _ in self._ARRAYS:
            d[key] = getattr(self, attr)[:na].copy()
        return d

    @classmethod
    def from_dict(cls, d: Mapping, rng: Optional[np.random.Generator] = None) -> "XCSF":
        """Rebuild from to_dict() output (or an npz file); raises ValueError when invalid."""
        def scalar(key):
            if key not in d:
                raise ValueError(f"missing key {key!r}")
            v = d[key]
            v = v.item() if isinstance(v, (np.ndarray, np.generic)) and np.ndim(v) == 0 else v
            if isinstance(v, np.ndarray):
                raise ValueError(f"{key!r} must be a scalar")
            return v

        if scalar("class") != FORMAT_CLASS:
            raise ValueError(f"class must be {FORMAT_CLASS!r}, got {scalar('class')!r}")
        if scalar("format_version") != FORMAT_VERSION:
            raise ValueError(f"unsupported format_version {scalar('format_version')!r}")
        known = {"class", "format_version", "n_in", "n_out", "time"}
        known |= {key for key, _, _ in cls._ARRAYS}
        param_keys = [k for k in d if k.startswith("params.")]
        unknown = sorted(set(d) - known - set(param_keys))
        if unknown:
            raise ValueError(f"unknown keys: {unknown}")
        params = XCSFParams.from_dict({k[len("params."):]: scalar(k) for k in param_keys})
        n_in, n_out, t = scalar("n_in"), scalar("n_out"), scalar("time")
        for key, v in (("n_in", n_in), ("n_out", n_out), ("time", t)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{key!r} must be a non-negative int, got {v!r}")
        model = cls(params, n_in, n_out, rng)
        if "numerosity" not in d:
            raise ValueError("missing key 'numerosity'")
        na = np.shape(d["numerosity"])[0] if np.ndim(d["numerosity"]) == 1 else -1
        if not 0 <= na <= params.max_population:
            raise ValueError(f"numerosity must be 1-D with at most {params.max_population} "
                             f"entries")
        for key, attr, kind in cls._ARRAYS:
            if key not in d:
                raise ValueError(f"missing key {key!r}")
            v = np.asarray(d[key])
            target = getattr(model, attr)
            if v.shape != (na,) + target.shape[1:]:
                raise ValueError(f"{key!r} must have shape {(na,) + target.shape[1:]}, "
                                 f"got {v.shape}")
            if kind == "f" and not np.issubdtype(v.dtype, np.floating):
                raise ValueError(f"{key!r} must be floating point, got {v.dtype}")
            if kind == "i" and not np.issubdtype(v.dtype, np.integer):
                raise ValueError(f"{key!r} must be integer, got {v.dtype}")
            if kind == "f" and not np.isfinite(v).all():
                raise ValueError(f"{key!r} must be finite")
            target[:na] = v
        checks = (("numerosity", model._num[:na] >= 1), ("experience", model._exp[:na] >= 0),
                  ("stretch", model._stretch[:na] > 0), ("fitness", model._fitness[:na] >= 0),
                  ("error", model._eps[:na] >= 0), ("setsize", model._setsize[:na] > 0),
                  ("timestamp", (model._ts[:na] >= 0) & (model._ts[:na] <= t)))
        for key, ok in checks:
            if not ok.all():
                raise ValueError(f"{key!r} out of range")
        if params.condition == "axis" and np.any(model._angles[:na] != 0):
            raise ValueError("'angles' must be 0 for the axis-aligned condition")
        numsum = int(model._num[:na].sum())
        if numsum > params.max_population:
            raise ValueError(f"numerosity sum {numsum} exceeds max_population "
                             f"{params.max_population}")
        model._counters[:] = (na, t, numsum)
        _k.rebuild_caches(model._pop, na)
        return model
