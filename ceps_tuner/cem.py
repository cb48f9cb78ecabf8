"""Cross-entropy method (CEM) on a diagonal Gaussian over a flat policy parameter vector.

Notation and shapes, used throughout ``ceps_tuner``:

    D        number of policy parameters; theta is the prediction weights W of every XCSF classifier,
             D = n_classifiers * 6 * 7 (e.g. 21,000)
    N        samples per iteration (``CEMSettings.n_samples``)
    rho      elite fraction; n_e = max(1, floor(rho N)) elites per iteration
    mu       (D,) mean of the search distribution: the policy the search reports
    sigma2   (D,) diagonal of its covariance (the variance of each parameter)
    samples  (N, D) thetas drawn as theta_i = mu + sqrt(sigma2) * z_i, z_i ~ N(0, I)
    J        (N,) cost of each sample, lower is better (the discounted return of a reaching episode,
             negative when the target is reached); non-finite costs rank as +inf
    w        (D,) weights in [0, 1]: the share of an iteration's update each parameter takes (LCEPS);
             w = 1 everywhere is plain CEM (and GCEPS)

One CEM iteration (Alg. 1 of Marin & Sigaud), :func:`cem_update`:

    E        = the n_e samples of lowest cost (ties: lower sample index first)
    mu'      = (1 / n_e) sum_{theta in E} theta
    sigma2'  = (1 / n_e) sum_{theta in E} (theta - mu')^2 + sigma2_noise   (maximum-likelihood variance)

The weighted form used by LCEPS, :func:`weighted_update`, restricts that to the parameters with w > 0
and blends (:func:`blend`):

    mu_{k+1} = w mu' + (1 - w) mu_k,      sigma2_{k+1} = w sigma2' + (1 - w) sigma2_k

so CEM, GCEPS and LCEPS are one updater with different w; parameters with w = 0 keep their mean and
variance bit for bit, and are sampled with sigma = 0 (bit-identical to the mean).

Why sigma2_noise = 1e-4 by default: the maximum-likelihood elite variance shrinks every iteration even
where the costs carry no signal (by (n_e - 1) / n_e in expectation, plus the selection), so without a
floor CEM stops exploring early; with 21,000 parameters most of them carry little signal per
iteration. With the floor, the no-signal equilibrium is sigma2 = n_e sigma2_noise = 0.008 at N = 100,
rho = 0.8 (std 0.09, against the paper's sigma2_0 = 0.1, std 0.32), and the floor itself, std 0.01, is
about 1 % of the command range [0, 1] per unit of normalised input. Measured on |theta - theta*|^2,
D = 10, 8 seeds, paper's N and rho: 1e-4 comes within 0.05 of theta* in 64-119 iterations and settles
at 0.008-0.015 (max abs); 1e-3 is faster (39-67) but settles at 0.03-0.05; 1e-5 settles at 0.003-0.005
but needs 122-280; 1e-6 collapses before reaching theta* in 3 of 8 runs. Rollouts are the expensive
part, so the default takes the fast end that still settles to about 1e-2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
import numpy as np

from arm_sim.settings import SettingsMixin, setting

__all__ = ["CEMSettings", "Distribution", "CEMRecord", "CEMResult", "CEM", "n_elites", "cem_update",
           "blend", "weighted_update", "sample"]


# ---------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class CEMSettings(SettingsMixin):
    """Constants of one CEM strategy (the paper's values by default). Seeds live with the caller."""

    n_samples: int = setting(100, "samples theta per iteration (N)", "", 2, 1_000_000)
    elite_fraction: float = setting(0.8, "fraction rho of the samples kept as elites, "
                                    "n_e = max(1, floor(rho N)); must be > 0", "", 0.0, 1.0)
    sigma2_init: float = setting(0.1, "initial variance sigma2_0 of every parameter; must be > 0",
                                 "theta^2", 0.0, 1e6)
    sigma2_noise: float = setting(1e-4, "variance added to the elite variance each iteration, a "
                                  "floor against premature convergence (no-signal equilibrium "
                                  "n_e * sigma2_noise)", "theta^2", 0.0, 1e6)

    def __post_init__(self):
        super().__post_init__()
        if self.elite_fraction <= 0.0:
            raise ValueError("CEMSettings.elite_fraction must be > 0")
        if self.sigma2_init <= 0.0:
            raise ValueError("CEMSettings.sigma2_init must be > 0")


# ------------------------------------------------------------------------------------ distribution
def _frozen_vector(x, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64, copy=True)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must have shape (D,) with D >= 1, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Distribution:
    """Diagonal Gaussian N(mean, diag(var)); both (D,), stored as read-only float64 copies."""

    mean: np.ndarray
    var: np.ndarray

    def __post_init__(self):
        mean, var = _frozen_vector(self.mean, "mean"), _frozen_vector(self.var, "var")
        if var.shape != mean.shape:
            raise ValueError(f"var {var.shape} and mean {mean.shape} must have the same shape")
        if (var < 0.0).any():
            raise ValueError("var must be >= 0")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "var", var)

    @property
    def dim(self) -> int:
        """D."""
        return self.mean.size


# --------------------------------------------------------------------------------- pure functions
def n_elites(n: int, rho: float) -> int:
    """n_e = max(1, floor(rho n)) (with 1e-9 slack so that e.g. 0.29 * 100 gives 29)."""
    return max(1, min(n, math.floor(rho * n + 1e-9)))


def _active(w, dim: int) -> np.ndarray | None:
    """(D,) bool w > 0, or None when w is None (every parameter active)."""
    if w is None:
        return None
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (dim,):
        raise ValueError(f"weights must have shape ({dim},), got {w.shape}")
    return w > 0.0


def sample(dist: Distribution, n: int, rng: np.random.Generator, mask=None,
           out: np.ndarray | None = None) -> np.ndarray:
    """n samples (n, D) of dist: mean + sqrt(var) * N(0, 1).

    Where var == 0, or where mask (D,) bool is False, a sample equals the mean bit for bit (those
    entries are copied, not computed). Only the other entries consume normal deviates from rng.
    out: optional float64 C-contiguous (n, D) array to write into (returned).
    """
    active = dist.var > 0.0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (dist.dim,):
            raise ValueError(f"mask must have shape ({dist.dim},), got {mask.shape}")
        active &= mask
    if out is None:
        out = np.empty((n, dist.dim))
    elif out.shape != (n, dist.dim) or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float64 array of shape ({n}, {dist.dim})")
    if active.all():
        rng.standard_normal(out=out)
        out *= np.sqrt(dist.var)
        out += dist.mean
    else:
        out[:] = dist.mean
        if active.any():
            cols = np.flatnonzero(active)
            out[:, cols] += rng.standard_normal((n, cols.size)) * np.sqrt(dist.var[cols])
    return out


def _ranked_elites(costs: np.ndarray, rho: float) -> np.ndarray:
    """Indices of the elites, best first: the n_e lowest costs, ties by index, finite costs only."""
    finite = np.isfinite(costs)
    if not finite.any():
        raise ValueError("all costs are non-finite (NaN or inf): no sample can be an elite")
    ranked = np.argsort(np.where(finite, costs, np.inf), kind="stable")
    return ranked[:min(n_elites(costs.size, rho), int(finite.sum()))]


def cem_update(dist: Distribution, samples, costs, rho: float, sigma2_noise: float,
               mask=None) -> Distribution:
    """One CEM iteration (Alg. 1): the distribution fitted to the elites, plus sigma2_noise.

    Pure: no input is modified.

    Args:
        dist: the distribution the samples were drawn from (mean, var (D,)).
        samples: (N, D) thetas.
        costs: (N,) their costs, lower is better. NaN and +-inf count as +inf (worst) and are never
            elites while a finite cost remains (so fewer than n_e elites when fewer are finite).
        rho: elite fraction in (0, 1]; n_e = max(1, floor(rho N)), ties broken by sample index.
        sigma2_noise: variance (>= 0) added to the elite variance.
        mask: optional (D,) bool; where False, mean and var are returned unchanged (bit-identical).

    Returns:
        The new Distribution: mean = elite mean, var = elite variance (1/n_e) + sigma2_noise.

    Raises:
        ValueError: on shape mismatches, or when every cost is non-finite.
    """
    samples = np.asarray(samples, dtype=np.float64)
    costs = np.asarray(costs, dtype=np.float64)
    if samples.ndim != 2 or samples.shape[1] != dist.dim or samples.shape[0] < 1:
        raise ValueError(f"samples must have shape (N >= 1, {dist.dim}), got {samples.shape}")
    if costs.shape != (samples.shape[0],):
        raise ValueError(f"costs must have shape ({samples.shape[0]},), got {costs.shape}")
    if not 0.0 < rho <= 1.0:
        raise ValueError(f"rho must lie in (0, 1], got {rho}")
    if not sigma2_noise >= 0.0:
        raise ValueError(f"sigma2_noise must be >= 0, got {sigma2_noise}")
    elites = _ranked_elites(costs, rho)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (dist.dim,):
            raise ValueError(f"mask must have shape ({dist.dim},), got {mask.shape}")
        if mask.all():
            mask = None
    if mask is None:
        e = samples[elites]
    else:
        cols = np.flatnonzero(mask)
        e = samples[np.ix_(elites, cols)]
    mu = e.mean(axis=0)
    e -= mu  # e is a copy (fancy indexing): theta - mu' in place
    var = np.einsum("ij,ij->j", e, e) / e.shape[0] + sigma2_noise
    if mask is None:
        return Distribution(mu, var)
    mean_new, var_new = dist.mean.copy(), dist.var.copy()
    mean_new[cols], var_new[cols] = mu, var
    return Distribution(mean_new, var_new)


def blend(dist_old: Distribution, dist_new: Distribution, w) -> Distribution:
    """mu = w mu_new + (1 - w) mu_old and var = w var_new + (1 - w) var_old, per parameter.

    w: (D,) (or a scalar) in [0, 1]. Where w == 0 the old values and where w == 1 the new values are
    returned bit for bit.
    """
    if dist_old.dim != dist_new.dim:
        raise ValueError(f"dimensions differ: {dist_old.dim} and {dist_new.dim}")
    w = np.broadcast_to(np.asarray(w, dtype=np.float64), (dist_old.dim,))
    if not np.isfinite(w).all() or (w < 0.0).any() or (w > 1.0).any():
        raise ValueError("weights w must be finite and lie in [0, 1]")

    def mix(old, new):
        out = w * new + (1.0 - w) * old
        return np.where(w == 0.0, old, np.where(w == 1.0, new, out))

    return Distribution(mix(dist_old.mean, dist_new.mean), mix(dist_old.var, dist_new.var))


def weighted_update(dist: Distribution, samples, costs, rho: float, sigma2_noise: float,
                    w=None, pool=None) -> Distribution:
    """The one updater: CEM (w None) or its weighted form (LCEPS), pure.

    w None: :func:`cem_update` on every parameter. w (D,) in [0, 1]: ``cem_update`` restricted to
    w > 0, then :func:`blend` of the old and new distributions with w.

    pool: optional callable pool(var (D,), sigma2_noise) -> var (D,), applied to the fitted variance
    before the blend. For samples confined to a subspace (ceps_tuner.protected.LocalSpace
    .pool_variance): the per-coordinate elite variance of projected samples is the sampling variance
    times each coordinate's leverage (r / n1 on average), so fitting it coordinate by coordinate
    would shrink the exploration by that factor every iteration whatever the costs say; pooling
    refits it per kept direction instead.
    """
    if w is None:
        new = cem_update(dist, samples, costs, rho, sigma2_noise)
        return new if pool is None else Distribution(new.mean, pool(new.var, sigma2_noise))
    new = cem_update(dist, samples, costs, rho, sigma2_noise, mask=_active(w, dist.dim))
    if pool is not None:
        new = Distribution(new.mean, pool(new.var.copy(), sigma2_noise))
    return blend(dist, new, w)


# ------------------------------------------------------------------------------------ ask / tell
@dataclass(frozen=True)
class CEMRecord:
    """One iteration of :class:`CEM`, as told.

    iteration: 0-based index k (samples drawn from mu_k, sigma2_k); best_cost, mean_cost: lowest and
    mean finite sample cost; n_elites: elites used; n_nonfinite: samples with a non-finite cost;
    n_active: parameters updated (w > 0; D for plain CEM).
    """

    iteration: int
    best_cost: float
    mean_cost: float
    n_elites: int
    n_nonfinite: int
    n_active: int


@dataclass(frozen=True)
class CEMResult:
    """State of a :class:`CEM` run: the best sample told so far and the current distribution.

    best_theta (D,) (None before the first tell), best_cost (inf before), mean and var (D,),
    iterations told, history of :class:`CEMRecord`.
    """

    best_theta: np.ndarray | None
    best_cost: float
    mean: np.ndarray
    var: np.ndarray
    iterations: int
    history: tuple


@dataclass
class _CEMState:
    """What changes during a CEM run."""

    dist: Distribution
    iteration: int = 0
    best_theta: np.ndarray | None = None
    best_cost: float = math.inf
    history: list = field(default_factory=list)


class CEM:
    """CEM with an ask/tell interface over :func:`weighted_update`.

    Constants (``settings``, ``max_iterations``) are fixed at construction; the changing state (the
    distribution, the iteration count, the best sample) lives apart and is read through
    ``distribution`` and ``result``.

    Args:
        mean: (D,) initial mean mu_0.
        settings: CEMSettings (N, rho, sigma2_0, sigma2_noise).
        var: optional (D,) initial variances; default sigma2_init everywhere.
        max_iterations: budget for ``stop()``; None = never stops by itself.
    """

    def __init__(self, mean, settings: CEMSettings = CEMSettings(), var=None,
                 max_iterations: int | None = None):
        mean = np.asarray(mean, dtype=np.float64)
        if var is None:
            var = np.full(mean.shape, settings.sigma2_init)
        if max_iterations is not None and max_iterations < 0:
            raise ValueError("max_iterations must be >= 0 or None")
        self.settings = settings
        self.max_iterations = max_iterations
        self._state = _CEMState(Distribution(mean, var))

    @property
    def distribution(self) -> Distribution:
        """The current (mu_k, sigma2_k)."""
        return self._state.dist

    def ask(self, rng: np.random.Generator, weights=None,
            out: np.ndarray | None = None) -> np.ndarray:
        """N samples (N, D) of the current distribution; sigma = 0 where weights (D,) == 0.

        out: optional (N, D) float64 array to write the samples into (e.g. rows of a larger batch).
        """
        return sample(self._state.dist, self.settings.n_samples, rng,
                      _active(weights, self._state.dist.dim), out)

    def tell(self, samples, costs, weights=None, pool=None) -> CEMRecord:
        """Update the distribution from samples (N, D) and their costs (N,); weights as in ask;
        pool as in :func:`weighted_update` (a refit of the variance of subspace-confined samples).

        Returns the iteration's CEMRecord (also appended to the history).
        """
        st, s = self._state, self.settings
        costs = np.asarray(costs, dtype=np.float64)
        st.dist = weighted_update(st.dist, samples, costs, s.elite_fraction, s.sigma2_noise, weights,
                                  pool)
        finite = np.isfinite(costs)
        best = int(np.argmin(np.where(finite, costs, np.inf)))
        if costs[best] < st.best_cost:
            st.best_cost = float(costs[best])
            st.best_theta = np.array(samples[best], dtype=np.float64)
        n_active = st.dist.dim if weights is None else int(np.count_nonzero(np.asarray(weights) > 0))
        record = CEMRecord(iteration=st.iteration, best_cost=float(costs[best]),
                           mean_cost=float(costs[finite].mean()),
                           n_elites=min(n_elites(costs.size, s.elite_fraction), int(finite.sum())),
                           n_nonfinite=int(costs.size - finite.sum()), n_active=n_active)
        st.history.append(record)
        st.iteration += 1
        return record

    def recentre(self, mean) -> None:
        """Move the distribution's mean to mean (D,), keeping its variance (e.g. back to a mean that
        kept a constraint the last update broke)."""
        self._state.dist = Distribution(mean, self._state.dist.var)

    def stop(self) -> bool:
        """True when max_iterations iterations have been told."""
        return self.max_iterations is not None and self._state.iteration >= self.max_iterations

    @property
    def result(self) -> CEMResult:
        """Best sample, current distribution, iteration count and history."""
        st = self._state
        return CEMResult(best_theta=None if st.best_theta is None else st.best_theta.copy(),
                         best_cost=st.best_cost, mean=st.dist.mean, var=st.dist.var,
                         iterations=st.iteration, history=tuple(st.history))
