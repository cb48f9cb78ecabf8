"""The fast per-sample-theta path (CEPS batches) gives bit-identical results to the plain one.

XCSFPolicy.with_samples matches each episode's states on its target's slice of the population
(XCSF.fixed_input_index) and reads classifier-major weights (XCSF.params_by_classifier); these
tests pin that every number it produces equals, bit for bit, what separate rollouts of each theta
through the plain policy (XCSF.predict: float32 GEMM matching) and the old per-row-theta path
(XCSF.predict_with_params without `fixed`) produce.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from arm_sim import ArmParams, make_target_sets, rollout
from ceps_tuner.tuning import PolicyEvaluator, batched_rollouts, evaluate_thetas
from xcsf_policy.policy import XCSFPolicy
from xcsf_policy.xcsf import XCSF, XCSFParams

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "policies" / "pi_dagger.npz"
P = ArmParams()
FIELDS = ("J", "reached", "steps", "duration", "effort", "final_distance", "goal_gap")


@pytest.fixture(scope="module")
def shipped():
    if not SHIPPED.is_file():
        pytest.skip("the shipped DAgger policy is absent")
    return XCSFPolicy.load(SHIPPED)


@pytest.fixture(scope="module")
def thetas(shipped):
    theta0 = shipped.get_param_vector().copy()
    rng = np.random.default_rng(5)
    out = theta0 + math.sqrt(0.001) * rng.standard_normal((4, theta0.size))
    out[0] = theta0
    return out


def _assert_same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def _old_path(policy, thetas, sample):
    """The per-row-theta policy as it was: GEMM matching, sample-major thetas, no fixed index."""
    th = np.ascontiguousarray(thetas, dtype=float)

    def act(state, target, rows, k):
        x = policy.inputs(state, target)
        return np.clip(policy.model.predict_with_params(x, th, sample[rows]), 0.0, 1.0)

    return act


def test_batched_per_sample_theta_rollout_equals_separate_rollouts(shipped, thetas):
    T = make_target_sets(P)["T"]
    s, m = thetas.shape[0], T.shape[0]
    sample = np.repeat(np.arange(s), m)
    fast = rollout(P, shipped.with_samples(thetas, sample), np.tile(T, (s, 1)))
    old = rollout(P, _old_path(shipped, thetas, sample), np.tile(T, (s, 1)))
    _assert_same(fast, old)
    pol = shipped.copy()
    for i in range(s):
        pol.set_param_vector(thetas[i])
        alone = rollout(P, pol, T)
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(fast, f)[i * m:(i + 1) * m], getattr(alone, f),
                                          err_msg=f"theta {i}: {f}")


def test_evaluator_costs_equal_separate_rollouts(shipped, thetas):
    T = make_target_sets(P)["T"][::7]
    ev = PolicyEvaluator(shipped, max_batch=25)           # several batches of thetas
    J = ev.evaluate(thetas, T)
    pol = shipped.copy()
    for i in range(thetas.shape[0]):
        pol.set_param_vector(thetas[i])
        np.testing.assert_array_equal(J[i], rollout(P, pol, T).J)
    got = evaluate_thetas(shipped, thetas, T)
    np.testing.assert_array_equal(got["J"], J)
    parts = [(a, b) for a, b, _ in batched_rollouts(shipped, P, thetas, T, max_batch=25)]
    assert parts[0] == (0, 1) and parts[-1][1] == thetas.shape[0]


def test_recorded_episode_and_match_counts_are_unchanged(shipped, thetas):
    target = make_target_sets(P)["B"]
    ev = PolicyEvaluator(shipped)
    rec = ev.episode(thetas[1], target)
    ref = rollout(P, _old_path(shipped, thetas[1:2], np.zeros(1, dtype=np.int64)), target[None], record=True)
    _assert_same(rec, ref)
    for f in ("q", "qd", "a", "u", "hand"):
        np.testing.assert_array_equal(getattr(rec.trajectories, f), getattr(ref.trajectories, f))


def test_a_reused_sample_policy_follows_new_targets(shipped, thetas):
    sets = make_target_sets(P)
    sample = np.array([0, 1, 2], dtype=np.int64)
    pol = shipped.with_samples(thetas, sample)
    old = _old_path(shipped, thetas, sample)
    for targets in (sets["L"][:3], sets["T"][10:13], sets["L"][:3]):
        _assert_same(rollout(P, pol, targets, max_steps=40), rollout(P, old, targets, max_steps=40))


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(11)
    X = rng.uniform(-1.0, 1.0, (3000, 6))
    Y = np.tanh(X @ rng.normal(size=(6, 6)))
    m = XCSF(XCSFParams(max_population=200), 6, 6, np.random.default_rng(12))
    m.fit(X, Y, 20_000)
    return m


def _boundary_points(model, values, rng, per=40):
    """Rows with x[:2] = one of values and the rest on (or a hair off) some classifier's boundary."""
    na, thr = model.n_active, -math.log(model.params.theta_m)
    rows = []
    for g, t in enumerate(values):
        for _ in range(per):
            i = rng.integers(na)
            A, c = model.affine[i], model.centre[i]
            u = rng.normal(size=6)
            x = c + np.linalg.solve(A, u / np.linalg.norm(u) * math.sqrt(thr))
            x *= 1.0 + rng.choice([0.0, 1e-15, -1e-15, 1e-9, -1e-9])
            x[:2] = t
            rows.append((g, x))
    return np.array([g for g, _ in rows]), np.array([x for _, x in rows])


def test_fixed_input_prediction_equals_the_plain_one(model):
    rng = np.random.default_rng(13)
    theta = model.get_param_vector()
    thetas = theta[None] + rng.normal(0.0, 0.1, (3, theta.size))
    values = np.vstack([model.centre[:5, :2], rng.uniform(-1, 1, (5, 2))])
    index = model.fixed_input_index(values)
    g1 = rng.integers(0, len(values), 500)
    X1 = rng.uniform(-1.2, 1.2, (500, 6))
    X1[:, :2] = values[g1]
    g2, X2 = _boundary_points(model, values, rng)
    X = np.vstack([X1, X2])
    group = np.concatenate([g1, g2])
    group[:7] = -1                      # out of range: matched over the whole population
    group[7:14] = len(values)
    X[14:20, 0] += 1e-12                # not the group's values: the same
    sample = rng.integers(0, 3, len(X))
    want = model.predict_with_params(X, thetas, sample)
    got = model.predict_with_params(X, thetas, sample, fixed=(index, group))
    np.testing.assert_array_equal(got, want)
    by_cl = model.params_by_classifier(thetas)
    np.testing.assert_array_equal(model.predict_with_params(X, by_cl, sample, fixed=(index, group)), want)
    np.testing.assert_array_equal(model.predict_with_params(X, by_cl, sample), want)
    for s in range(3):                  # and each row's theta is the plain prediction's
        m2 = XCSF.from_dict(model.to_dict())
        m2.set_param_vector(thetas[s])
        rows = sample == s
        np.testing.assert_array_equal(got[rows], m2.predict(X[rows]))
    # the slices' candidates hold every classifier that matches a row of the group
    hit = model.match(X1)
    for g in range(len(values)):
        cand = set(index.cand[index.ptr[g]:index.ptr[g + 1]].tolist())
        assert set(np.flatnonzero(hit[g1 == g].any(axis=0)).tolist()) <= cand


def test_fixed_index_is_checked_against_the_population(model):
    index = model.fixed_input_index(np.zeros((1, 2)))
    X = np.zeros((3, 6))
    theta = model.get_param_vector()[None]
    with pytest.raises(ValueError, match="groups"):
        model.predict_with_params(X, theta, np.zeros(3, dtype=np.int64),
                                  fixed=(index, np.zeros(2, dtype=np.int64)))
    other = XCSF.from_dict(model.to_dict())
    other.fit(np.zeros((1, 6)) + 0.3, np.zeros((1, 6)), 200, rng=np.random.default_rng(1))
    with pytest.raises(ValueError, match="FixedInputIndex"):
        other.predict_with_params(X, other.get_param_vector()[None], np.zeros(3, dtype=np.int64),
                                  fixed=(index, np.zeros(3, dtype=np.int64)))
    with pytest.raises(ValueError, match="values"):
        model.fixed_input_index(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="thetas"):
        model.predict_with_params(X, theta.reshape(1, 1, -1), np.zeros(3, dtype=np.int64))
