"""Known-answer, invariant and round-trip tests of the XCSF learner core (xcsf_policy.xcsf)."""

import io
import itertools
import math

import numpy as np
import pytest

from xcsf_policy.xcsf import (FORMAT_CLASS, XCSF, FitResult, XCSFParams, ellipsoid_contains,
                              rotation_matrix)

N_IN = 6
N_OUT = 6
NO_GA = 10**9  # theta_ga that never triggers the GA


def givens_product(angles, n):
    """R = G(0,1)(a_0) G(0,2)(a_1) ... built with explicit matrix products (independent of R)."""
    R = np.eye(n)
    for k, (i, j) in enumerate(itertools.combinations(range(n), 2)):
        G = np.eye(n)
        G[i, i] = G[j, j] = math.cos(angles[k])
        G[i, j] = -math.sin(angles[k])
        G[j, i] = math.sin(angles[k])
        R = R @ G
    return R


def assert_affine_maps_are_fresh(model):
    """The cached matching maps equal diag(1/s) R^T built independently from the angles."""
    affine = [(givens_product(a, N_IN) / s).T for a, s in zip(model.angles, model.stretch)]
    np.testing.assert_allclose(model.affine, np.stack(affine), rtol=1e-12, atol=1e-12)


def smooth_target(X):
    """A smooth map [-1, 1]^6 -> R^6."""
    return np.stack([np.sin(2.0 * X[:, 0] + X[:, 1]), np.cos(X[:, 2] * X[:, 3]),
                     X[:, 4] ** 2 - X[:, 5], np.tanh(X.sum(axis=1)), X[:, 0] * X[:, 5],
                     np.sin(X[:, 1] - X[:, 3]) * X[:, 2]], axis=1)


def population_dict(params, centre, stretch, angles, **fields):
    """to_dict()-style state of a constructed population (defaults for unspecified fields)."""
    na, n = centre.shape
    d = {"class": FORMAT_CLASS, "format_version": 1, "n_in": n, "n_out": N_OUT,
         "time": fields.pop("time", 1000)}
    for name, value in params.to_dict().items():
        d["params." + name] = value
    d.update(centre=np.asarray(centre, float), stretch=np.asarray(stretch, float),
             angles=np.asarray(angles, float),
             weights=fields.pop("weights", np.zeros((na, N_OUT, n + 1))),
             gain=fields.pop("gain", np.tile(np.eye(n + 1) * params.rls_p0, (na, 1, 1))),
             error=fields.pop("error", np.full(na, 0.5)),
             fitness=fields.pop("fitness", np.full(na, 0.1)),
             numerosity=fields.pop("numerosity", np.ones(na, dtype=np.int64)),
             experience=fields.pop("experience", np.full(na, 50, dtype=np.int64)),
             setsize=fields.pop("setsize", np.full(na, 10.0)),
             timestamp=fields.pop("timestamp", np.zeros(na, dtype=np.int64)))
    assert not fields
    return d


def random_population(rng, na, params, n=N_IN):
    """Random rotated ellipsoids with random linear models."""
    centre = rng.uniform(-1.0, 1.0, (na, n))
    stretch = np.exp(rng.uniform(math.log(0.05), math.log(2.0), (na, n)))
    angles = rng.uniform(-math.pi, math.pi, (na, n * (n - 1) // 2))
    weights = rng.normal(size=(na, N_OUT, n + 1))
    fitness = rng.uniform(0.01, 1.0, na)
    d = population_dict(params, centre, stretch, angles, weights=weights, fitness=fitness)
    return XCSF.from_dict(d, rng=rng)


@pytest.fixture(scope="module")
def trained():
    """A population trained on the smooth map (shared, never modified by the tests)."""
    rng = np.random.default_rng(7)
    X = rng.uniform(-1.0, 1.0, (4000, N_IN))
    model = XCSF(XCSFParams(), N_IN, N_OUT, np.random.default_rng(8))
    model.fit(X, smooth_target(X), 30_000)
    return model


def test_params_defaults_profiles_and_validation():
    p = XCSFParams()
    assert (p.max_population, p.beta, p.eps0, p.alpha, p.nu, p.delta) == (500, 0.1, 0.01, 1.0,
                                                                          5.0, 0.1)
    assert (p.theta_del, p.theta_ga, p.theta_sub, p.ga_subsumption) == (20, 50, 20, True)
    assert (p.fitness_init, p.child_fitness_factor) == (0.01, 0.1)
    assert (p.s_min, p.cover_range) == (0.01, 0.99)
    assert p.theta_m == math.exp(-1.0) and (p.rls_p0, p.rls_forget) == (1000.0, 1.0)
    assert (p.tournament, p.condition, p.compaction) == (0.4, "rotating", False)
    paper = XCSFParams.paper()
    assert (paper.max_population, paper.beta, paper.compaction) == (500, 1.0, False)
    assert XCSFParams.default() == p
    assert XCSFParams.from_dict(p.to_dict()) == p
    assert XCSFParams.from_dict({"beta": np.float64(0.5)}).beta == 0.5
    with pytest.raises(ValueError, match="unknown"):
        XCSFParams.from_dict({"betta": 0.5})
    with pytest.raises(ValueError, match="beta"):
        XCSFParams(beta=0.0)
    with pytest.raises(ValueError, match="max_population"):
        XCSFParams(max_population=2.5)
    with pytest.raises(ValueError, match="condition"):
        XCSFParams(condition="sphere")
    with pytest.raises(ValueError, match="ga_subsumption"):
        XCSFParams(ga_subsumption=1)
    for f in XCSFParams.__dataclass_fields__.values():
        assert f.metadata["description"] and "bounds" in f.metadata


def test_rotation_matrix_matches_explicit_givens_product():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 6):
        a = rng.uniform(-math.pi, math.pi, n * (n - 1) // 2)
        R = rotation_matrix(a, n)
        np.testing.assert_allclose(R, givens_product(a, n), rtol=0, atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(n), rtol=0, atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_linear_target_learned_exactly_by_one_classifier():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(N_IN, N_OUT))
    b = rng.normal(size=N_OUT)
    X = rng.uniform(-1.0, 1.0, (500, N_IN))
    params = XCSFParams(s_min=100.0, cover_range=0.0, theta_ga=NO_GA, rls_p0=1e6)
    model = XCSF(params, N_IN, N_OUT, np.random.default_rng(2))
    model.fit(X, X @ A + b, 3000)
    assert model.n_active == 1 and model.numerosity_sum == 1
    Xt = rng.uniform(-1.0, 1.0, (200, N_IN))
    assert np.abs(model.predict(Xt) - (Xt @ A + b)).max() < 1e-6
    W = model.weights[0]
    np.testing.assert_allclose(W[:, 1:], A.T, rtol=0, atol=1e-6)
    assert model.error[0] < 1e-6


def test_matching_and_activity_against_direct_formula():
    rng = np.random.default_rng(3)
    params = XCSFParams()
    model = random_population(rng, 300, params)
    c, s, a = model.centre, model.stretch, model.angles
    R = np.stack([givens_product(a_i, N_IN) for a_i in a])
    # random states plus states on the boundary d^2 = 1 +- 1e-7 of the first 50 classifiers
    X = [rng.uniform(-1.5, 1.5, (400, N_IN))]
    for i in range(50):
        u = rng.normal(size=N_IN)
        for scale in (1.0 - 1e-7, 1.0 + 1e-7):
            X.append((c[i] + R[i] @ (s[i] * u / np.linalg.norm(u) * math.sqrt(scale)))[None])
    X = np.concatenate(X)
    U = np.einsum("bij,ijk->bik", X[:, None] - c[None], R) / s[None]  # R^T (x - c) / s
    d2 = (U ** 2).sum(axis=2)
    expected = np.exp(-d2) >= params.theta_m
    np.testing.assert_allclose(model.distance2(X), d2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.activity(X), np.exp(-d2), rtol=1e-9, atol=1e-300)
    np.testing.assert_array_equal(model.match(X), expected)  # batched (GEMM) path
    small = np.concatenate([model.match(X[k:k + 3]) for k in range(0, X.shape[0], 3)])
    np.testing.assert_array_equal(small, expected)  # small-batch path
    np.testing.assert_array_equal(model.matched_classifiers(X[:5]),
                                  np.flatnonzero(expected[:5].any(axis=0)))
    for i in range(50):  # each boundary pair: inside matches, outside does not
        assert expected[400 + 2 * i, i] and not expected[401 + 2 * i, i]


@pytest.mark.parametrize("tiny", [1e-9, 1e-16])  # float32 GEMM with wide bands; float64 path
def test_matching_exact_for_extreme_stretches(tiny):
    rng = np.random.default_rng(19)
    model = random_population(rng, 100, XCSFParams())
    d = model.to_dict()
    d["centre"][0] = 0.0
    d["stretch"][0] = tiny
    model = XCSF.from_dict(d)
    R = givens_product(model.angles[0], N_IN)
    u = rng.normal(size=(200, N_IN))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= np.where(np.arange(200) % 2 == 0, 0.5, 1.5)[:, None]  # inside, outside
    X = np.concatenate([(u * tiny) @ R.T, rng.uniform(-1.0, 1.0, (100, N_IN))])
    U = np.einsum("bij,ijk->bik", X[:, None] - model.centre[None],
                  np.stack([givens_product(a, N_IN) for a in model.angles])) / model.stretch
    expected = (U ** 2).sum(axis=2) <= 1.0
    assert expected[:200:2, 0].all() and not expected[1:200:2, 0].any()
    np.testing.assert_array_equal(model.match(X), expected)


def test_prediction_is_fitness_weighted_mean_of_matching_models():
    rng = np.random.default_rng(4)
    model = random_population(rng, 200, XCSFParams())
    X = rng.uniform(-1.0, 1.0, (50, N_IN))
    M = model.match(X)
    z = np.concatenate([np.ones((50, model.n_active, 1)), X[:, None] - model.centre[None]],
                       axis=2)
    p = np.einsum("ikj,bij->bik", model.weights, z)
    w = M * model.fitness[None]
    expected = np.einsum("bi,bik->bk", w, p) / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    np.testing.assert_allclose(model.predict(X), expected, rtol=1e-12, atol=1e-12)
    for b in range(5):  # batch of 1 equals one row of the batch
        np.testing.assert_array_equal(model.predict(X[b]), model.predict(X)[b])


def test_default_action_is_zero_off_coverage(trained):
    far = np.full((4, N_IN), 50.0)
    far[1] *= -1.0
    assert not trained.match(far).any()
    np.testing.assert_array_equal(trained.predict(far), np.zeros((4, N_OUT)))
    np.testing.assert_array_equal(trained.predict(far[0]), np.zeros(N_OUT))
    empty = XCSF(XCSFParams(), N_IN, N_OUT, None)
    np.testing.assert_array_equal(empty.predict(np.zeros((3, N_IN))), np.zeros((3, N_OUT)))


def test_population_invariants_through_a_long_run():
    rng = np.random.default_rng(5)
    X = rng.uniform(-1.0, 1.0, (3000, N_IN))
    Y = smooth_target(X)
    params = XCSFParams(max_population=300)
    model = XCSF(params, N_IN, N_OUT, np.random.default_rng(6))
    calls = []

    def check(i, total):
        calls.append(i)
        na = model.n_active
        assert 1 <= na <= params.max_population
        assert model.numerosity_sum == model.numerosity.sum() <= params.max_population
        assert (model.numerosity >= 1).all() and (model.experience >= 0).all()
        assert (model.stretch > 0).all() and (model.fitness >= 0).all()
        for a in (model.centre, model.stretch, model.angles, model.weights, model.gain,
                  model.error, model.fitness, model.setsize):
            assert np.isfinite(a).all()
        conditions = np.concatenate([model.centre, model.stretch, model.angles], axis=1)
        assert np.unique(conditions, axis=0).shape[0] == na  # no duplicate conditions
        np.testing.assert_array_equal(model.gain, np.swapaxes(model.gain, 1, 2))
        assert (np.abs(model.angles) <= math.pi).all()

    result = model.fit(X, Y, 20_000, progress=check)
    assert isinstance(result, FitResult)
    assert (result.iterations, result.time, result.n_active) == (20_000, 20_000, model.n_active)
    assert calls == list(range(200, 20_001, 200))
    assert_affine_maps_are_fresh(model)


def test_axis_condition_keeps_angles_zero():
    rng = np.random.default_rng(9)
    X = rng.uniform(-1.0, 1.0, (1000, N_IN))
    model = XCSF(XCSFParams(condition="axis", max_population=100), N_IN, N_OUT,
                 np.random.default_rng(10))
    model.fit(X, smooth_target(X), 5000)
    assert model.n_active > 10
    np.testing.assert_array_equal(model.angles, 0.0)


def test_deletion_votes_formula():
    params = XCSFParams(max_population=10)
    c = np.arange(4.0)[:, None] * np.ones((1, N_IN))
    d = population_dict(params, c, np.ones((4, N_IN)), np.zeros((4, 15)),
                        numerosity=np.array([2, 1, 1, 3]), setsize=np.array([10.0, 4, 6, 8]),
                        experience=np.array([100, 100, 5, 30]),
                        fitness=np.array([0.4, 0.001, 0.001, 0.6]))
    model = XCSF.from_dict(d)
    mean_f = 1.002 / 7
    # classifier 1: experienced and F/num < delta mean F -> boosted; 2: inexperienced
    expected = [20.0, 4.0 * mean_f / 0.001, 6.0, 24.0]
    np.testing.assert_allclose(model.deletion_votes(), expected, rtol=1e-12)


def test_deletion_roulette_follows_the_votes():
    params = XCSFParams(max_population=6, theta_ga=NO_GA)
    c = np.array([[0.0] * N_IN, [3.0] * N_IN, [6.0] * N_IN])
    d = population_dict(params, c, np.ones((3, N_IN)), np.zeros((3, 15)),
                        numerosity=np.array([3, 2, 1]), setsize=np.array([4.0, 6, 2]),
                        experience=np.array([5, 100, 5]), fitness=np.array([0.3, 0.2, 0.1]))
    votes = XCSF.from_dict(d).deletion_votes()
    counts = np.zeros(3)
    trials = 1500
    for seed in range(trials):
        model = XCSF.from_dict(d, rng=np.random.default_rng(seed))
        model.learn_one(np.full(N_IN, -9.0), np.zeros(N_OUT))  # covers, deletes one first
        assert model.numerosity_sum == 6 and model.centre[-1, 0] == -9.0
        lost = [3, 2, 1] - np.array([model.numerosity[np.flatnonzero(model.centre[:, 0] == ci)]
                                     .sum() for ci in (0.0, 3.0, 6.0)])
        assert lost.sum() == 1
        counts += lost
    expected = votes / votes.sum() * trials
    assert np.all(np.abs(counts - expected) < 4.0 * np.sqrt(expected))


def test_ellipsoid_containment_known_cases():
    n = 2
    zero = np.zeros(1)
    unit = (np.zeros(n), np.ones(n), zero)
    assert ellipsoid_contains(unit, (np.zeros(n), np.full(n, 0.5), zero))
    assert not ellipsoid_contains((np.zeros(n), np.full(n, 0.5), zero), unit)
    assert ellipsoid_contains(unit, unit)
    assert ellipsoid_contains(unit, (np.array([0.5 - 1e-6, 0.0]), np.full(n, 0.5), zero))
    assert not ellipsoid_contains(unit, (np.array([0.5 + 1e-6, 0.0]), np.full(n, 0.5), zero))
    long_x = (np.zeros(n), np.array([2.0, 0.5]), zero)
    assert not ellipsoid_contains(long_x, (np.zeros(n), np.array([2.0, 0.5]),
                                           np.array([math.pi / 2])))
    same_turned = (np.zeros(n), np.array([0.5, 2.0]), np.array([math.pi / 2]))
    assert ellipsoid_contains(long_x, same_turned)  # the same ellipse up to rounding
    assert not ellipsoid_contains(long_x, (same_turned[0], same_turned[1],
                                           np.array([math.pi / 2 + 1e-6])))
    assert ellipsoid_contains(long_x, (np.array([1.5, 0.0]), np.full(n, 0.1), zero))
    assert not ellipsoid_contains(long_x, (np.array([0.0, 0.45]), np.full(n, 0.1), zero))


def test_ellipsoid_containment_against_boundary_sampling():
    rng = np.random.default_rng(11)
    n = 3
    u = rng.normal(size=(4000, n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    decided = [0, 0]
    for _ in range(300):
        outer = (rng.uniform(-0.2, 0.2, n), rng.uniform(0.5, 1.5, n), rng.uniform(-3, 3, 3))
        inner = (rng.uniform(-0.5, 0.5, n), rng.uniform(0.1, 0.8, n), rng.uniform(-3, 3, 3))
        R_o, R_i = givens_product(outer[2], n), givens_product(inner[2], n)
        boundary = inner[0] + (u * inner[1]) @ R_i.T
        d2 = (((boundary - outer[0]) @ R_o) / outer[1]) ** 2
        worst = d2.sum(axis=1).max()
        inside = ellipsoid_contains(outer, inner)
        if inside:
            assert worst <= 1.0 + 1e-9
        if worst < 0.999:
            assert inside
        if worst > 1.0:
            assert not inside
        decided[inside] += 1
    assert min(decided) > 10


def test_ga_subsumption_absorbs_children_inside_an_accurate_parent():
    parent = (np.zeros(N_IN), np.ones(N_IN), np.zeros(15))
    outcome = {}
    for subsumption in (True, False):
        params = XCSFParams(ga_subsumption=subsumption, theta_ga=0, mutation_rate=0.2,
                            max_population=50)
        d = population_dict(params, parent[0][None], parent[1][None], parent[2][None],
                            error=np.zeros(1), experience=np.array([100]), fitness=np.ones(1))
        for seed in range(40):
            model = XCSF.from_dict(d, rng=np.random.default_rng(seed))
            model.learn_one(np.zeros(N_IN), np.zeros(N_OUT))  # exact: error stays 0
            assert model.numerosity_sum == 3 and model.error[0] == 0.0
            children = [(model.centre[i], model.stretch[i], model.angles[i])
                        for i in range(1, model.n_active)]
            inside = sum(ellipsoid_contains(parent, ch) for ch in children)
            outcome[subsumption, seed] = (model.numerosity[0] - 1, len(children), inside)
    for seed in range(40):
        absorbed, inserted, inside = outcome[True, seed]
        assert inside == 0 and absorbed + inserted == 2  # every child inside was absorbed
        # the same children without subsumption: those absorbed above are inserted instead
        assert outcome[False, seed] == (0, 2, absorbed)
    assert sum(outcome[True, seed][0] for seed in range(40)) >= 3


def test_to_dict_from_dict_round_trip_through_npz(trained):
    d = trained.to_dict()
    assert all(not isinstance(v, np.ndarray) or v.dtype != object for v in d.values())
    buf = io.BytesIO()
    np.savez(buf, **d)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as f:
        loaded = XCSF.from_dict(f, rng=np.random.default_rng(0))
    assert loaded.params == trained.params and loaded.time == trained.time
    for key, value in loaded.to_dict().items():
        np.testing.assert_array_equal(value, d[key], err_msg=key)
    X = np.random.default_rng(12).uniform(-1.0, 1.0, (300, N_IN))
    np.testing.assert_array_equal(loaded.predict(X), trained.predict(X))
    np.testing.assert_array_equal(loaded.match(X), trained.match(X))
    # both continue identically from the same generator state
    a = XCSF.from_dict(d, rng=np.random.default_rng(1))
    b = XCSF.from_dict(d, rng=np.random.default_rng(1))
    Y = smooth_target(X)
    a.fit(X, Y, 500)
    b.fit(X, Y, 500)
    for key, value in a.to_dict().items():
        np.testing.assert_array_equal(value, b.to_dict()[key], err_msg=key)


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(centre=d["centre"][:-1]), "centre"),
    (lambda d: d["weights"].__setitem__((0, 0, 0), np.nan), "weights"),
    (lambda d: d.update(numerosity=d["numerosity"].astype(float)), "numerosity"),
    (lambda d: d.update(stretch=-d["stretch"]), "stretch"),
    (lambda d: d.update(extra=np.zeros(1)), "unknown"),
    (lambda d: d.update({"class": "Other"}), "class"),
    (lambda d: d.update(format_version=99), "format_version"),
    (lambda d: d.update({"params.max_population": 2}), "numerosity"),
    (lambda d: d.update({"params.bogus": 1}), "unknown"),
    (lambda d: d.pop("gain"), "gain"),
])
def test_from_dict_rejects_invalid_state(trained, change, message):
    d = trained.to_dict()
    change(d)
    with pytest.raises(ValueError, match=message):
        XCSF.from_dict(d)


def test_param_vector_round_trip_and_locality(trained):
    model = XCSF.from_dict(trained.to_dict())
    theta = model.get_param_vector()
    assert theta.shape == (model.n_params,) == (model.n_active * N_OUT * (N_IN + 1),)
    assert np.shares_memory(theta, model.weights)
    slices = model.param_slices()
    assert len(slices) == model.n_active and slices[0].start == 0
    assert all(a.stop == b.start for a, b in zip(slices, slices[1:]))
    assert slices[-1].stop == theta.size
    X = np.random.default_rng(13).uniform(-1.0, 1.0, (500, N_IN))
    before = model.predict(X)
    model.set_param_vector(theta.copy())
    np.testing.assert_array_equal(model.predict(X), before)
    with pytest.raises(ValueError, match="theta"):
        model.set_param_vector(theta[:-1])
    j = int(np.argmax(model.match(X).sum(axis=0)))
    perturbed = theta.copy()
    perturbed[slices[j]] += 0.5
    np.testing.assert_array_equal(perturbed.reshape(model.weights.shape)[j],
                                  model.weights[j] + 0.5)
    model.set_param_vector(perturbed)
    after = model.predict(X)
    hit = model.match(X)[:, j]
    assert hit.sum() > 0
    np.testing.assert_array_equal(after[~hit], before[~hit])
    assert np.all(np.abs(after[hit] - before[hit]).max(axis=1) > 0)
    model.set_param_vector(theta)


def test_predict_one_is_predict_of_one_row(trained):
    rng = np.random.default_rng(15)
    X = rng.uniform(-1.2, 1.2, (300, N_IN))
    batch = trained.predict(X)
    for i in range(len(X)):
        np.testing.assert_array_equal(trained.predict_one(X[i]), batch[i])
        np.testing.assert_array_equal(trained.predict_one(X[i]), trained.predict(X[i]))
    assert np.count_nonzero(np.any(batch != 0.0, axis=1)) > 30        # matched rows among them


def test_predict_one_follows_the_conditions_after_more_learning_and_compaction(trained):
    """predict_one's cached matching coefficients are rebuilt whenever the conditions change."""
    rng = np.random.default_rng(16)
    model = XCSF.from_dict(trained.to_dict(), np.random.default_rng(3))
    X = rng.uniform(-1.2, 1.2, (200, N_IN))
    for i in range(20):
        model.predict_one(X[i])                       # builds the cache
    before = model.predict(X)
    model.fit(X, smooth_target(X) + 0.5, 3_000)     # moves, adds and deletes classifiers
    for change in ("fit", "learn_one", "compact"):
        if change == "learn_one":
            model.learn_one(X[0], smooth_target(X[:1])[0] - 0.3)
        elif change == "compact":
            model.compact()
        batch = model.predict(X)
        fresh = XCSF.from_dict(model.to_dict())        # no cache: the reference
        reference = fresh.predict(X)
        np.testing.assert_array_equal(batch, reference)
        for i in range(len(X)):
            np.testing.assert_array_equal(model.predict_one(X[i]), reference[i])
    assert not np.array_equal(before, batch)


def test_predict_with_params_uses_each_rows_theta(trained):
    rng = np.random.default_rng(14)
    theta = trained.get_param_vector().copy()
    thetas = theta[None] + rng.normal(0.0, 0.1, (5, theta.size))
    X = rng.uniform(-1.0, 1.0, (400, N_IN))
    index = rng.integers(0, 5, 400)
    got = trained.predict_with_params(X, thetas, index)
    model = XCSF.from_dict(trained.to_dict())
    for s in range(5):
        model.set_param_vector(thetas[s])
        rows = index == s
        np.testing.assert_allclose(got[rows], model.predict(X[rows]), rtol=0, atol=1e-12)
    small = trained.predict_with_params(X[:3], thetas, index[:3])  # small-batch path
    np.testing.assert_array_equal(small, got[:3])
    with pytest.raises(ValueError, match="sample_index"):
        trained.predict_with_params(X, thetas, np.full(400, 5))
    with pytest.raises(ValueError, match="thetas"):
        trained.predict_with_params(X, thetas[:, :-1], index)


def test_same_seed_gives_identical_population():
    rng = np.random.default_rng(15)
    X = rng.uniform(-1.0, 1.0, (500, N_IN))
    Y = smooth_target(X)
    runs = []
    for seed in (3, 3, 4):
        model = XCSF(XCSFParams(max_population=100), N_IN, N_OUT, np.random.default_rng(seed))
        model.fit(X, Y, 3000)
        runs.append(model.to_dict())
    for key in runs[0]:
        np.testing.assert_array_equal(runs[0][key], runs[1][key], err_msg=key)
    assert runs[0]["centre"].shape != runs[2]["centre"].shape or not np.array_equal(
        runs[0]["centre"], runs[2]["centre"])


def test_smooth_function_learned_well_below_its_std(trained):
    rng = np.random.default_rng(16)
    Xt = rng.uniform(-1.0, 1.0, (2000, N_IN))
    Yt = smooth_target(Xt)
    rmse = np.sqrt(np.mean((trained.predict(Xt) - Yt) ** 2))
    assert trained.numerosity_sum == 500
    assert rmse < 0.3 * Yt.std()


def test_compaction_keeps_a_valid_population(trained):
    model = XCSF.from_dict(trained.to_dict())
    numsum = model.numerosity_sum
    removed = model.compact()
    assert removed == trained.n_active - model.n_active > 0
    assert model.numerosity_sum <= numsum
    assert (model.experience >= model.params.theta_sub).all()
    X = np.random.default_rng(17).uniform(-1.0, 1.0, (200, N_IN))
    assert np.isfinite(model.predict(X)).all()
    assert_affine_maps_are_fresh(model)
    rng = np.random.default_rng(18)
    X = rng.uniform(-1.0, 1.0, (1000, N_IN))
    model = XCSF(XCSFParams(compaction=True, max_population=100), N_IN, N_OUT, rng)
    model.fit(X, smooth_target(X), 3000)
    assert (model.experience >= model.params.theta_sub).all()


def test_input_validation():
    model = XCSF(XCSFParams(), N_IN, N_OUT, None)
    with pytest.raises(ValueError, match="Generator"):
        model.learn_one(np.zeros(N_IN), np.zeros(N_OUT))
    model = XCSF(XCSFParams(), N_IN, N_OUT, np.random.default_rng(0))
    with pytest.raises(ValueError, match="finite"):
        model.learn_one(np.full(N_IN, np.nan), np.zeros(N_OUT))
    with pytest.raises(ValueError, match="shape"):
        model.fit(np.zeros((3, 5)), np.zeros((3, N_OUT)), 10)
    with pytest.raises(ValueError, match="shape"):
        model.predict(np.zeros((3, 5)))


def test_condensation_explores_no_new_conditions(trained):
    """Condensation creates no new shapes by the GA: every classifier after it has the condition
    of one before it or is a covering classifier centred on a sample (mutation and crossover are
    off); the macro-classifier count falls and the numerosity bound holds."""
    X = np.random.default_rng(7).uniform(-1.0, 1.0, (4000, N_IN))   # the fixture's samples
    Y = smooth_target(X)
    model = XCSF.from_dict(trained.to_dict())
    out = model.condense(X, Y, 20_000, rng=np.random.default_rng(21))
    assert out.iterations == 20_000 and model.time == trained.time + 20_000
    assert model.n_active < trained.n_active
    assert model.numerosity_sum <= model.params.max_population
    known = np.concatenate([trained.centre, X])
    for c in model.centre:
        assert np.abs(known - c).max(axis=1).min() == 0.0
    assert_affine_maps_are_fresh(model)
    free = XCSF.from_dict(trained.to_dict())
    free.fit(X, Y, 20_000, rng=np.random.default_rng(21))
    assert any(np.abs(known - c).max(axis=1).min() > 0.0 for c in free.centre)


def test_union_predicts_the_fitness_weighted_mean_over_all_members():
    rng = np.random.default_rng(22)
    params = XCSFParams(max_population=40)
    a, b = random_population(rng, 30, params), random_population(rng, 25, params)
    u = XCSF.union([a, b])
    assert u.n_active == 55 and u.params.max_population == 80
    np.testing.assert_array_equal(u.get_param_vector(),
                                  np.concatenate([a.get_param_vector(), b.get_param_vector()]))
    X = rng.uniform(-1.0, 1.0, (300, N_IN))
    # Direct formula over the joined classifiers.
    F = np.concatenate([a.fitness, b.fitness])
    Wt = np.concatenate([a.weights, b.weights])
    C = np.concatenate([a.centre, b.centre])
    m = np.concatenate([a.match(X), b.match(X)], axis=1)
    Z = np.concatenate([np.ones((X.shape[0], C.shape[0], 1)), X[:, None, :] - C[None]], axis=2)
    p = np.einsum("bi,imj,bij->bm", m * F, Wt, Z)
    s = (m * F).sum(axis=1, keepdims=True)
    expected = np.where(s > 0, p / np.where(s > 0, s, 1.0), 0.0)
    np.testing.assert_allclose(u.predict(X), expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="at least one"):
        XCSF.union([])
    with pytest.raises(ValueError, match="condition"):
        XCSF.union([a, XCSF(XCSFParams(condition="axis"), N_IN, N_OUT, None)])
