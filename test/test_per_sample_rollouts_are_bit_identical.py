"""The fast per-sample-theta path (CEPS batches) gives bit-identical results to the plain one.

XCSFPolicy.with_samples matches each episode's states on its target's slice of the population
(XCSF.fixed_input_index); these tests pin that every number it produces equals, bit for bit, what
separate rollouts of each theta through the plain policy (XCSF.predict: float32 GEMM matching) and
the old per-row-theta path (XCSF.predict_with_params without `fixed`) produce. The rollout's numpy
code (the in-place plant loop, the goal test, the policy inputs) is pinned, bit for bit, to the
plain expressions it replaced.
"""

import math
import threading
from pathlib import Path

import numpy as np
import pytest

from arm_sim import ArmParams, PlantState, control_step, make_target_sets, rollout
from arm_sim.plant import hand_kinematics, hand_position, hand_velocity
from arm_sim.task import _squared_norms, goal_excess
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


@pytest.mark.slow
def test_threaded_rollouts_are_bit_identical_and_run_on_threads(shipped, thetas, monkeypatch):
    T = make_target_sets(P)["T"]
    many = np.vstack([thetas] * 6)[:23]                  # 23 x 94 = 2,162 episodes: 2 threads of >= 1,000
    one = PolicyEvaluator(shipped, threads=1).evaluate(many, T)
    assert np.array_equal(PolicyEvaluator(shipped, threads=2).evaluate(many, T), one)
    assert np.array_equal(PolicyEvaluator(shipped, threads=3, max_batch=800).evaluate(many, T), one)
    assert np.array_equal(evaluate_thetas(shipped, many, T, threads=2)["J"], one)
    import ceps_tuner.tuning as tuning
    names, real = [], tuning.rollout

    def spy(*args, **kwargs):
        names.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(tuning, "rollout", spy)
    parts = [(a, b) for a, b, _ in batched_rollouts(shipped, P, many, T, threads=2)]
    assert parts == [(0, 11), (11, 23)]                   # 1,034 and 1,128 episodes, in order
    assert len(names) == 2 and all(n.startswith("rollout") for n in names)
    names.clear()
    list(batched_rollouts(shipped, P, many[:2], T, threads=2))   # 188 episodes: not split
    assert names == [threading.current_thread().name]


def test_rollout_chunks_and_default_threads(monkeypatch):
    from ceps_tuner.tuning import MIN_EPISODES_PER_THREAD, default_threads, rollout_chunks
    for s, m, mb, th in [(101, 94, 20000, 1), (101, 94, 20000, 2), (300, 94, 20000, 1),
                         (5, 3, 20000, 4), (101, 94, 900, 2), (1, 94, 20000, 8)]:
        ch = rollout_chunks(s, m, mb, th)
        assert ch[0][0] == 0 and ch[-1][1] == s and all(a < b for a, b in ch)
        assert all(ch[i][1] == ch[i + 1][0] for i in range(len(ch) - 1))
        sizes = [b - a for a, b in ch]
        assert max(sizes) - min(sizes) <= 1 and max(sizes) <= max(1, mb // m)
        if len(ch) > -(-s // max(1, mb // m)):           # split only for the threads
            assert len(ch) <= th and min(sizes) * m >= MIN_EPISODES_PER_THREAD
    assert len(rollout_chunks(101, 94, 20000, 1)) == 1 and len(rollout_chunks(101, 94, 20000, 2)) == 2
    assert len(rollout_chunks(5, 3, 20000, 4)) == 1
    monkeypatch.setenv("ADAPTIVE_REACH_THREADS", "3")
    assert default_threads() == 3
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("ADAPTIVE_REACH_THREADS", bad)
        with pytest.raises(ValueError, match="ADAPTIVE_REACH_THREADS"):
            default_threads()
    monkeypatch.delenv("ADAPTIVE_REACH_THREADS")
    assert default_threads() >= 1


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
    X3 = rng.uniform(30.0, 40.0, (70, 6))  # far from every classifier: blocks keeping no candidate
    X3[:, :2] = values[0]
    X = np.vstack([X1, X2, X3])
    group = np.concatenate([g1, g2, np.zeros(70, dtype=np.int64)])
    group[:7] = -1                      # out of range: matched over the whole population
    group[7:14] = len(values)
    X[14:20, 0] += 1e-12                # not the group's values: the same
    sample = rng.integers(0, 3, len(X))
    want = model.predict_with_params(X, thetas, sample)
    got = model.predict_with_params(X, thetas, sample, fixed=(index, group))
    np.testing.assert_array_equal(got, want)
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


def _control_step_plain(p, state, u):
    """The batched linear-law control step as written before it worked in place."""
    k1, k2, k3 = p.inertia_constants
    bm = p.damping_array
    b11, b12, b21, b22 = bm[0, 0], bm[0, 1], bm[1, 0], bm[1, 1]
    dt = p.dt
    u = np.clip(u, 0.0, 1.0)
    tau = u @ p.torque_map
    t1, t2 = tau[:, 0], tau[:, 1]
    q1, q2 = state.q[:, 0].copy(), state.q[:, 1].copy()
    w1, w2 = state.qd[:, 0].copy(), state.qd[:, 1].copy()
    lo1, lo2 = p.q_min
    hi1, hi2 = p.q_max
    for _ in range(p.substeps):
        c2, s2 = np.cos(q2), np.sin(q2)
        ks = k2 * s2
        r1 = t1 + ks * w2 * (2.0 * w1 + w2) - b11 * w1 - b12 * w2
        r2 = t2 - ks * w1 * w1 - b21 * w1 - b22 * w2
        m11 = k1 + 2.0 * k2 * c2
        m12 = k3 + k2 * c2
        inv_det = dt / (m11 * k3 - m12 * m12)
        w1 = w1 + (k3 * r1 - m12 * r2) * inv_det
        w2 = w2 + (m11 * r2 - m12 * r1) * inv_det
        q1 = q1 + dt * w1
        q2 = q2 + dt * w2
        hit1 = (q1 < lo1) | (q1 > hi1)
        if hit1.any():
            q1 = np.clip(q1, lo1, hi1)
            w1 = np.where(hit1, 0.0, w1)
        hit2 = (q2 < lo2) | (q2 > hi2)
        if hit2.any():
            q2 = np.clip(q2, lo2, hi2)
            w2 = np.where(hit2, 0.0, w2)
    return PlantState(np.stack([q1, q2], axis=1), np.stack([w1, w2], axis=1), u)


def _hand_plain(p, q, qd):
    """Hand position and velocity (B, 2) as hand_position and hand_velocity computed them."""
    q1, q12 = q[:, 0], q[:, 0] + q[:, 1]
    w1, w12 = qd[:, 0], qd[:, 0] + qd[:, 1]
    pos = np.stack([p.l1 * np.cos(q1) + p.l2 * np.cos(q12),
                    p.l1 * np.sin(q1) + p.l2 * np.sin(q12)], axis=-1)
    vel = np.stack([-p.l1 * np.sin(q1) * w1 - p.l2 * np.sin(q12) * w12,
                    p.l1 * np.cos(q1) * w1 + p.l2 * np.cos(q12) * w12], axis=-1)
    return pos, vel


def test_rollout_numpy_code_equals_the_plain_expressions(shipped):
    rng = np.random.default_rng(21)
    B = 400
    lo, hi = P.q_min_array, P.q_max_array
    q = rng.uniform(lo - 0.05, hi + 0.05, (B, 2))       # some arms start beyond a joint stop
    s = PlantState(q, rng.normal(0.0, 3.0, (B, 2)), np.zeros((B, 6)))
    u = rng.uniform(-0.2, 1.2, (B, 6)) * (rng.random((B, 6)) < 0.8)
    for _ in range(10):
        fast, plain = control_step(P, s, u), _control_step_plain(P, s, u)
        for a, b in zip(fast, plain):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(np.signbit(a), np.signbit(b))
        s = fast
    pos, vel = _hand_plain(P, s.q, s.qd)
    x, y, vx, vy = hand_kinematics(P, s.q, s.qd)
    np.testing.assert_array_equal(np.stack([x, y], axis=-1), pos)
    np.testing.assert_array_equal(np.stack([vx, vy], axis=-1), vel)
    np.testing.assert_array_equal(hand_position(P, s.q), pos)
    np.testing.assert_array_equal(hand_velocity(P, s.q, s.qd), vel)
    target = pos + rng.normal(0.0, 0.02, (B, 2)) * (rng.random((B, 1)) < 0.5)
    still = PlantState(s.q, s.qd * (rng.random((B, 1)) < 0.5), s.a)   # some arms in the goal
    vel = _hand_plain(P, still.q, still.qd)[1]
    dist2 = np.sum((pos - target) ** 2, axis=-1)
    speed2 = np.sum(vel ** 2, axis=-1)
    inside = (dist2 <= P.goal_radius ** 2) & (speed2 <= P.goal_speed ** 2)
    gap = (np.maximum(np.sqrt(dist2) - P.goal_radius, 0.0)
           + (P.goal_radius / P.goal_speed) * np.maximum(np.sqrt(speed2) - P.goal_speed, 0.0))
    done, g = goal_excess(P, still, target)
    assert inside.any() and not inside.all()
    np.testing.assert_array_equal(done, inside)
    np.testing.assert_array_equal(g, np.where(inside, 0.0, gap))
    for n in (1, 2, 7, B):
        np.testing.assert_array_equal(_squared_norms(u[:n]), np.sum(u[:n] * u[:n], axis=1))
    f = shipped.features
    want = np.empty((B, 6))
    want[:, 0:2] = (target - f.centre) / f.half
    want[:, 2:4] = (pos - f.centre) / f.half
    want[:, 4:6] = s.qd / f.settings.velocity_bound
    np.testing.assert_array_equal(f(s.q, s.qd, target), want)
    keep = rng.random(B) < 0.7
    for rows in (keep, np.flatnonzero(keep), slice(3, 9)):
        for a, b in zip(s.take(rows), (s.q[rows], s.qd[rows], s.a[rows])):
            np.testing.assert_array_equal(a, b)
