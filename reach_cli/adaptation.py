"""Adaptation of the reaching policy to a changed arm: identify the arm from real episodes, search on the
identified model (virtual rollouts), accept a version only after real episodes confirm it; and the
model-free baseline (the same search scored on real episodes only).

This spans three cores (arm_sim's plant and identification, xcsf_policy's policy, ceps_tuner's CEM), so
it lives here, above them.

The search space: an affine map of the policy's output, u' = clip(T p(x) + b + K x), with p(x) the XCSF
prediction and x the policy's input (T = I + dT, 6 x 6; b, 6; K, 6 x 6: phi has 78 numbers).  It is
exactly a new parameter vector of the same XCSF: every matched classifier's linear model on
z = (1, x - c_i) becomes W_i' = T W_i + [b + K c_i, K] (the prediction is a fitness-weighted mean of
the W_i z, weights summing to 1), so a version the tuner publishes is an ordinary theta that the policy
node loads, with conditions unchanged.  Why this space and not theta itself: a weakened muscle wants
its command scaled (T), more damping wants a velocity term (K on the qd inputs), a payload wants
larger commands in early motion; 78 numbers search in tens of iterations where 21,000 weights perturbed
at random first wreck every movement (measured: GCEPS over L on the 1 kg arm, sigma2 0.01, fell from
J -0.0020 to +0.26 and took 14 iterations to climb back).  The model-based start: T = diag(1 / f) for
the identified force scales and the K that cancels the identified extra damping torque.

"Real" episodes: `RealArm` runs episodes on the true (changed) arm and counts them; offline it is the
plant with the true parameters (the simulator node runs the same code), live it is the simulator
through ROS.  The identified model never sees the true parameters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from arm_sim import ArmParams, bags, rollout
from arm_sim.identify import IdentificationResult, NotIdentifiable, identify
from arm_sim.perturbation import PlantChange
from ceps_tuner.cem import CEM, CEMSettings

N_PHI = 78
#: The adapter's search: 50 samples, elites 0.2, a small variance (the map acts on every command).
ADAPT_CEM = CEMSettings(n_samples=50, elite_fraction=0.2, sigma2_init=3e-4, sigma2_noise=1e-7)
GOAL_WEIGHT = 0.2         # search cost J + this x closest approach to the goal set, as tune's default


# ---------------------------------------------------------------------------------------------------
# The adapter space
# ---------------------------------------------------------------------------------------------------
def unpack(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T (S, 6, 6), b (S, 6), K (S, 6, 6)) of adapter vectors phi (S, 78) or (78,)."""
    phi = np.atleast_2d(np.asarray(phi, dtype=float))
    if phi.shape[1] != N_PHI:
        raise ValueError(f"an adapter vector has {N_PHI} values, got {phi.shape[1]}")
    T = np.eye(6)[None] + phi[:, :36].reshape(-1, 6, 6)
    return T, phi[:, 36:42], phi[:, 42:].reshape(-1, 6, 6)


def adapted_theta(policy, phi: np.ndarray, theta: Optional[np.ndarray] = None) -> np.ndarray:
    """The XCSF parameter vector whose policy is u' = clip(T p(x) + b + K x) (see the module docstring)."""
    T, b, K = (a[0] for a in unpack(phi))
    model = policy.model
    theta = policy.get_param_vector() if theta is None else np.asarray(theta, dtype=float)
    W = theta.reshape(model.n_active, model.n_out, model.n_in + 1)
    c = np.asarray(model.centre, dtype=float)                        # (na, 6)
    out = np.einsum("ij,njk->nik", T, W)
    out[:, :, 0] += b[None, :] + c @ K.T
    out[:, :, 1:] += K[None, :, :]
    return out.reshape(-1)


def adapter_policy(policy, phis: np.ndarray, sample_of_episode: np.ndarray, theta=None) -> Callable:
    """A rollout policy where episode b runs the adapter phis[sample_of_episode[b]] on the policy (the
    same commands as policy with adapted_theta, without building a theta per sample)."""
    T, b, K = unpack(phis)
    sample_of_episode = np.asarray(sample_of_episode, dtype=np.int64)
    model = policy.model
    theta = None if theta is None else np.asarray(theta, dtype=float)[None, :]

    def act(state, target, rows, k):
        x = policy.inputs(state, target)
        if theta is None:
            u = model.predict(x)
        else:
            u = model.predict_with_params(x, theta, np.zeros(x.shape[0], dtype=np.int64))
        s = sample_of_episode[rows]
        v = np.einsum("bij,bj->bi", T[s], u) + b[s] + np.einsum("bij,bj->bi", K[s], x)
        v[~model.match(x).any(axis=1)] = 0.0             # the default action where nothing matches
        return np.clip(v, 0.0, 1.0)

    return act


def model_based_start(policy, base: ArmParams, change: PlantChange) -> np.ndarray:
    """The adapter that undoes the identified force scales and extra damping torque (T = diag(1/f),
    K on the velocity inputs); the payload is left to the search."""
    phi = np.zeros(N_PHI)
    f = np.maximum(change.force_scale_array, 0.05)
    phi[:36] = (np.diag(1.0 / f) - np.eye(6)).reshape(-1)
    changed = change.apply(base)
    # Extra damping torque dB qd, qd = x[4:6] * v_bound (the policy's velocity input): the muscle
    # commands that produce it on the changed arm, by the pseudo-inverse of its torque map.
    v_bound = float(policy.settings.velocity_bound)
    dB = changed.damping_array - base.damping_array
    g = changed.torque_map                                           # (6, 2): tau = u @ g
    pinv = g @ np.linalg.inv(g.T @ g)                                # (6, 2)
    K = np.zeros((6, 6))
    K[:, 4:6] = pinv @ dB * v_bound
    phi[42:] = K.reshape(-1)
    return phi


# ---------------------------------------------------------------------------------------------------
# Episodes: real and virtual
# ---------------------------------------------------------------------------------------------------
class Arm:
    """Scores adapters by episodes on one plant (params), counting them."""

    def __init__(self, policy, params: ArmParams, theta: Optional[np.ndarray] = None):
        self.policy = policy
        self.params = params
        self.theta = theta
        self.episodes = 0

    def run(self, phis: np.ndarray, targets: np.ndarray, record: bool = False):
        phis = np.atleast_2d(phis)
        targets = np.asarray(targets, dtype=float).reshape(-1, 2)
        s, m = phis.shape[0], targets.shape[0]
        # Each adapter as its theta (adapted_theta: the same commands as adapter_policy to rounding),
        # through the policy's batched per-sample path, which matches each target's slice of the
        # inputs once: twice as fast as adapter_policy's matching of every row at every step.
        thetas = np.stack([adapted_theta(self.policy, phi, self.theta) for phi in phis])
        res = rollout(self.params, self.policy.with_samples(thetas, np.repeat(np.arange(s), m)),
                      np.tile(targets, (s, 1)), record=record)
        self.episodes += s * m
        return res

    def costs(self, phis: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Search cost (S,) of each adapter: the mean over targets of J + GOAL_WEIGHT x goal gap."""
        phis = np.atleast_2d(phis)
        res = self.run(phis, targets)
        return (res.J + GOAL_WEIGHT * res.goal_gap).reshape(phis.shape[0], -1).mean(axis=1)


class RealArm(Arm):
    """The true (changed) arm: its episodes are the real ones, counted against the budget."""


@dataclass
class SearchRecord:
    iteration: int
    best_cost: float
    mean_cost: float
    episodes: int                      # episodes of the arm the search ran on, so far
    elapsed: float


def search(arm: Arm, targets: np.ndarray, rng: np.random.Generator, iterations: int,
           phi0: Optional[np.ndarray] = None, cem: CEMSettings = ADAPT_CEM,
           stop_cost: Optional[float] = None, progress: Optional[Callable] = None
           ) -> tuple[np.ndarray, float, list]:
    """CEM over the adapter on arm's episodes; returns (best phi evaluated, its cost, records).

    The mean is evaluated each iteration (one more batch of episodes) and the lowest-cost mean or
    sample is kept.  stop_cost: stop as soon as a mean costs at most this (the model-free baseline
    stops when it matches the model-based result)."""
    phi0 = np.zeros(N_PHI) if phi0 is None else np.asarray(phi0, dtype=float)
    opt = CEM(phi0, cem)
    best_phi, best = phi0.copy(), float(arm.costs(phi0, targets)[0])
    records = []
    t0 = time.perf_counter()
    for it in range(int(iterations)):
        x = opt.ask(rng)
        j = arm.costs(x, targets)
        opt.tell(x, j)
        mean = np.asarray(opt.distribution.mean)
        jm = float(arm.costs(mean, targets)[0])
        i = int(np.argmin(j))
        for cand, cost in ((x[i], float(j[i])), (mean, jm)):
            if cost < best:
                best_phi, best = np.array(cand), cost
        rec = SearchRecord(it, float(j.min()), jm, arm.episodes, time.perf_counter() - t0)
        records.append(rec)
        if progress is not None:
            progress(rec)
        if stop_cost is not None and best <= stop_cost:
            break
    return best_phi, best, records


# ---------------------------------------------------------------------------------------------------
# Model-based adaptation
# ---------------------------------------------------------------------------------------------------
@dataclass
class AdaptationResult:
    theta: np.ndarray                       # the accepted parameter vector (the policy's own if none)
    phi: np.ndarray
    accepted: bool
    real_episodes: int
    virtual_episodes: int
    identification: Optional[IdentificationResult]
    confirmations: list = field(default_factory=list)    # per candidate: dict of the real check
    search: list = field(default_factory=list)            # SearchRecord per iteration
    wall_s: float = 0.0
    reason: str = ""


def adapt_model_based(policy, real: RealArm, targets: np.ndarray, rng: np.random.Generator,
                      iterations: int = 20, identify_episodes: int = 10, confirm_episodes: int = 10,
                      max_candidates: int = 3, min_success: float = 0.95, budget: int = 50,
                      base: Optional[ArmParams] = None, progress: Optional[Callable] = None,
                      cem: CEMSettings = ADAPT_CEM,
                      search_targets: Optional[np.ndarray] = None) -> AdaptationResult:
    """Identify the arm from identify_episodes real episodes of the current policy (the first targets),
    search the adapter on the identified model, and accept the best candidate once confirm_episodes real
    episodes (the same targets) reach at least min_success of them and cost less than the current
    policy's did there.  A candidate the real arm rejects adds its episodes to the identification data
    and the search starts again from it; at most max_candidates, and never more than budget real
    episodes in all.  search_targets: the targets the search scores candidates on (default: targets;
    spread_targets(L, 10) costs a fifth of L's virtual episodes for L's J within 1-2 % of it)."""
    t0 = time.perf_counter()
    base = base or policy.params
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    check = targets[:identify_episodes]
    zero = np.zeros(N_PHI)
    res0 = real.run(zero, check, record=True)
    data = bags.episodes_from_rollout(real.params, res0, "policy")
    before_J = float(res0.J.mean())
    virtual = 0
    result = AdaptationResult(theta=policy.get_param_vector().copy(), phi=zero, accepted=False,
                              real_episodes=real.episodes, virtual_episodes=0, identification=None)
    phi_start = None
    for cand in range(max_candidates):
        if real.episodes + len(check) > budget:
            result.reason = f"the real-episode budget ({budget}) is spent"
            break
        try:
            ident = identify(base, data)
        except NotIdentifiable as exc:
            result.reason = f"not identified: {exc}"
            break
        result.identification = ident
        model = Arm(policy, ident.params(base))
        phi_start = model_based_start(policy, base, ident.change) if phi_start is None else phi_start
        phi, cost, records = search(model, targets if search_targets is None else search_targets,
                                     rng, iterations, phi0=phi_start, cem=cem,
                                     progress=progress)
        virtual += model.episodes
        result.search.extend(records)
        predicted = model.run(phi, check)
        virtual += len(check)
        got = real.run(phi, check, record=True)
        conf = {"candidate": cand, "model_cost": cost, "predicted_J": float(predicted.J.mean()),
                "real_J": float(got.J.mean()), "real_success": float(got.reached.mean()),
                "before_J": before_J, "real_episodes": real.episodes}
        ok = conf["real_success"] >= min_success and conf["real_J"] < before_J
        conf["accepted"] = bool(ok)
        result.confirmations.append(conf)
        if ok:
            result.phi, result.accepted = phi, True
            result.theta = adapted_theta(policy, phi)
            break
        # The real arm disagreed with the model: learn from these episodes too, start from the candidate
        data = data + bags.episodes_from_rollout(real.params, got, "policy:candidate",
                                                 first_id=len(data) + 1)
        phi_start = phi
        # (the candidate's episodes ran the adapted policy: still the same arm, so valid for identification)
    if not result.accepted and not result.reason:
        result.reason = "no candidate passed the real episodes' check"
    result.real_episodes = real.episodes
    result.virtual_episodes = virtual
    result.wall_s = time.perf_counter() - t0
    return result


def adapt_model_free(policy, real: RealArm, targets: np.ndarray, rng: np.random.Generator,
                     iterations: int = 20, stop_cost: Optional[float] = None,
                     progress: Optional[Callable] = None, cem: CEMSettings = ADAPT_CEM) -> AdaptationResult:
    """The baseline: the same adapter search, every candidate scored on real episodes, from the identity
    (nothing is known about the change); stops early once a mean costs at most stop_cost."""
    t0 = time.perf_counter()
    phi, cost, records = search(real, targets, rng, iterations, stop_cost=stop_cost, cem=cem,
                                 progress=progress)
    return AdaptationResult(theta=adapted_theta(policy, phi), phi=phi, accepted=True,
                            real_episodes=real.episodes, virtual_episodes=0, identification=None,
                            search=records, wall_s=time.perf_counter() - t0,
                            reason="" if stop_cost is None or cost <= stop_cost else
                            f"stopped after {iterations} iterations at cost {cost:.5f} (> {stop_cost:.5f})")


def spread_targets(targets: np.ndarray, n: int) -> np.ndarray:
    """n of targets spread over them (every len/n-th), all of them if n is 0 or >= their number."""
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    if n <= 0 or n >= len(targets):
        return targets
    return targets[np.linspace(0, len(targets) - 1, int(n)).round().astype(int)]


def evaluate_theta_on(policy, params: ArmParams, theta: np.ndarray, targets: np.ndarray) -> dict:
    """Success, mean J and duration of theta on targets, on the arm params (one batched rollout)."""
    res = rollout(params, policy.with_samples(np.asarray(theta, dtype=float)[None, :],
                                              np.zeros(len(targets), dtype=np.int64)), targets)
    return {"success": float(res.reached.mean()), "J_mean": float(res.J.mean()),
            "J_std": float(res.J.std()), "duration_mean": float(res.duration.mean()),
            "J": res.J.tolist(), "reached": res.reached.tolist()}


# ---------------------------------------------------------------------------------------------------
# One change, everything `adaptive-reach adapt` reports
# ---------------------------------------------------------------------------------------------------
def result_dict(r: AdaptationResult) -> dict:
    """An AdaptationResult as JSON data (without theta)."""
    return {"accepted": r.accepted, "real_episodes": r.real_episodes,
            "virtual_episodes": r.virtual_episodes, "wall_s": r.wall_s, "reason": r.reason,
            "confirmations": r.confirmations, "phi": np.asarray(r.phi).tolist(),
            "identification": r.identification.to_dict() if r.identification is not None else None,
            "search": [{"iteration": s.iteration, "best_cost": s.best_cost, "mean_cost": s.mean_cost,
                        "episodes": s.episodes, "elapsed": s.elapsed} for s in r.search]}


def _fmt(d: dict) -> str:
    return f"{100 * d['success']:.0f} % reached, J {d['J_mean']:+.5f}"


def adapt_to_change(policy, change: PlantChange, seed: int = 0, iterations: int = 15,
                    model_free_iterations: int = 15, identify_episodes: int = 10, budget: int = 50,
                    samples: int = ADAPT_CEM.n_samples, search_targets: int = 0, nops: bool = True,
                    nops_jobs: int = 1, log: Optional[Callable[[str], None]] = print,
                    show_iterations: bool = True) -> tuple[dict, AdaptationResult]:
    """The policy adapted to change, model-based against model-free, on L: (the figures of
    `adaptive-reach adapt --json`, the model-based result).

    L's success and J before the change, after it, after model-based adaptation and after the
    model-free baseline (the same search on real episodes, stopping once it matches the
    model-based search cost; skipped when model_free_iterations is 0); NOPS on the changed arm,
    planned with its true parameters (nops).  search_targets: the search's targets, spread over L
    (0: all of L).  log: where progress goes (None: nowhere)."""
    import dataclasses
    from arm_sim import make_target_sets
    say = log or (lambda text: None)
    cem = dataclasses.replace(ADAPT_CEM, n_samples=int(samples))
    base = policy.params
    true = change.apply(base)
    L = make_target_sets(base)["L"]
    search_set = spread_targets(L, int(search_targets))
    theta0 = policy.get_param_vector().copy()
    t_start = time.perf_counter()
    out = {"change": change.to_dict(), "change_text": change.describe(), "targets": "L",
           "seed": seed, "search_targets": len(search_set)}
    out["before"] = evaluate_theta_on(policy, base, theta0, L)
    out["after_change"] = evaluate_theta_on(policy, true, theta0, L)
    say(f"{change.describe()}: L before {_fmt(out['before'])}; after the change "
        f"{_fmt(out['after_change'])}")

    def show(tag):
        if not show_iterations or log is None:
            return None
        return lambda r: say(f"  {tag} iteration {r.iteration + 1}: best {r.best_cost:+.5f}, mean "
                             f"{r.mean_cost:+.5f}, {r.episodes} episodes, {r.elapsed:.0f} s")

    mb = adapt_model_based(policy, RealArm(policy, true), L, np.random.default_rng(seed),
                           iterations=iterations, identify_episodes=identify_episodes,
                           budget=budget, progress=show("model-based (virtual)"), cem=cem,
                           search_targets=search_set)
    out["model_based"] = result_dict(mb)
    out["after_adaptation"] = evaluate_theta_on(policy, true, mb.theta, L)
    ident = mb.identification
    if ident is not None:
        say(f"identified: {ident.change.describe()} (true: {change.describe()}); "
            f"max error {np.abs(ident.theta - change.vector()).max():.2e}")
    say(f"model-based: {'accepted' if mb.accepted else 'nothing accepted: ' + mb.reason}; "
        f"{mb.real_episodes} real, {mb.virtual_episodes} virtual episodes, {mb.wall_s:.0f} s; "
        f"L {_fmt(out['after_adaptation'])}")
    if model_free_iterations:
        best_mb = min([r.mean_cost for r in mb.search] + [r.best_cost for r in mb.search] or [np.inf])
        target = min(best_mb, min((c["model_cost"] for c in mb.confirmations), default=np.inf))
        mf = adapt_model_free(policy, RealArm(policy, true), search_set, np.random.default_rng(seed),
                              iterations=model_free_iterations, stop_cost=target,
                              progress=show("model-free (real)"), cem=cem)
        out["model_free"] = result_dict(mf)
        out["model_free"]["stop_cost"] = float(target)
        out["model_free"]["matched_model_based"] = not mf.reason
        out["after_model_free"] = evaluate_theta_on(policy, true, mf.theta, L)
        say(f"model-free: {mf.real_episodes} real episodes, {mf.wall_s:.0f} s "
            f"({'matched the model-based cost' if not mf.reason else mf.reason}); "
            f"L {_fmt(out['after_model_free'])}")
    if nops:
        from reach_cli.evaluation import evaluate_nops
        ref = evaluate_nops(true, L, jobs=nops_jobs, show=False)
        out["nops_changed"] = {k: ref[k] for k in ("success", "J_mean", "J_std", "duration_mean")}
        out["nops_changed"]["J"] = [e["J"] for e in ref["episodes"]]
        ratio = out["after_adaptation"]["J_mean"] / out["nops_changed"]["J_mean"]
        out["adapted_over_nops"] = ratio
        say(f"NOPS on the changed arm: {_fmt(out['nops_changed'])}; adapted policy's J = "
            f"{ratio:.3f} of NOPS's")
    out["wall_s"] = time.perf_counter() - t_start
    return out, mb


# ---------------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------------
def plot_adaptation(rows: list, path) -> None:
    """Per perturbation (a dict of `adaptive-reach adapt --json`): L's mean J before the change, after
    it, after model-based adaptation, after the model-free baseline and NOPS on the changed arm; and the
    search cost against real episodes, model-based (its real episodes) and model-free."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    keys = [("before", "before the change"), ("after_change", "after the change"),
            ("after_adaptation", "adapted, model-based"), ("after_model_free", "adapted, model-free"),
            ("nops_changed", "NOPS on the changed arm")]
    width = 0.8 / len(keys)
    for j, (key, label) in enumerate(keys):
        vals = [r.get(key, {}).get("J_mean", np.nan) for r in rows]
        axes[0].bar(np.arange(len(rows)) + j * width, vals, width, label=label)
    axes[0].set_xticks(np.arange(len(rows)) + 0.4 - width / 2)
    axes[0].set_xticklabels([r["change_text"] for r in rows], rotation=15, fontsize=8)
    axes[0].set_ylabel("mean J over L (lower is better)")
    axes[0].legend(fontsize=7)
    axes[0].set_title("L before and after")
    for r in rows:
        mb, mf = r.get("model_based", {}), r.get("model_free", {})
        if mf.get("search"):
            axes[1].plot([s["episodes"] for s in mf["search"]], [s["mean_cost"] for s in mf["search"]],
                         "-o", ms=3, label=f"model-free: {r['change_text']}")
        for c in mb.get("confirmations", []):
            axes[1].plot([c["real_episodes"]], [c["real_J"]], "*", ms=12,
                         label=f"model-based, accepted: {r['change_text']}" if c.get("accepted") else None)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("real episodes")
    axes[1].set_ylabel("search cost / real J over the check targets")
    axes[1].legend(fontsize=7)
    axes[1].set_title("real episodes used")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_section(rows: list) -> str:
    """A report section (markdown) from `adaptive-reach adapt --json` results, one row per perturbation:
    L's success and J before the change, after it and after adaptation, NOPS on the changed arm, and
    the real episodes and wall time of the model-based adaptation and of the model-free baseline."""
    def cell(d):
        return f"{100 * d['success']:.0f} %, {d['J_mean']:+.5f}" if d else "-"

    lines = ["## Adaptation to a changed arm", "",
             "The arm changes (a payload, a weakened muscle, more damping); the policy is adapted by "
             "identifying the arm from real episodes and searching on the identified model, each version "
             "accepted only after real episodes confirm it (docs/adaptation.md).", "",
             "| change | L before | after the change | adapted (model-based) | NOPS on the changed arm | "
             "J / NOPS's | real episodes, model-based | model-free: real episodes, L | wall s (MB / MF) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mb, mf = r.get("model_based", {}), r.get("model_free", {})
        ratio = r.get("adapted_over_nops")
        mf_text = "-"
        if mf:
            mf_text = (f"{mf['real_episodes']:,} ({'matched' if mf.get('matched_model_based') else 'not matched'}), "
                       f"{cell(r.get('after_model_free'))}")
        lines.append(f"| {r['change_text']} | {cell(r.get('before'))} | {cell(r.get('after_change'))} | "
                     f"{cell(r.get('after_adaptation'))} | {cell(r.get('nops_changed'))} | "
                     f"{'-' if ratio is None else f'{ratio:.3f}'} | {mb.get('real_episodes', '-')} | {mf_text} | "
                     f"{mb.get('wall_s', float('nan')):.0f} / {mf.get('wall_s', float('nan')):.0f} |")
    return "\n".join(lines) + "\n"
