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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["LocalSpace", "gram_matrices", "protected_space", "PROTECTED_RATIO"]

#: The default eigenvalue threshold: a kept direction changes the target's commands at least this many
#: times more than an average reference episode's.
PROTECTED_RATIO = 1000.0


@dataclass
class LocalSpace:
    """Where an LCEPS iteration may move: per-parameter weights and a projection of perturbations.

    weights (D,) in [0, 1] as in LCEPS (here 1 on the classifiers that keep a direction, else 0);
    bases: {classifier index: V (n1, r) orthonormal}; block: (m, n1), the shape of one W_i;
    episodes: how many episodes finding the space took.
    """

    weights: np.ndarray
    bases: dict
    block: tuple
    episodes: int = 0   #: episodes run to find the space (the target's and the reference ones)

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


def gram_matrices(policy, theta: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G (na, n1, n1), states (na,)): sum over theta's episodes to targets of a_i^2 z_i z_i^T per
    classifier, and the number of states each classifier matched."""
    model = policy.model
    na, n1 = model.n_active, model.n_in + 1
    fit, centre = np.asarray(model.fitness), np.asarray(model.centre)
    G = np.zeros((na, n1, n1))
    hits = np.zeros(na, dtype=np.int64)
    for x in policy.episode_inputs(theta, targets):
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
                    ratio: float = PROTECTED_RATIO) -> LocalSpace:
    """The LocalSpace of theta's episode to target, protecting theta's episodes to reference_targets.

    ratio: a kept direction changes the command along the target's episode at least ratio times more
    than along an average reference episode (see the module docstring).
    """
    model = policy.model
    m, n1 = model.n_out, model.n_in + 1
    g_tgt, h_tgt = gram_matrices(policy, theta, np.asarray(target, dtype=float).reshape(1, 2))
    ref = np.asarray(reference_targets, dtype=float).reshape(-1, 2)
    g_ref, h_ref = gram_matrices(policy, theta, ref)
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
    return LocalSpace(weights=weights.reshape(-1), bases=bases, block=(m, n1), episodes=1 + len(ref))
