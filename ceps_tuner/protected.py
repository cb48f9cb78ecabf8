"""Protected LCEPS (ours): perturb a target's classifiers only in directions other movements do not see.

The paper's LCEPS moves every parameter of every classifier the target's trajectory matched. Most of
those classifiers are matched by the learning set's movements too (on B, 40 of the 52), so tuning one
target disturbs the others (LCEPS on B moves the mean J over L by 76 %). Dropping the shared
classifiers ("exclusive") keeps L but leaves little to tune (16 % of B's gap). The prediction is
linear in the weights, so the right restriction is finer than whole classifiers:

    y(x) = sum_i a_i(x) W_i z_i(x),   a_i(x) = F_i / sum_{j in M(x)} F_j,   z_i(x) = (1, x - c_i)

(M(x) the classifiers matching x, F their fitnesses). A change dW_i of classifier i moves the command
at state x by a_i(x) dW_i z_i(x): at the states of the protected movements (the reference targets,
e.g. L, run by the current policy) by an amount set by the Gram matrix

    G_ref,i = (1 / n_ref) sum_{ref episodes} sum_{states x matched by i} a_i(x)^2 z_i(x) z_i(x)^T

(n1 x n1, the same for each of the m output rows), and at the target's own states by G_tgt,i (one
episode). The generalised eigenvectors of (G_tgt,i, G_ref,i) with eigenvalue lambda >= ratio span
the directions in which the target's episode sees at least `ratio` times more change than an average
protected episode; any combination of them does too (they are G_ref- and G_tgt-orthogonal). The
search samples only there: each perturbation block of classifier i (its m rows of n1 weights) is
projected onto that span (an orthonormal basis V_i, so the variance per kept direction is the
sampling variance). Classifiers no protected state matches keep all n1 directions; where no
direction qualifies, classifier i does not move. A protected movement's states then see a command
change ratio times smaller than the target's; since the closed loop is deterministic, a reference
episode whose every state sees no change at all is exactly the same episode.

Cost per LCEPS iteration: one recorded episode on the target and one on each reference target (as
the "share" weighting), plus a generalised eigenproblem of size n1 per matched classifier.

Three things make the search work inside that space (issue 5; measured from the DAgger policy that
`adaptive-reach reproduce --profile quick` retrains, where the earlier form closed 18 % of B's gap in
50 iterations against 88 % from the shipped policy):

* The variance is refit per kept direction (:meth:`LocalSpace.pool_variance`). CEM fits a diagonal
  variance, coordinate by coordinate, to the elites; of projected samples that is the sampling
  variance times each coordinate's leverage diag(V_i V_i^T), r_i / n1 on average, so the
  exploration of every shared classifier shrank by about that factor per iteration whatever the
  costs said (1/7 for one kept direction; on B the median variance fell from 0.01 to 4.8e-4 in one
  iteration and to 1.7e-5 in eight) and the search went on in the few free classifiers only.
* The best evaluated sample is kept (ceps_tuner.tuning.tune, keep_best). The goal set is a threshold:
  B's episode from the retrained policy leaves every classifier's receptive field once it passes B
  (no classifier matches its last 110 states, so nothing can bring it back) and the allowed
  directions carry only 0.5-1 % of the command sensitivity on the approach, so the few samples that
  reach are narrow hits that the average of the elites (CEM's mean) does not reach. Episodes are
  deterministic, so a sample's cost is exact and keeping the best is not a winner's curse.
* A check of the reference costs (:func:`reference_admissible`). The protection is first order in the
  commands, but a reference episode that only just reaches its goal (L[21] from the retrained policy
  enters the goal set at 0.0475 m/s against the 0.05 m/s bound) is tipped out of it by command
  changes of 1e-4, costing about 5 % of L's mean J. The reference episodes are run at every mean
  anyway, so their costs are a free exact check: a mean that breaks them is replaced by the last one
  that did not, and a kept best sample is checked on them before it is returned.

With the three, the paper's sigma2_0 = 0.1 can be used (the reproduce profiles' protected_sigma2_init):
over seeds 0-4, 50 iterations of N = 100, rho 0.2, sigma2_noise 1e-6, goal weight 0.2 closed 82-95 %
of B's gap from the retrained policy and 65-87 % from the shipped one, 94-102 % of A's, with L's mean J
within 0.13 % (the check reverted up to 11 means on A from the retrained policy).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.linalg

__all__ = ["LocalSpace", "gram_matrices", "protected_space", "PROTECTED_RATIO",
           "REFERENCE_TOLERANCE", "reference_admissible"]

#: The default eigenvalue threshold: a kept direction changes the target's commands at least this many
#: times more than an average reference episode's.
PROTECTED_RATIO = 1000.0
#: The default admissibility of a mean: the mean J over the reference episodes may rise by at most this
#: fraction of its starting magnitude (1 %; one reference episode that stops reaching its goal costs
#: about 5 % over the 50 targets of L, so any such loss is caught).
REFERENCE_TOLERANCE = 0.01


def reference_admissible(costs, baseline, tolerance: float = REFERENCE_TOLERANCE) -> bool:
    """True when the mean of the reference costs (n_ref,) exceeds the mean of baseline (n_ref,) by at
    most tolerance x |mean baseline| (an improvement is always admissible)."""
    costs, baseline = np.asarray(costs, dtype=float), np.asarray(baseline, dtype=float)
    rise = float(costs.mean() - baseline.mean())
    return bool(np.isfinite(rise) and rise <= tolerance * abs(float(baseline.mean())))


@dataclass
class LocalSpace:
    """Where an LCEPS iteration may move: per-parameter weights and a projection of perturbations.

    weights (D,) in [0, 1] as in LCEPS (here 1 on the classifiers that keep a direction, else 0);
    bases: {classifier index: V (n1, r) orthonormal}; block: (m, n1), the shape of one W_i;
    episodes: how many episodes finding the space took.

    Found by running theta's episodes, the space also carries what they cost: target_cost (J of the
    target's episode) and reference_costs (J (n_ref,) of each reference episode), at no extra
    episode. admissible: whether theta itself keeps the reference movements (None: not judged; set
    by a caller that knows their starting costs, e.g. ceps_tuner.tuning.PolicyEvaluator with
    :func:`reference_admissible`; LCEPS goes back to the last admissible mean when it gets a space
    that is not, see ceps_tuner.search.LCEPS).
    """

    weights: np.ndarray
    bases: dict
    block: tuple
    episodes: int = 0   #: episodes run to find the space (the target's and the reference ones)
    target_cost: float = float("nan")
    reference_costs: Optional[np.ndarray] = None
    admissible: Optional[bool] = None

    @property
    def dimension(self) -> int:
        """Free directions in all: m x sum_i r_i."""
        return int(self.block[0] * sum(v.shape[1] for v in self.bases.values()))

    def project(self, deltas: np.ndarray) -> np.ndarray:
        """Project perturbations (N, D) onto the space, in place; returns deltas."""
        m, n1 = self.block
        d = deltas.reshape(deltas.shape[0], -1, m, n1)
        keep = np.zeros(d.shape[1], dtype=bool)
        for i, v in self.bases.items():
            keep[i] = True
            d[:, i] = (d[:, i] @ v) @ v.T
        d[:, ~keep] = 0.0
        return deltas

    def pool_variance(self, var: np.ndarray, sigma2_noise: float = 0.0) -> np.ndarray:
        """The CEM variance refit per kept direction (in place on var (D,); returns var).

        The samples are mu + P_i d with d ~ N(0, diag(sigma2)) and P_i = V_i V_i^T, so the elite
        deviations of one row of W_i lie in span(V_i) and the per-coordinate elite variance that
        CEM fits is (for an isotropic sigma2) sigma2 times the coordinate's leverage diag(P_i),
        which averages r_i / n1: fitted per coordinate, the exploration would shrink by about that
        factor every iteration whatever the costs (x 1/7 for one kept direction of 7) and reach the
        noise floor within a few iterations. Instead, for each classifier with a proper subspace
        (r_i < n1) and each of its m rows, the elite variance is pooled into the maximum-likelihood
        variance of an isotropic Gaussian on span(V_i): sigma2 = (trace of the row's elite variance
        - n1 sigma2_noise) / r_i + sigma2_noise, written to all n1 coordinates. An isotropic
        variance does not depend on the basis, so it also carries over unchanged when the next
        iteration re-bases the space (the mean moved). Classifiers that keep every direction keep
        CEM's per-coordinate variance.
        """
        m, n1 = self.block
        v = var.reshape(-1, m, n1)
        for i, basis in self.bases.items():
            r = basis.shape[1]
            if r < n1:
                pooled = (v[i].sum(axis=1) - n1 * sigma2_noise) / r + sigma2_noise
                v[i] = np.maximum(pooled, sigma2_noise)[:, None]
        return var


def gram_matrices(policy, theta: np.ndarray, targets: np.ndarray,
                  inputs: Optional[list] = None) -> tuple[np.ndarray, np.ndarray]:
    """(G (na, n1, n1), states (na,)): sum over theta's episodes to targets of a_i^2 z_i z_i^T per
    classifier, and the number of states each classifier matched. inputs: those episodes' inputs
    (XCSFPolicy.episode_data) when already run."""
    model = policy.model
    na, n1 = model.n_active, model.n_in + 1
    fit, centre = np.asarray(model.fitness), np.asarray(model.centre)
    G = np.zeros((na, n1, n1))
    hits = np.zeros(na, dtype=np.int64)
    if inputs is None:
        inputs = policy.episode_inputs(theta, targets)
    for x in inputs:
        match = model.match(x)
        fm = match * fit
        total = fm.sum(axis=1, keepdims=True)
        # the kernel's rule: fitness-weighted over the matched set, the plain mean if all F are 0
        a = np.where(total > 0, fm / np.where(total > 0, total, 1.0), match / np.maximum(match.sum(1, keepdims=True), 1))
        for i in np.flatnonzero(match.any(axis=0)):
            rows = match[:, i]
            z = np.empty((int(rows.sum()), n1))
            z[:, 0] = 1.0
            z[:, 1:] = x[rows] - centre[i]
            z *= a[rows, i][:, None]
            G[i] += z.T @ z
            hits[i] += int(rows.sum())
    return G, hits


def protected_space(policy, theta: np.ndarray, target: np.ndarray, reference_targets: np.ndarray,
                    ratio: float = PROTECTED_RATIO, params=None) -> LocalSpace:
    """The LocalSpace of theta's episode to target, protecting theta's episodes to reference_targets.

    ratio: a kept direction changes the command along the target's episode at least ratio times more
    than along an average reference episode (see the module docstring). params: the plant the
    episodes run on (default the policy's). The space's admissible is left None (not judged).
    """
    model = policy.model
    m, n1 = model.n_out, model.n_in + 1
    target = np.asarray(target, dtype=float).reshape(1, 2)
    x_tgt, j_tgt = policy.episode_data(theta, target, params)
    g_tgt, h_tgt = gram_matrices(policy, theta, target, x_tgt)
    ref = np.asarray(reference_targets, dtype=float).reshape(-1, 2)
    x_ref, j_ref = policy.episode_data(theta, ref, params)
    g_ref, h_ref = gram_matrices(policy, theta, ref, x_ref)
    g_ref /= len(ref)
    bases = {}
    for i in np.flatnonzero(h_tgt > 0):
        if h_ref[i] == 0:
            bases[int(i)] = np.eye(n1)
            continue
        eps = 1e-9 * np.trace(g_tgt[i]) + 1e-300
        lam, vec = scipy.linalg.eigh(g_tgt[i], g_ref[i] + eps * np.eye(n1))
        vec = vec[:, lam >= ratio]
        if vec.shape[1]:
            bases[int(i)] = np.linalg.qr(vec)[0]
    weights = np.zeros((model.n_active, m * n1))
    weights[list(bases)] = 1.0
    return LocalSpace(weights=weights.reshape(-1), bases=bases, block=(m, n1), episodes=1 + len(ref),
                      target_cost=float(j_tgt[0]), reference_costs=j_ref)
