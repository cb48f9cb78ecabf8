"""Known-answer and property tests of the CEPS core: CEM update, blend, ask/tell, GCEPS, LCEPS."""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from ceps_tuner import (CEM, GCEPS, LCEPS, ActiveTargetSelector, CEMSettings, Distribution,
                        IterationRecord, SearchResult, SearchSettings, blend, cem_update,
                        expected_improvement, n_elites, sample, weighted_update)

BLOCK = 6
TARGETS3 = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])


def block_problem(optima):
    """LCEPS toy: target m (x = m) uses only block m of theta; J_m = |theta_block_m - optimum_m|^2.

    Returns (evaluate, matched, D) following the search's callable contract.
    """
    optima = np.asarray(optima, dtype=float)
    m_blocks = optima.shape[0]
    dim = m_blocks * BLOCK

    def block(target):
        return slice(int(target[0]) * BLOCK, (int(target[0]) + 1) * BLOCK)

    def evaluate(thetas, targets):
        out = np.empty((thetas.shape[0], targets.shape[0]))
        for j, t in enumerate(targets):
            out[:, j] = ((thetas[:, block(t)] - optima[int(t[0])]) ** 2).sum(axis=1)
        return out

    def matched(theta_mean, target):
        w = np.zeros(dim)
        w[block(target)] = 1.0
        return w

    return evaluate, matched, dim


def linear_policy_problem(rng, n_targets=4):
    """GCEPS toy: theta = A (2 x 3); action A (1, x, y); J_m(A) = |(A - B) (1, x_m, y_m)|^2."""
    b = rng.uniform(-1.0, 1.0, size=(2, 3))
    targets = rng.uniform(-1.0, 1.0, size=(n_targets, 2))

    def evaluate(thetas, tg):
        phi = np.column_stack([np.ones(tg.shape[0]), tg])  # (M, 3)
        err = np.einsum("sij,mj->smi", thetas.reshape(-1, 2, 3) - b, phi)
        return (err ** 2).sum(axis=2)

    return evaluate, targets, b


# ------------------------------------------------------------------------------------- settings
def test_cem_settings_defaults_validation_and_round_trip():
    s = CEMSettings()
    assert (s.n_samples, s.elite_fraction, s.sigma2_init, s.sigma2_noise) == (100, 0.8, 0.1, 1e-4)
    assert CEMSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    other = CEMSettings(n_samples=20, elite_fraction=0.5, sigma2_init=0.3, sigma2_noise=0.0)
    assert CEMSettings.from_dict(json.loads(json.dumps(other.to_dict()))) == other
    assert {d["name"] for d in CEMSettings.describe()} == set(s.to_dict()) - {"class", "version"}
    assert all(d["description"] for d in CEMSettings.describe())
    with pytest.raises(ValueError, match="unknown"):
        CEMSettings.from_dict({**s.to_dict(), "seed": 1})
    with pytest.raises(ValueError, match="not CEMSettings"):
        CEMSettings.from_dict({**s.to_dict(), "class": "SearchSettings"})
    for bad in ({"elite_fraction": 0.0}, {"elite_fraction": 1.5}, {"n_samples": 1},
                {"n_samples": 2.5}, {"sigma2_init": 0.0}, {"sigma2_noise": -1e-6},
                {"sigma2_noise": math.nan}, {"n_samples": True}):
        with pytest.raises(ValueError):
            CEMSettings(**bad)


def test_search_settings_validation_and_round_trip():
    s = SearchSettings(max_iterations=0, time_limit=2.5, target_selection="active")
    assert SearchSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    with pytest.raises(ValueError, match="max_iterations > 0 or time_limit > 0"):
        SearchSettings(max_iterations=0, time_limit=0.0)
    with pytest.raises(ValueError, match="evaluate_mean"):
        SearchSettings(target_selection="active", evaluate_mean=False)
    with pytest.raises(ValueError, match="one of"):
        SearchSettings(target_selection="random")
    with pytest.raises(ValueError, match="unknown"):
        SearchSettings.from_dict({"iterations": 3})


# ---------------------------------------------------------------------------------- cem_update
def test_n_elites():
    assert n_elites(100, 0.8) == 80
    assert n_elites(100, 0.29) == 29
    assert n_elites(3, 0.1) == 1
    assert n_elites(7, 1.0) == 7


def test_elite_selection_known_answer_with_ties_by_index():
    samples = np.array([[1.0, 2.0], [3.0, 4.0], [100.0, 100.0], [-7.0, 9.0], [50.0, -50.0]])
    costs = np.array([0.0, 1.0, 1.0, 1.0, 5.0])  # n_e = 2: rows 0 and 1 (1 beats 2, 3 by index)
    dist = Distribution(np.zeros(2), np.ones(2))
    new = cem_update(dist, samples, costs, rho=0.4, sigma2_noise=0.5)
    np.testing.assert_array_equal(new.mean, [2.0, 3.0])
    np.testing.assert_array_equal(new.var, [1.5, 1.5])  # (1 + 1) / 2 + 0.5
    # Elites {3, 1, 0}: means (-1, 5), variances ((36 + 16 + 4) / 3, (16 + 1 + 9) / 3).
    new = cem_update(dist, samples, np.array([2.0, 1.0, 9.0, 0.0, 3.0]), rho=0.6, sigma2_noise=0.0)
    np.testing.assert_allclose(new.mean, [-1.0, 5.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.var, [56.0 / 3.0, 26.0 / 3.0], rtol=0, atol=1e-12)


def test_non_finite_costs_rank_last_and_all_non_finite_raises():
    samples = np.array([[10.0], [20.0], [1.0], [3.0], [30.0]])
    dist = Distribution(np.zeros(1), np.ones(1))
    costs = np.array([math.nan, -math.inf, 2.0, 1.0, math.inf])
    new = cem_update(dist, samples, costs, rho=1.0, sigma2_noise=0.0)  # only rows 2 and 3
    np.testing.assert_array_equal(new.mean, [2.0])
    np.testing.assert_array_equal(new.var, [1.0])
    with pytest.raises(ValueError, match="non-finite"):
        cem_update(dist, samples, np.full(5, math.nan), rho=0.8, sigma2_noise=0.0)


def test_cem_update_is_pure():
    rng = np.random.default_rng(3)
    dist = Distribution(rng.normal(size=50), rng.uniform(0.1, 1.0, size=50))
    samples, costs = rng.normal(size=(20, 50)), rng.normal(size=20)
    mask = rng.uniform(size=50) > 0.5
    copies = [dist.mean.copy(), dist.var.copy(), samples.copy(), costs.copy(), mask.copy()]
    new = cem_update(dist, samples, costs, 0.5, 1e-3, mask=mask)
    for before, after in zip(copies, [dist.mean, dist.var, samples, costs, mask]):
        np.testing.assert_array_equal(before, after)
    assert new is not dist and not np.shares_memory(new.mean, dist.mean)
    assert not dist.mean.flags.writeable and not new.var.flags.writeable
    again = cem_update(dist, samples, costs, 0.5, 1e-3, mask=mask)
    np.testing.assert_array_equal(again.mean, new.mean)
    np.testing.assert_array_equal(again.var, new.var)


def test_mask_restricts_the_update_bit_for_bit():
    rng = np.random.default_rng(4)
    dist = Distribution(rng.normal(size=30), rng.uniform(0.1, 1.0, size=30))
    samples, costs = rng.normal(size=(10, 30)), rng.normal(size=10)
    mask = np.arange(30) % 3 == 0
    masked = cem_update(dist, samples, costs, 0.5, 1e-3, mask=mask)
    full = cem_update(dist, samples, costs, 0.5, 1e-3)
    np.testing.assert_array_equal(masked.mean[~mask], dist.mean[~mask])
    np.testing.assert_array_equal(masked.var[~mask], dist.var[~mask])
    np.testing.assert_allclose(masked.mean[mask], full.mean[mask], rtol=0, atol=1e-15)
    np.testing.assert_allclose(masked.var[mask], full.var[mask], rtol=0, atol=1e-15)


def test_blend_known_answer_and_exact_ends():
    old = Distribution(np.array([-0.0, 4.0, 8.0, 1.0]), np.array([1.0, 1.0, 1.0, 7.0]))
    new = Distribution(np.array([4.0, 0.0, 3.0, 0.5]), np.array([3.0, 5.0, 2.0, 0.1]))
    out = blend(old, new, np.array([0.0, 0.25, 1.0, 0.0]))
    np.testing.assert_array_equal(out.mean, [0.0, 3.0, 3.0, 1.0])  # 0.25 * 0 + 0.75 * 4 = 3
    np.testing.assert_array_equal(out.var, [1.0, 2.0, 2.0, 7.0])   # 0.25 * 5 + 0.75 * 1 = 2
    assert np.signbit(out.mean[0])  # w = 0 returns the old -0.0 itself
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        blend(old, new, np.array([0.0, 1.5, 0.0, 0.0]))


def test_weighted_update_with_unit_weights_is_cem_update():
    rng = np.random.default_rng(5)
    dist = Distribution(rng.normal(size=12), np.full(12, 0.2))
    samples, costs = rng.normal(size=(8, 12)), rng.normal(size=8)
    a = weighted_update(dist, samples, costs, 0.5, 1e-4, w=np.ones(12))
    b = weighted_update(dist, samples, costs, 0.5, 1e-4)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.var, b.var)


# -------------------------------------------------------------------------------------- sampling
def test_sample_is_the_mean_where_sigma_is_zero_and_has_the_right_moments():
    mean = np.array([-0.0, 1.0, 2.0, 3.0])
    dist = Distribution(mean, np.array([0.0, 0.25, 4.0, 1.0]))
    x = sample(dist, 200_000, np.random.default_rng(6), mask=np.array([True, True, True, False]))
    assert x.shape == (200_000, 4)
    assert (x[:, 0] == 0.0).all() and np.signbit(x[:, 0]).all()
    assert (x[:, 3] == 3.0).all()
    np.testing.assert_allclose(x[:, 1:3].mean(axis=0), [1.0, 2.0], rtol=0, atol=2e-2)
    np.testing.assert_allclose(x[:, 1:3].var(axis=0), [0.25, 4.0], rtol=2e-2, atol=0)


# -------------------------------------------------------------------------------------- CEM class
def test_cem_converges_to_the_optimum_of_a_quadratic():
    rng = np.random.default_rng(7)
    optimum = rng.uniform(-1.0, 1.0, size=10)
    cem = CEM(np.zeros(10), CEMSettings(sigma2_noise=1e-5), max_iterations=400)
    while not cem.stop():
        x = cem.ask(rng)
        cem.tell(x, ((x - optimum) ** 2).sum(axis=1))
    res = cem.result
    assert res.iterations == 400 and len(res.history) == 400
    assert np.abs(res.mean - optimum).max() < 1e-2
    assert res.best_cost == min(r.best_cost for r in res.history)
    assert res.best_cost == pytest.approx(((res.best_theta - optimum) ** 2).sum(), abs=1e-12)


def test_cem_paper_settings_make_progress_on_a_quadratic():
    rng = np.random.default_rng(8)
    optimum = rng.uniform(-1.0, 1.0, size=10)
    cem = CEM(np.zeros(10), CEMSettings(), max_iterations=200)
    while not cem.stop():
        x = cem.ask(rng)
        cem.tell(x, ((x - optimum) ** 2).sum(axis=1))
    assert np.abs(cem.result.mean - optimum).max() < 3e-2


def test_cem_tell_with_weights_blends_known_answer():
    cem = CEM(np.array([0.0, 0.0, 10.0]), CEMSettings(n_samples=2, elite_fraction=0.5,
                                                       sigma2_noise=0.0),
              var=np.array([1.0, 1.0, 1.0]))
    samples = np.array([[4.0, 8.0, 10.0], [100.0, 100.0, 10.0]])
    rec = cem.tell(samples, np.array([1.0, 2.0]), weights=np.array([0.5, 1.0, 0.0]))
    np.testing.assert_array_equal(cem.distribution.mean, [2.0, 8.0, 10.0])
    np.testing.assert_array_equal(cem.distribution.var, [0.5, 0.0, 1.0])  # one elite: variance 0
    assert (rec.iteration, rec.n_elites, rec.n_active, rec.best_cost, rec.mean_cost) == (0, 1, 2, 1.0,
                                                                                        1.5)


# ------------------------------------------------------------------------------------------ GCEPS
def test_gceps_improves_a_linear_toy_policy_and_calls_evaluate_once_per_iteration():
    rng = np.random.default_rng(9)
    evaluate, targets, b = linear_policy_problem(rng)
    calls = []

    def counted(thetas, tg):
        calls.append((thetas.shape, tg.shape))
        return evaluate(thetas, tg)

    search = GCEPS(np.zeros(6), targets, CEMSettings(), SearchSettings(max_iterations=150))
    res = search.run(counted, np.random.default_rng(10))
    assert res.iterations == 150 and res.stopped_by == "iterations"
    assert calls == [((101, 6), (4, 2))] * 150
    assert res.total_episodes == 150 * 101 * 4 == res.history[-1].total_episodes
    j0 = evaluate(np.zeros((1, 6)), targets).mean()
    assert res.history[0].mean_policy_cost == pytest.approx(j0, abs=1e-12)
    j_final = evaluate(res.theta[None], targets).mean()
    assert j_final < 1e-3 * j0
    np.testing.assert_allclose(res.theta, b.ravel(), rtol=0, atol=2e-2)
    costs = [r.mean_policy_cost for r in res.history]
    assert res.best_mean_cost == min(costs) and res.best_mean_iteration == int(np.argmin(costs))
    assert res.target_costs.mean() == pytest.approx(res.history[-1].mean_policy_cost, abs=1e-12)
    np.testing.assert_allclose(evaluate(res.best_mean_theta[None], targets).mean(),
                               res.best_mean_cost, rtol=1e-12, atol=0)
    assert all(r.target == -1 and r.n_active == 6 for r in res.history)


def test_gceps_is_cem_on_the_mean_cost_over_targets():
    rng = np.random.default_rng(11)
    evaluate, targets, _ = linear_policy_problem(rng, n_targets=3)
    cem_s = CEMSettings(n_samples=10)
    res = GCEPS(np.zeros(6), targets, cem_s,
                SearchSettings(max_iterations=15, evaluate_mean=False)).run(
        evaluate, np.random.default_rng(12))
    cem, r = CEM(np.zeros(6), cem_s), np.random.default_rng(12)
    for _ in range(15):
        x = cem.ask(r)
        cem.tell(x, evaluate(x, targets).mean(axis=1))
    np.testing.assert_array_equal(res.theta, cem.distribution.mean)
    np.testing.assert_array_equal(res.var, cem.distribution.var)
    assert all(math.isnan(h.mean_policy_cost) for h in res.history)
    assert res.best_mean_theta is None and res.total_episodes == 15 * 10 * 3


# ------------------------------------------------------------------------------------------ LCEPS
def test_lceps_leaves_unmatched_parameters_bit_identical():
    evaluate, matched, dim = block_problem(np.array([[1.0] * BLOCK, [-1.0] * BLOCK, [0.5] * BLOCK]))
    rng = np.random.default_rng(13)
    theta0 = rng.normal(size=dim)
    theta0[BLOCK * 2] = -0.0
    var0 = rng.uniform(0.05, 0.2, size=dim)
    seen = []

    def only_targets_0_and_1(theta_mean, target):
        w = matched(theta_mean, target)
        return w if target[0] < 2 else np.zeros(dim)

    def recording(thetas, targets):
        seen.append(np.array(thetas))
        return evaluate(thetas, targets)

    res = LCEPS(theta0, TARGETS3, CEMSettings(n_samples=20), SearchSettings(max_iterations=60),
                var0=var0).run(recording, only_targets_0_and_1, rng)
    frozen = slice(2 * BLOCK, 3 * BLOCK)
    assert len(seen) == 40  # iterations on target 2 matched nothing and ran no batch
    for thetas in seen:
        assert (thetas[:, frozen].view(np.int64) == theta0[frozen].view(np.int64)).all()
    assert (res.theta[frozen].view(np.int64) == theta0[frozen].view(np.int64)).all()
    assert (res.var[frozen].view(np.int64) == var0[frozen].view(np.int64)).all()
    assert [r.target for r in res.history[:6]] == [0, 1, 2, 0, 1, 2]
    assert [r.n_active for r in res.history[:3]] == [BLOCK, BLOCK, 0]
    assert res.total_episodes == 40 * 22 + 20 * 1
    # Each region keeps its own exploration state: blocks 0 and 1 were tuned, not to the same var.
    assert not np.array_equal(res.var[:BLOCK], var0[:BLOCK])
    assert not np.array_equal(res.var[:BLOCK], res.var[BLOCK:2 * BLOCK])


def test_lceps_with_full_weights_on_one_target_is_cem_on_that_target():
    evaluate, _, dim = block_problem(np.array([[0.7] * BLOCK]))
    targets = TARGETS3[:1]
    cem_s = CEMSettings(n_samples=12)
    res = LCEPS(np.zeros(dim), targets, cem_s,
                SearchSettings(max_iterations=10, evaluate_mean=False)).run(
        evaluate, lambda th, t: np.ones(dim), np.random.default_rng(14))
    cem, r = CEM(np.zeros(dim), cem_s), np.random.default_rng(14)
    for _ in range(10):
        x = cem.ask(r)
        cem.tell(x, evaluate(x, targets)[:, 0])
    np.testing.assert_array_equal(res.theta, cem.distribution.mean)
    np.testing.assert_array_equal(res.var, cem.distribution.var)


def test_lceps_blends_with_fractional_weights_known_answer():
    # N = 2, rho = 0.5: the single elite is the better sample; its variance is 0 (+ noise 0).
    def matched(theta_mean, target):
        return np.array([0.5, 1.0, 0.0])

    seen = []

    def evaluate(thetas, targets):
        seen.append(np.array(thetas))
        return thetas[:, :1] ** 2  # the sample nearer 0 in parameter 0 wins

    theta0, var0 = np.array([2.0, -1.0, 5.0]), np.array([0.4, 0.4, 0.4])
    res = LCEPS(theta0, TARGETS3[:1], CEMSettings(n_samples=2, elite_fraction=0.5,
                                                   sigma2_noise=0.0),
                SearchSettings(max_iterations=1, evaluate_mean=False), var0=var0).run(
        evaluate, matched, np.random.default_rng(15))
    x = seen[0]
    elite = x[int(np.argmin(x[:, 0] ** 2))]
    np.testing.assert_allclose(res.theta, [0.5 * elite[0] + 0.5 * 2.0, elite[1], 5.0], rtol=0,
                               atol=1e-15)
    np.testing.assert_allclose(res.var, [0.5 * 0.0 + 0.5 * 0.4, 0.0, 0.4], rtol=0, atol=1e-15)


def test_expected_improvement_and_selector_index_known_answers():
    assert expected_improvement(2.0, [1.0, 3.0, 0.0, math.nan]) == pytest.approx(0.75, abs=1e-15)
    assert expected_improvement(math.inf, [1.0, 3.0]) == pytest.approx(1.0, abs=1e-15)
    assert expected_improvement(0.0, [math.nan]) == 0.0
    sel = ActiveTargetSelector(3, exploration=1.0, rate=0.5, prior=[0.0, 4.0, -1.0])
    assert [sel.select() for _ in range(1)] == [1]  # the largest gap first
    for m, ei in ((1, 2.0), (0, 0.0), (2, 0.0)):
        assert sel.select() == m
        sel.update(m, 10.0, [10.0 - ei] * 4)
    np.testing.assert_array_equal(sel.gain, [0.0, 3.0, 0.0])
    bonus = 3.0 * math.sqrt(math.log(3.0))
    np.testing.assert_allclose(sel.index(), [bonus, 3.0 + bonus, bonus], rtol=0, atol=1e-12)
    assert sel.select() == 1
    sel.update(1, 0.0, [1.0])
    sel.update(1, 0.0, [1.0])  # gain of 1 falls to 0.75; pulls (1, 3, 1)
    bonus = lambda n: 0.75 * math.sqrt(math.log(5.0) / n)  # noqa: E731
    np.testing.assert_allclose(sel.index(), [bonus(1), 0.75 + bonus(3), bonus(1)], rtol=0,
                               atol=1e-12)
    assert sel.select() == 1  # 0.75 + 0.549 beats 0.951
    failed = ActiveTargetSelector(3, prior=[2.0, math.nan, 1.0])  # a failed mu_0 episode
    np.testing.assert_array_equal(failed.gain, [2.0, 2.0, 1.0])
    flat = ActiveTargetSelector(3)  # no prior, no improvement anywhere: the sweep's order
    order = []
    for _ in range(7):
        order.append(flat.select())
        flat.update(order[-1], 1.0, [2.0, 3.0])
    assert order == [0, 1, 2, 0, 1, 2, 0]


def test_active_selection_spends_iterations_on_the_largest_gap():
    optima = np.zeros((3, BLOCK))
    optima[1] = 1.0  # target 1 starts far from its optimum; 0 and 2 start at theirs
    evaluate, matched, dim = block_problem(optima)
    cem_s, budget = CEMSettings(n_samples=20), 30
    active = LCEPS(np.zeros(dim), TARGETS3, cem_s,
                   SearchSettings(max_iterations=budget, target_selection="active"),
                   reference_costs=np.zeros(3)).run(evaluate, matched, np.random.default_rng(16))
    sweep = LCEPS(np.zeros(dim), TARGETS3, cem_s, SearchSettings(max_iterations=budget)).run(
        evaluate, matched, np.random.default_rng(16))
    pulls = np.bincount([r.target for r in active.history], minlength=3)
    assert (pulls >= 1).all()
    assert pulls[1] >= 2 * max(pulls[0], pulls[2]) and pulls[1] > budget // 3
    assert active.history[0].target == 1
    assert active.total_episodes == 3 + budget * (20 + 2)  # initial evaluation of mu_0
    assert np.isfinite(active.target_costs).all() and active.target_costs[1] < 6.0
    j1 = lambda res: evaluate(res.theta[None], TARGETS3[1:2])[0, 0]  # noqa: E731
    assert j1(active) < 0.8 * j1(sweep)


# ------------------------------------------------------------------- budget, cancel, determinism
def test_time_budget_stops_the_run():
    evaluate, targets, _ = linear_policy_problem(np.random.default_rng(17))

    def slow(thetas, tg):
        time.sleep(0.02)
        return evaluate(thetas, tg)

    res = GCEPS(np.zeros(6), targets, CEMSettings(n_samples=10),
                SearchSettings(max_iterations=0, time_limit=0.2)).run(
        slow, np.random.default_rng(18))
    assert res.stopped_by == "time"
    assert 1 <= res.iterations < 10  # each iteration sleeps 20 ms
    ends = np.array([r.elapsed for r in res.history])
    longest = np.diff(ends, prepend=0.0).max()
    assert ends[-1] <= 0.2 + longest  # the last one started when it still fitted
    assert ends[-1] + longest > 0.2 - 1e-2  # and no further one would have (check ~us later)


def test_cancel_stops_between_iterations_and_progress_reports_each():
    evaluate, matched, dim = block_problem(np.ones((3, BLOCK)))
    polls, reports = [], []

    def cancel():
        polls.append(1)
        return len(polls) > 3

    res = LCEPS(np.zeros(dim), TARGETS3, CEMSettings(n_samples=10),
                SearchSettings(max_iterations=50)).run(
        evaluate, matched, np.random.default_rng(19), progress=lambda *a: reports.append(a),
        cancel=cancel)
    assert res.stopped_by == "cancelled" and res.iterations == 3 and len(polls) == 4
    assert [a[0] for a in reports] == [0, 1, 2]
    for a, r in zip(reports, res.history):
        assert a == (r.iteration, r.best_cost, r.mean_cost, r.elapsed)


def _strip_time(history):
    return [{k: v for k, v in vars(r).items() if k != "elapsed"} for r in history]


def test_same_seed_gives_identical_results():
    evaluate, targets, _ = linear_policy_problem(np.random.default_rng(20))
    search = GCEPS(np.zeros(6), targets, CEMSettings(n_samples=16),
                   SearchSettings(max_iterations=12))
    a, b = (search.run(evaluate, np.random.default_rng(21)) for _ in range(2))
    c = search.run(evaluate, np.random.default_rng(22))
    np.testing.assert_array_equal(a.theta, b.theta)
    np.testing.assert_array_equal(a.var, b.var)
    assert _strip_time(a.history) == _strip_time(b.history)
    assert not np.array_equal(a.theta, c.theta)
    ev, matched, dim = block_problem(np.ones((3, BLOCK)))
    lc = LCEPS(np.zeros(dim), TARGETS3, CEMSettings(n_samples=16),
               SearchSettings(max_iterations=12, target_selection="active"),
               reference_costs=np.zeros(3))
    a, b = (lc.run(ev, matched, np.random.default_rng(23)) for _ in range(2))
    np.testing.assert_array_equal(a.theta, b.theta)
    assert _strip_time(a.history) == _strip_time(b.history)


# --------------------------------------------------------------------------- contract and results
def test_callable_contract_violations_raise_clear_errors():
    evaluate, matched, dim = block_problem(np.ones((3, BLOCK)))
    lc = LCEPS(np.zeros(dim), TARGETS3, CEMSettings(n_samples=4), SearchSettings(max_iterations=2))
    with pytest.raises(ValueError, match=r"shape \(S, M\) = \(5, 1\)"):
        lc.run(lambda th, tg: np.zeros(th.shape[0]), matched, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        lc.run(evaluate, lambda th, t: np.full(dim, 2.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="weights of shape"):
        lc.run(evaluate, lambda th, t: np.ones(3), np.random.default_rng(0))
    with pytest.raises(ValueError, match="targets must have shape"):
        GCEPS(np.zeros(dim), np.zeros(2))
    with pytest.raises(ValueError, match="non-finite"):
        lc.run(lambda th, tg: np.full((th.shape[0], 1), math.nan), matched,
               np.random.default_rng(0))

    def writes(thetas, targets):
        thetas[0, 0] = 1.0
        return np.zeros((thetas.shape[0], targets.shape[0]))

    with pytest.raises(ValueError, match="read-only"):
        lc.run(writes, matched, np.random.default_rng(0))


def test_search_result_json_round_trip_keeps_every_field():
    evaluate, targets, _ = linear_policy_problem(np.random.default_rng(24))
    res = GCEPS(np.zeros(6), targets, CEMSettings(n_samples=8),
                SearchSettings(max_iterations=3)).run(evaluate, np.random.default_rng(25))
    back = SearchResult.from_dict(json.loads(json.dumps(res.to_dict())))
    for name in vars(res):
        value, other = getattr(res, name), getattr(back, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, other)
        elif isinstance(value, float) and math.isnan(value):   # e.g. best_cost: LCEPS's only
            assert math.isnan(other), name
        else:
            assert value == other, name
    assert isinstance(back.history[0], IterationRecord)
    with pytest.raises(ValueError, match="unknown"):
        SearchResult.from_dict({**res.to_dict(), "best": 1})


def test_the_core_imports_without_ros():
    code = "import sys, ceps_tuner; sys.exit('rclpy' in sys.modules)"
    root = str(__import__("pathlib").Path(__file__).resolve().parent.parent)
    assert subprocess.run([sys.executable, "-c", code], cwd=root).returncode == 0


def test_on_iteration_sees_each_record_and_the_updated_mean():
    evaluate, targets, _ = linear_policy_problem(np.random.default_rng(31))
    seen = []
    res = GCEPS(np.zeros(6), targets, CEMSettings(), SearchSettings(max_iterations=5)).run(
        evaluate, np.random.default_rng(32), on_iteration=lambda r, mean: seen.append((r, mean.copy())))
    assert [r for r, _ in seen] == res.history
    np.testing.assert_array_equal(seen[-1][1], res.theta)
    # the mean handed over after iteration k is the one iteration k + 1 evaluated
    for (_, mean), nxt in zip(seen[:-1], res.history[1:]):
        assert evaluate(mean[None], targets).mean() == pytest.approx(nxt.mean_policy_cost, abs=1e-12)


def test_exclusive_lceps_leaves_every_reference_episode_exactly_as_it_was():
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets, rollout
    from ceps_tuner.tuning import evaluate_thetas, tune
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    L, B = sets["L"][::5], sets["B"][None]
    theta0 = pol.get_param_vector().copy()
    theta, res = tune(pol, "lceps", B, np.random.default_rng(3), iterations=3,
                      cem=CEMSettings(n_samples=10, sigma2_init=0.01), weighting="exclusive",
                      reference_targets=L, goal_weight=0.2)
    assert res.iterations == 3 and all(r.n_active > 0 for r in res.history)
    assert not np.array_equal(theta, theta0)              # B's own classifiers moved
    before, after = evaluate_thetas(pol, theta0, L), evaluate_thetas(pol, theta, L)
    np.testing.assert_array_equal(after["J"], before["J"])  # and no L episode changed at all
    tuned = pol.copy()
    tuned.set_param_vector(theta)
    assert rollout(pol.params, tuned, B).J[0] != rollout(pol.params, pol, B).J[0]


def test_guard_adds_the_mean_rise_of_J_on_the_guard_targets_and_nothing_for_the_start():
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets
    from ceps_tuner.tuning import PolicyEvaluator, evaluate_thetas
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    guard, B = sets["L"][::10], sets["B"][None]
    theta0 = pol.get_param_vector()
    thetas = np.stack([theta0, theta0 + np.random.default_rng(4).normal(0, 0.3, theta0.size)])
    plain = PolicyEvaluator(pol, goal_weight=0.2).evaluate(thetas, B)
    guarded = PolicyEvaluator(pol, goal_weight=0.2, guard_targets=guard, guard_weight=10.0).evaluate(thetas, B)
    J = evaluate_thetas(pol, thetas, guard)["J"]
    harm = np.maximum(J - J[0], 0.0).mean(axis=1)
    assert harm[0] == 0.0 and harm[1] > 0.0
    np.testing.assert_allclose(guarded, plain + 10.0 * harm[:, None], rtol=0, atol=1e-12)


def _command_change(pol, theta0, theta, targets):
    """Mean over episodes of the sum over states of |y_theta(x) - y_theta0(x)|^2 along theta0's episodes."""
    from arm_sim import rollout
    res = rollout(pol.params, pol, targets, record=True)
    tr = res.trajectories
    a, b = pol.copy(), pol.copy()
    a.set_param_vector(theta0)
    b.set_param_vector(theta)
    total = 0.0
    for e in range(len(targets)):
        k = int(res.steps[e])
        x = pol.features(tr.q[e, :k + 1], tr.qd[e, :k + 1], np.broadcast_to(targets[e], (k + 1, 2)))
        total += float(((b.model.predict(x) - a.model.predict(x)) ** 2).sum())
    return total / len(targets)


def test_protected_space_moves_the_target_and_hardly_the_reference_episodes():
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets
    from ceps_tuner.protected import protected_space
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    L, B = sets["L"], sets["B"][None]
    theta0 = pol.get_param_vector().copy()
    space = protected_space(pol, theta0, B[0], L, ratio=1000.0)
    n1 = pol.model.n_in + 1
    assert 0 < space.dimension < int((space.weights > 0).sum())       # some directions dropped, some kept
    assert space.episodes == 1 + len(L)
    for v in space.bases.values():                                     # orthonormal bases
        np.testing.assert_allclose(v.T @ v, np.eye(v.shape[1]), atol=1e-10)
    rng = np.random.default_rng(5)
    delta = rng.normal(0.0, 0.1, (3, theta0.size))
    projected = space.project(delta.copy())
    np.testing.assert_array_equal(projected[:, space.weights == 0], 0.0)   # unmatched classifiers stay
    np.testing.assert_allclose(space.project(projected.copy()), projected, atol=1e-12)   # a projection
    ratios = []
    for d in projected:
        on_b = _command_change(pol, theta0, theta0 + d, B)
        on_l = _command_change(pol, theta0, theta0 + d, L)
        assert on_b > 0 and on_l < on_b / 100.0, (on_b, on_l)
        ratios.append(on_l / on_b)
    # the paper's mask (every classifier B's episode matched, all directions) moves L far more
    from ceps_tuner.tuning import PolicyEvaluator
    blunt = delta[0] * PolicyEvaluator(pol).matched(theta0, B[0])
    blunt_ratio = _command_change(pol, theta0, theta0 + blunt, L) / _command_change(pol, theta0, theta0 + blunt, B)
    assert blunt_ratio > 10 * max(ratios), (blunt_ratio, ratios)
    assert n1 == space.block[1]


@pytest.mark.slow
def test_protected_lceps_improves_B_and_keeps_L():
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets
    from ceps_tuner.tuning import evaluate_thetas, tune
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    L, B = sets["L"], sets["B"][None]
    theta0 = pol.get_param_vector().copy()
    theta, res = tune(pol, "lceps", B, np.random.default_rng(0), iterations=8,
                      cem=CEMSettings(n_samples=30, sigma2_init=0.01, elite_fraction=0.2, sigma2_noise=1e-6),
                      weighting="protected", reference_targets=L, goal_weight=0.2)
    assert res.history[0].episodes == 31 + 1 + len(L)
    # the result is the final (admissible) mean or the best evaluated sample, whichever costs less
    assert res.best_theta is not None and res.best_cost <= min(r.best_cost for r in res.history)
    assert np.array_equal(theta, res.theta) or np.array_equal(theta, res.best_theta)
    before, after = evaluate_thetas(pol, np.stack([theta0, theta]), np.vstack([B, L]))["J"]
    assert after[0] < before[0]                                                  # B improved
    assert abs(after[1:].mean() - before[1:].mean()) <= 0.005 * abs(before[1:].mean())   # L kept (0.5 %)


# ------------------------------------------------------------------- protected LCEPS (issue 5)
def _local_space(admissible=None):
    """A LocalSpace of 3 classifiers, m = 2 rows of n1 = 4: classifier 0 keeps one direction,
    1 all four (identity), 2 none."""
    from ceps_tuner.protected import LocalSpace
    v = np.array([[1.0], [1.0], [0.0], [1.0]]) / math.sqrt(3.0)
    weights = np.repeat([1.0, 1.0, 0.0], 8)
    return LocalSpace(weights=weights, bases={0: v, 1: np.eye(4)}, block=(2, 4), admissible=admissible)


def test_pooled_variance_known_answer_and_only_for_proper_subspaces():
    space = _local_space()
    var = np.arange(1.0, 25.0) * 1e-3
    out = space.pool_variance(var.copy(), sigma2_noise=1e-4)
    # classifier 0, row r: (sum of its 4 variances - 4 noise) / 1 kept direction + noise
    for r in range(2):
        row = slice(4 * r, 4 * r + 4)
        np.testing.assert_allclose(out[row], var[row].sum() - 4e-4 + 1e-4, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(out[8:], var[8:])       # all directions kept / not in the space


def test_pooled_variance_keeps_the_sampling_variance_of_projected_samples():
    # Samples mu + P d, d ~ N(0, sigma2): CEM's per-coordinate fit gives sigma2 x leverage (here 1/3
    # and 0 on the kept direction's coordinates of classifier 0); pooled, it is sigma2 again.
    from ceps_tuner.cem import Distribution
    space, sigma2 = _local_space(), 0.04
    rng = np.random.default_rng(41)
    d = space.project(rng.normal(0.0, math.sqrt(sigma2), (20000, 24)))
    dist = Distribution(np.zeros(24), np.full(24, sigma2))
    costs = rng.permutation(20000).astype(float)        # no signal: the elites are a random half
    plain = weighted_update(dist, d, costs, 0.5, 0.0, w=space.weights)
    pooled = weighted_update(dist, d, costs, 0.5, 0.0, w=space.weights,
                             pool=space.pool_variance)
    assert plain.var[:8].mean() == pytest.approx(sigma2 / 4, rel=0.05)   # r / n1 = 1/4 on average
    np.testing.assert_allclose(pooled.var[:8], sigma2, rtol=0.05)
    np.testing.assert_array_equal(pooled.var[8:], plain.var[8:])
    np.testing.assert_array_equal(pooled.mean, plain.mean)
    assert (pooled.var[16:] == sigma2).all()                          # w = 0: untouched


def test_reference_admissible_known_answers():
    from ceps_tuner.protected import reference_admissible
    base = np.array([-0.01, -0.006])                      # mean -0.008
    assert reference_admissible(base, base)
    assert reference_admissible(base - 1.0, base)          # improvements always are
    assert reference_admissible(base + 0.7e-4, base, 0.01)     # + 0.875 % of |mean|
    assert not reference_admissible(base + 0.9e-4, base, 0.01)   # + 1.125 %
    assert not reference_admissible([math.nan, 0.0], base)


def test_lceps_guard_restores_the_last_admissible_mean_and_keeps_the_best_evaluated():
    # Cost |theta - 1|^2 pulls theta[0] to 1, but a mean with theta[0] > 0.5 is not admissible.
    from ceps_tuner.protected import LocalSpace
    seen = []

    def cost(thetas):
        return ((thetas - 1.0) ** 2).sum(axis=1)

    def evaluate(thetas, targets):
        seen.append(np.array(thetas))
        return cost(thetas)[:, None]

    def matched(mean, target):
        return LocalSpace(weights=np.ones(4), bases={0: np.eye(4)}, block=(1, 4), episodes=3,
                          admissible=bool(mean[0] <= 0.5))

    res = LCEPS(np.array([0.4, 0.0, 0.0, 0.0]), TARGETS3[:1],
                CEMSettings(n_samples=20, elite_fraction=0.25, sigma2_init=0.5, sigma2_noise=1e-3),
                SearchSettings(max_iterations=30)).run(evaluate, matched, np.random.default_rng(42))
    assert res.reverted > 0
    assert res.theta[0] <= 0.5                              # the returned mean is admissible
    assert (res.theta[1:] > 0.3).all()                      # the unconstrained ones moved on to 1
    means = np.array([batch[-1] for batch in seen])           # row N: the evaluated mean mu_k
    assert (means[:, 0] <= 0.5).all()                         # every evaluated mean was admissible
    assert res.total_episodes == 30 * (21 + 3) + 3            # + the final mean's check
    assert res.best_cost == np.concatenate([cost(b) for b in seen]).min()
    assert cost(res.best_theta[None])[0] == res.best_cost
    assert 0 <= res.best_iteration < 30
    back = SearchResult.from_dict(json.loads(json.dumps(res.to_dict())))
    np.testing.assert_array_equal(back.best_theta, res.best_theta)
    assert (back.best_cost, back.best_iteration, back.reverted) == (res.best_cost, res.best_iteration,
                                                                   res.reverted)


def test_lceps_over_several_targets_keeps_no_best_sample():
    evaluate, matched, dim = block_problem(np.array([[1.0] * BLOCK, [-1.0] * BLOCK]))
    res = LCEPS(np.zeros(dim), TARGETS3[:2], CEMSettings(n_samples=10),
                SearchSettings(max_iterations=4)).run(evaluate, matched, np.random.default_rng(43))
    assert res.best_theta is None and math.isnan(res.best_cost) and res.reverted == 0


def test_policy_evaluator_admissible_checks_the_reference_episodes():
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets
    from ceps_tuner.tuning import PolicyEvaluator
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    L, B = sets["L"][::5], sets["B"]
    theta0 = pol.get_param_vector().copy()
    ev = PolicyEvaluator(pol, weighting="protected", reference_targets=L)
    assert ev.admissible(theta0)
    space = ev.matched(theta0, B)
    assert space.admissible is True
    np.testing.assert_array_equal(space.reference_costs, ev.reference_baseline)
    broken = theta0 + np.random.default_rng(44).normal(0.0, 0.3, theta0.size)
    assert not ev.admissible(broken)
    assert ev.matched(broken, B).admissible is False
    off = PolicyEvaluator(pol, weighting="protected", reference_targets=L, reference_tolerance=None)
    assert off.admissible(broken) and off.matched(theta0, B).admissible is None


@pytest.mark.slow
def test_tune_returns_the_best_sample_only_when_cheaper_and_admissible(monkeypatch):
    from pathlib import Path
    from arm_sim import ArmParams, make_target_sets
    from ceps_tuner.tuning import PolicyEvaluator, tune
    from xcsf_policy.policy import XCSFPolicy
    pol = XCSFPolicy.load(Path(__file__).resolve().parent.parent / "policies" / "pi_dagger.npz")
    sets = make_target_sets(ArmParams())
    L, B = sets["L"][::10], sets["B"][None]
    kw = dict(iterations=3, cem=CEMSettings(n_samples=10, sigma2_init=0.1, elite_fraction=0.2,
                                            sigma2_noise=1e-6),
              weighting="protected", reference_targets=L, goal_weight=0.2)
    theta, res = tune(pol, "lceps", B, np.random.default_rng(7), **kw)
    mean_cost = PolicyEvaluator(pol, goal_weight=0.2).evaluate(res.theta[None], B)[0, 0]
    expected = res.best_theta if res.best_cost < mean_cost else res.theta
    np.testing.assert_array_equal(theta, expected)
    # the run itself is the same whatever is returned; without it, or inadmissible, the mean
    theta_off, res_off = tune(pol, "lceps", B, np.random.default_rng(7), keep_best=False, **kw)
    np.testing.assert_array_equal(res_off.theta, res.theta)
    np.testing.assert_array_equal(theta_off, res.theta)
    monkeypatch.setattr(PolicyEvaluator, "admissible", lambda self, theta: False)
    theta_bad, _ = tune(pol, "lceps", B, np.random.default_rng(7), **kw)
    np.testing.assert_array_equal(theta_bad, res.theta)
    # the episodes: each iteration's N + 1 and 1 + |L| (the first also gives L's baseline), the final
    # mean's check, and the mean's cost (+ the best's check when it is tried)
    per_iteration = 3 * (11 + 1 + len(L))
    assert res_off.total_episodes == per_iteration + 1 + len(L)
    assert res.total_episodes in (res_off.total_episodes + 1, res_off.total_episodes + 1 + len(L))


def test_lceps_in_a_subspace_keeps_its_exploration_without_signal():
    # One block of n1 = 4 weights with one kept direction and costs that carry no signal: the
    # per-direction refit keeps sigma2 (per coordinate it would shrink by ~1/4 every iteration).
    from ceps_tuner.protected import LocalSpace
    v = np.array([[1.0], [2.0], [0.0], [-1.0]]) / math.sqrt(6.0)
    space = LocalSpace(weights=np.ones(4), bases={0: v}, block=(1, 4))
    noise = np.random.default_rng(45)
    res = LCEPS(np.zeros(4), TARGETS3[:1], CEMSettings(n_samples=400, elite_fraction=0.5,
                                                       sigma2_init=0.04, sigma2_noise=0.0),
                SearchSettings(max_iterations=4, evaluate_mean=False)).run(
        lambda thetas, targets: noise.normal(size=(thetas.shape[0], 1)), lambda mean, target: space,
        np.random.default_rng(46))
    np.testing.assert_allclose(res.var, 0.04, rtol=0.25)
    np.testing.assert_allclose(res.theta - (res.theta @ v) * v[:, 0], 0.0, atol=1e-12)   # in span(v)
