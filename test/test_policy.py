"""The XCSF reaching policy: features, default action, parameter vector, files, runtime updates."""

import json
import math
import zipfile

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout, start_state, task
from xcsf_policy.policy import (Features, PolicyFileError, PolicySettings, XCSFPolicy, samples_from_episodes,
                                train_policy, workspace_box)
from xcsf_policy.runtime import PolicyRuntime
from xcsf_policy.xcsf import XCSFParams

P = ArmParams()


@pytest.fixture(scope="module")
def demo_episodes():
    rng = np.random.default_rng(3)
    sets = make_target_sets(P)
    res = rollout(P, task.open_loop_policy(rng.uniform(0, 0.05, size=(60, 6))), sets["L"][:6], record=True,
                  max_steps=60)
    return bags.episodes_from_rollout(P, res, "open_loop")


@pytest.fixture(scope="module")
def policy(demo_episodes):
    return train_policy(P, demo_episodes, iterations=4000, rng=np.random.default_rng(0),
                        xcsf_params=XCSFParams(max_population=60))


def test_features_normalise_by_the_workspace_and_velocity_bound():
    centre, half = workspace_box(P)
    assert np.all(half > 0.3)
    f = Features(P, PolicySettings(velocity_bound=10.0))
    s = start_state(P, 1)
    x = f(s.q, np.array([[5.0, -10.0]]), np.array([[0.0, 0.44]]))
    np.testing.assert_allclose(x[0, 2:4], (np.array(P.start_xy) - centre) / half, atol=1e-12)
    np.testing.assert_allclose(x[0, 0:2], (np.array([0.0, 0.44]) - centre) / half, atol=1e-12)
    np.testing.assert_allclose(x[0, 4:6], [0.5, -1.0], atol=1e-12)
    grid = make_target_sets(P)["T"]
    xt = f(np.zeros((len(grid), 2)), np.zeros((len(grid), 2)), grid)
    assert np.all(np.abs(xt[:, 0:2]) <= 1.0 + 1e-9)


@pytest.mark.parametrize("name", ["pi_dagger.npz", "pi_workspace.npz"])
def test_the_per_step_command_is_the_batched_policy_s(name):
    """XCSFPolicy.command (the node's per-step call: scalar features, XCSF.predict_one) gives act's
    command for each state, with absolute (pi_dagger) and relative (pi_workspace) inputs, and
    refuses a non-finite state as act does."""
    from pathlib import Path
    pol = XCSFPolicy.load(Path(__file__).resolve().parents[1] / "policies" / name)
    assert pol.settings.relative == (name == "pi_workspace.npz")
    rng = np.random.default_rng(9)
    n = 400
    q = start_state(P, n).q + rng.normal(0, 0.4, size=(n, 2))
    qd, t = rng.normal(0, 3.0, size=(n, 2)), make_target_sets(P)["T"][rng.integers(0, 25, n)]
    x = pol.features(q, qd, t)
    xs = np.array([pol.features.single(*q[i], *qd[i], *t[i]) for i in range(n)])
    np.testing.assert_array_max_ulp(xs, x, maxulp=2)
    from arm_sim import PlantState
    batch = pol.act(PlantState(q, qd, np.zeros((n, 6))), t)
    one = np.array([pol.command(q[i], qd[i], t[i]) for i in range(n)])
    np.testing.assert_allclose(one, batch, rtol=0, atol=1e-12)
    assert np.count_nonzero(np.any(batch > 0.0, axis=1)) > 20
    assert one.min() >= 0.0 and one.max() <= 1.0
    with pytest.raises(ValueError, match="finite"):
        pol.command(q[0], [math.nan, 0.0], t[0])


def test_relative_inputs_put_the_scaled_hand_to_target_error_first():
    centre, half = workspace_box(P)
    absolute = Features(P, PolicySettings(velocity_bound=10.0))
    relative = Features(P, PolicySettings(velocity_bound=10.0, inputs="relative", error_gain=4.0))
    rng = np.random.default_rng(2)
    q = start_state(P, 5).q + rng.normal(0, 0.2, size=(5, 2))
    qd, t = rng.normal(0, 2.0, size=(5, 2)), make_target_sets(P)["L"][:5]
    xa, xr = absolute(q, qd, t), relative(q, qd, t)
    np.testing.assert_array_equal(xr[:, 2:], xa[:, 2:])          # hand and velocities unchanged
    hand = xa[:, 2:4] * half + centre
    np.testing.assert_allclose(xr[:, 0:2], 4.0 * (t - hand) / half, atol=1e-12)
    # The hand at the target: zero error inputs wherever the target is.
    q_at = np.array([[0.3, 1.2], [0.9, 0.7]])
    from arm_sim import hand_position
    at = hand_position(P, q_at)
    np.testing.assert_allclose(relative(q_at, np.zeros((2, 2)), at)[:, 0:2], 0.0, atol=1e-12)


def test_input_settings_are_checked_and_kept_in_the_policy_file(tmp_path, demo_episodes):
    with pytest.raises(ValueError, match="inputs"):
        PolicySettings(inputs="polar")
    with pytest.raises(ValueError, match="error_gain"):
        PolicySettings(inputs="relative", error_gain=float("nan"))
    with pytest.raises(ValueError, match="velocity_bound"):
        PolicySettings(velocity_bound="10")
    st = PolicySettings(inputs="relative", error_gain=6.0)
    pol = train_policy(P, demo_episodes, iterations=3000, rng=np.random.default_rng(0), settings=st,
                       xcsf_params=XCSFParams(max_population=60))
    back = XCSFPolicy.load(pol.save(tmp_path / "rel.npz"))
    assert back.settings == st and back.settings.relative
    s = start_state(P, 1)
    t = make_target_sets(P)["L"][0]
    np.testing.assert_array_equal(back.command(s.q[0], s.qd[0], t), pol.command(s.q[0], s.qd[0], t))
    # A file written before the setting existed (no "inputs" key) reads as the paper's absolute inputs.
    old = PolicySettings.from_dict({"velocity_bound": 100.0, "workspace_margin": 0.0})
    assert old.inputs == "absolute" and not old.relative


def test_sampled_rollouts_of_a_relative_policy_match_its_own_rollouts(demo_episodes):
    """CEPS batches of a relative-input policy are matched row by row (its target inputs move)."""
    pol = train_policy(P, demo_episodes, iterations=4000, rng=np.random.default_rng(0),
                       settings=PolicySettings(inputs="relative"), xcsf_params=XCSFParams(max_population=60))
    targets = make_target_sets(P)["L"][:4]
    base = rollout(P, pol, targets)
    theta = pol.get_param_vector().copy()
    same = rollout(P, pol.with_samples(np.stack([theta, theta + 0.05]), np.zeros(4, dtype=np.int64)), targets)
    np.testing.assert_allclose(same.J, base.J, rtol=1e-12, atol=1e-15)
    other = rollout(P, pol.with_samples(np.stack([theta, theta + 0.05]), np.ones(4, dtype=np.int64)), targets)
    assert not np.allclose(other.J, base.J)


def test_samples_pair_each_state_with_its_command_or_label(demo_episodes):
    X, Y = samples_from_episodes(P, PolicySettings(), demo_episodes)
    assert X.shape == (sum(e.steps for e in demo_episodes), 6) and Y.shape == X.shape
    np.testing.assert_array_equal(Y[:demo_episodes[0].steps], demo_episodes[0].u)
    labelled = bags.Episode(**{**demo_episodes[0].__dict__, "labels": np.full_like(demo_episodes[0].u, 0.3)})
    _, Y2 = samples_from_episodes(P, PolicySettings(), [labelled])
    np.testing.assert_array_equal(Y2, 0.3)


def test_policy_acts_in_the_unit_box_with_a_zero_default_action(policy):
    s = start_state(P, 4)
    u = policy.act(s, np.tile([0.0, 0.44], (4, 1)))
    assert u.shape == (4, 6) and np.all((u >= 0) & (u <= 1))
    # Far outside anything seen in training nothing matches: the default action is zero.
    far = s._replace(qd=np.full((4, 2), 5000.0))
    np.testing.assert_array_equal(policy.act(far, np.tile([0.0, 0.44], (4, 1))), 0.0)


def test_save_load_round_trip_gives_identical_predictions(tmp_path, policy):
    path = policy.save(tmp_path / "p.npz")
    back = XCSFPolicy.load(path)
    s = start_state(P, 1)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = s.q + rng.normal(0, 0.1, size=(1, 2))
        qd = rng.normal(0, 1.0, size=(1, 2))
        t = np.array([0.0, 0.44]) + rng.normal(0, 0.05, 2)
        np.testing.assert_array_equal(back.command(q[0], qd[0], t), policy.command(q[0], qd[0], t))
    assert back.version == policy.version and back.provenance == policy.provenance
    assert back.params == P and back.n_params == policy.n_params
    with np.load(path, allow_pickle=False) as data:
        assert str(data["format"]) == "adaptive_reach.xcsf_policy"
        json.loads(str(data["meta"]))


def test_corrupt_foreign_and_newer_policy_files_refused(tmp_path, policy):
    with pytest.raises(PolicyFileError, match="no such"):
        XCSFPolicy.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(PolicyFileError, match="not a readable"):
        XCSFPolicy.load(junk)
    good = policy.save(tmp_path / "good.npz")
    data = bytearray(good.read_bytes())
    (tmp_path / "cut.npz").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(PolicyFileError):
        XCSFPolicy.load(tmp_path / "cut.npz")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, format=np.array("something.else"), x=np.zeros(3))
    with pytest.raises(PolicyFileError, match="not an adaptive_reach policy"):
        XCSFPolicy.load(foreign)
    arrays = policy.to_arrays()
    arrays["format_version"] = np.array(99)
    np.savez(tmp_path / "newer.npz", **arrays)
    with pytest.raises(PolicyFileError, match="newer"):
        XCSFPolicy.load(tmp_path / "newer.npz")
    arrays = policy.to_arrays()
    arrays["xcsf.weights"] = arrays["xcsf.weights"][:-1]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(PolicyFileError, match="invalid"):
        XCSFPolicy.load(tmp_path / "bad.npz")
    # Object arrays would need pickle: refused, never unpickled.
    with zipfile.ZipFile(tmp_path / "pickled.npz", "w") as z:
        import io
        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        z.writestr("format.npy", buf.getvalue())
    with pytest.raises(PolicyFileError):
        XCSFPolicy.load(tmp_path / "pickled.npz")


def test_atomic_save_leaves_no_partial_file(tmp_path, policy, monkeypatch):
    target = tmp_path / "pol.npz"
    policy.save(target)
    before = target.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        policy.save(target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["pol.npz"]


def test_param_vector_and_sampled_rollouts(policy):
    theta = policy.get_param_vector().copy()
    assert theta.shape == (policy.n_classifiers * 42,)
    targets = make_target_sets(P)["L"][:4]
    base = rollout(P, policy, targets)
    thetas = np.stack([theta, theta + 0.05])
    same = rollout(P, policy.with_samples(thetas, np.zeros(4, dtype=np.int64)), targets)
    np.testing.assert_allclose(same.J, base.J, rtol=1e-12, atol=1e-15)
    s = start_state(P, 1)
    idx = policy.matched_classifiers(s.q, s.qd, np.array([0.0, 0.44]))
    w = policy.param_weights(idx)
    assert w.sum() == 42 * len(idx)


def test_runtime_stages_and_applies_updates_atomically(policy):
    pol = policy.copy()
    rt = PolicyRuntime(pol)
    theta = pol.get_param_vector().copy()
    n = pol.n_params
    assert rt.stage(pol.version, pol.version, False, theta, [], [])[0] is False           # not newer
    assert "values" in rt.stage(5, pol.version, False, np.zeros(n - 1), [], [])[1]
    assert "NaN" in rt.stage(5, pol.version, False, np.full(n, np.nan), [], [])[1]
    assert "indices" in rt.stage(5, pol.version, True, [], np.array([n + 3]), np.array([1.0]))[1]
    assert "computed from" in rt.stage(5, pol.version + 7, True, [], np.array([0]), np.array([1.0]))[1]
    ok, _ = rt.stage(pol.version + 1, pol.version, True, [], np.array([0, 5]), np.array([0.7, -0.2]))
    assert ok
    np.testing.assert_array_equal(pol.get_param_vector(), theta)     # staged, not applied yet
    v0 = pol.version
    assert rt.apply_pending() and rt.version == v0 + 1 and not rt.apply_pending()
    new = pol.get_param_vector()
    assert new[0] == 0.7 and new[5] == -0.2
    np.testing.assert_array_equal(np.delete(new, [0, 5]), np.delete(theta, [0, 5]))


def test_the_workspace_recipe_is_deterministic_and_joins_its_condensed_members(demo_episodes):
    """train --profile workspace: its input map, members from their own seeds condensed and joined
    into one population; the same seed gives the same policy, another seed another one."""
    from xcsf_policy.policy import PROFILES, profile_settings
    from xcsf_policy.xcsf import XCSF
    small = dict(iterations=3000, condense=1500, xcsf_params=XCSFParams(max_population=60))
    runs = [train_policy(P, demo_episodes, "workspace", rng=np.random.default_rng(s), members=3, **small)
            for s in (5, 5, 6)]
    a, b, c = runs
    assert a.settings == profile_settings("workspace")
    assert a.settings.relative and a.settings.velocity_bound == PROFILES["workspace"]["settings"]["velocity_bound"]
    assert a.provenance["members"] == 3 and a.provenance["condense"] == 1500
    assert a.model.params.max_population == 180
    for key, value in a.model.to_dict().items():
        np.testing.assert_array_equal(value, b.model.to_dict()[key], err_msg=key)
    assert not np.array_equal(a.get_param_vector(), c.get_param_vector())
    # The members are the single-member trainings on the spawned streams, condensed.
    X, Y = samples_from_episodes(P, a.settings, demo_episodes)
    streams = np.random.default_rng(5).spawn(3)
    members = []
    for r in streams:
        m = XCSF(small["xcsf_params"], 6, 6, r)
        m.fit(X, Y, 3000, rng=r)
        m.condense(X, Y, 1500, rng=r)
        members.append(m)
    np.testing.assert_array_equal(a.get_param_vector(), XCSF.union(members).get_param_vector())
    np.testing.assert_array_equal(a.act(start_state(P, 6), make_target_sets(P)["L"][:6]),
                                  XCSFPolicy(XCSF.union(members), P, a.settings).act(
                                      start_state(P, 6), make_target_sets(P)["L"][:6]))


def test_the_default_policy_is_shipped_and_is_the_workspace_recipe():
    """xcsf_policy.DEFAULT_POLICY (the node's, bringup's, demo's and tune's default) is a shipped file
    trained by the workspace profile, and it reaches every L target in closed loop."""
    from pathlib import Path
    from xcsf_policy import DEFAULT_POLICY
    root = Path(__file__).resolve().parent.parent
    pol = XCSFPolicy.load(root / DEFAULT_POLICY)
    assert pol.provenance["profile"] == "workspace" and pol.settings.relative
    res = rollout(pol.params, pol, make_target_sets(pol.params)["L"])
    assert res.reached.all()
