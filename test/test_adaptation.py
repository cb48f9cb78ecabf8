"""reach_cli.adaptation: the adapter is an ordinary theta, the model-based start, the search, the
model-based loop (identify, search on the model, confirm on the real arm) and the command, at small
budgets."""

import json

import numpy as np
import pytest

from arm_sim import ArmParams, make_target_sets, rollout
from arm_sim.perturbation import PlantChange
from reach_cli import adaptation as ad
from ceps_tuner.cem import CEMSettings


@pytest.fixture(scope="module")
def policy():
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.policy import XCSFPolicy
    return XCSFPolicy.load(DEFAULT_POLICY)


L = make_target_sets(ArmParams())["L"]
SMALL = CEMSettings(n_samples=6, elite_fraction=0.34, sigma2_init=3e-4, sigma2_noise=1e-7)


def test_the_adapter_is_exactly_a_new_theta_of_the_same_population(policy):
    rng = np.random.default_rng(0)
    phi = rng.normal(0, 0.03, ad.N_PHI)
    theta = ad.adapted_theta(policy, phi)
    p = ArmParams()
    one = np.zeros(10, dtype=np.int64)
    r1 = rollout(p, ad.adapter_policy(policy, phi[None], one), L[:10], record=True)
    r2 = rollout(p, policy.with_samples(theta[None], one), L[:10], record=True)
    np.testing.assert_allclose(r1.J, r2.J, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(r1.steps, r2.steps)
    # The identity adapter is the policy itself
    np.testing.assert_allclose(ad.adapted_theta(policy, np.zeros(ad.N_PHI)), policy.get_param_vector())
    with pytest.raises(ValueError, match="78"):
        ad.unpack(np.zeros(5))


@pytest.mark.slow
def test_the_model_based_start_undoes_a_weak_muscle_and_extra_damping(policy):
    p = ArmParams()
    for change in (PlantChange(force_scale=(0.5, 1, 1, 1, 1, 1)), PlantChange(damping_scale=2.0)):
        true = change.apply(p)
        start = ad.model_based_start(policy, p, change)
        one = np.zeros(len(L), dtype=np.int64)
        plain = rollout(true, policy, L).J.mean()
        started = rollout(true, ad.adapter_policy(policy, start[None], one), L).J.mean()
        nominal = rollout(p, policy, L).J.mean()
        assert started < plain                       # better than not adapting
        assert started < nominal + 0.1 * abs(nominal)   # within 10 % of the unchanged arm's cost


@pytest.mark.slow
def test_search_improves_its_cost_and_counts_episodes(policy):
    true = PlantChange(payload_kg=0.5).apply(ArmParams())
    arm = ad.RealArm(policy, true)
    cem = CEMSettings(n_samples=8, elite_fraction=0.25, sigma2_init=3e-4, sigma2_noise=1e-7)
    phi, cost, records = ad.search(arm, L[:5], np.random.default_rng(0), 3, cem=cem)
    start = float(ad.Arm(policy, true).costs(np.zeros(ad.N_PHI), L[:5])[0])
    assert cost <= start
    assert arm.episodes == 5 * (1 + 3 * (8 + 1)) and records[-1].episodes == arm.episodes


@pytest.mark.slow
def test_model_based_adaptation_identifies_confirms_and_stays_in_budget(policy):
    change = PlantChange(force_scale=(0.5, 1, 1, 1, 1, 1))
    true = change.apply(ArmParams())
    real = ad.RealArm(policy, true)
    res = ad.adapt_model_based(policy, real, L[:20], np.random.default_rng(0), iterations=1,
                               identify_episodes=10, budget=50, cem=SMALL)
    assert res.identification is not None
    np.testing.assert_allclose(res.identification.theta, change.vector(), atol=1e-6)
    assert res.accepted and res.real_episodes == 20 and res.real_episodes <= 50
    c = res.confirmations[-1]
    assert c["accepted"] and c["real_success"] >= 0.95 and c["real_J"] < c["before_J"]
    # The model's prediction of the check episodes is the real arm's (the identification is exact)
    assert c["predicted_J"] == pytest.approx(c["real_J"], abs=1e-9)
    after = ad.evaluate_theta_on(policy, true, res.theta, L)
    before = ad.evaluate_theta_on(policy, true, policy.get_param_vector(), L)
    assert after["J_mean"] < before["J_mean"] and after["success"] >= 0.95


def test_a_budget_too_small_accepts_nothing(policy):
    true = PlantChange(payload_kg=0.5).apply(ArmParams())
    res = ad.adapt_model_based(policy, ad.RealArm(policy, true), L[:10], np.random.default_rng(0),
                               iterations=1, identify_episodes=10, budget=15, cem=SMALL)
    assert not res.accepted and "budget" in res.reason and res.real_episodes == 10
    np.testing.assert_array_equal(res.theta, policy.get_param_vector())


@pytest.mark.slow
def test_a_candidate_the_real_arm_rejects_is_not_accepted(policy):
    """Only real episodes accept a version: with a check no candidate can pass, each candidate costs its
    check episodes, its episodes join the identification data, and nothing is accepted."""
    change = PlantChange(force_scale=(0.5, 1, 1, 1, 1, 1))
    real = ad.RealArm(policy, change.apply(ArmParams()))
    res = ad.adapt_model_based(policy, real, L[:10], np.random.default_rng(0), iterations=1, max_candidates=2,
                               min_success=1.01, cem=SMALL)        # an impossible check: every candidate fails
    assert not res.accepted and len(res.confirmations) == 2
    assert res.real_episodes == 10 + 2 * 10


@pytest.mark.slow
def test_the_command_writes_its_figures(tmp_path, capsys):
    from reach_cli.main import main
    out = tmp_path / "a.json"
    assert main(["adapt", "--change", "damping=2", "--iterations", "1", "--model-free-iterations", "1", "--samples", "4",
                 "--no-nops", "--json", str(out), "--plot", str(tmp_path / "a.png"),
                 "--out", str(tmp_path / "pi.npz")]) == 0
    d = json.loads(out.read_text())
    assert d["model_based"]["real_episodes"] <= 50
    assert d["after_adaptation"]["success"] >= 0.95
    assert d["model_free"]["real_episodes"] > d["model_based"]["real_episodes"]
    assert (tmp_path / "a.png").stat().st_size > 0 and (tmp_path / "pi.npz").exists()
    assert main(["adapt", "--change", "payload=-1"]) == 1
    assert "payload_kg" in capsys.readouterr().err
