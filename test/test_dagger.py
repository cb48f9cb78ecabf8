"""DAgger: a round adds exactly the visited states with the planner's labels; the demonstrations stay
in the aggregate; on a small case success does not fall after a round."""

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout
from arm_sim.parallel import SerialExecutor
from reach_cli.dagger import dagger_round, select_states
from xcsf_policy.policy import samples_from_episodes, train_policy
from xcsf_policy.xcsf import XCSFParams

P = ArmParams()


@pytest.fixture(scope="module")
def small_case():
    from nops_planner.nops import NOPSPlanner
    targets = np.array([[0.22, 0.50], [0.26, 0.45]])
    planner = NOPSPlanner(P)
    from nops_planner.demos import episode_from_nops
    demos = [episode_from_nops(P, planner.run(t), i + 1) for i, t in enumerate(targets)]
    policy = train_policy(P, demos, iterations=20000, rng=np.random.default_rng(0),
                          xcsf_params=XCSFParams(max_population=120))
    return targets, demos, policy


def test_select_states_keeps_the_failed_final_approach():
    rng = np.random.default_rng(0)
    picks = select_states(np.array([40, 50]), np.array([True, False]), approach=10, stride=8, max_states=1000,
                          rng=rng)
    assert list(picks[0]) == [0, 8, 16, 24, 32]
    assert set(range(40, 50)) <= set(picks[1]) and 0 in picks[1]
    around = select_states(np.array([200]), np.array([False]), approach=10, stride=1000, max_states=1000,
                           rng=rng, closest=np.array([60]))
    assert list(around[0]) == [0] + list(range(55, 65))
    thin = select_states(np.array([200, 200]), np.array([False, False]), 30, 1, 50, rng)
    assert sum(len(p) for p in thin) == 50


def test_a_round_adds_exactly_the_visited_states_with_planner_labels(small_case):
    from nops_planner.nops import relabel
    targets, demos, policy = small_case
    episodes, stats = dagger_round(policy, targets, np.random.default_rng(1), SerialExecutor(), max_states=6,
                                   approach=3, stride=1000)
    assert sum(len(e.q) for e in episodes) == stats["planner_calls"] <= 6
    # The states are those the policy visited, in its own rollout.
    res = rollout(P, policy, targets, record=True)
    for e in episodes:
        b = int(np.flatnonzero(np.all(targets == e.target, axis=1))[0])
        steps = e.info["steps"]
        np.testing.assert_array_equal(e.q, res.trajectories.q[b, steps])
        np.testing.assert_array_equal(e.qd, res.trajectories.qd[b, steps])
        # ... and the labels are the planner's commands at those states.
        x = np.concatenate([e.q, e.qd], axis=1)
        np.testing.assert_allclose(e.labels, relabel(P, x, np.repeat(e.target[None], len(x), axis=0)), atol=1e-9)
        assert e.labeller == "nops"


def test_relabelled_episodes_round_trip_through_bags_and_keep_the_demos(tmp_path, small_case):
    targets, demos, policy = small_case
    episodes, _ = dagger_round(policy, targets, np.random.default_rng(2), SerialExecutor(), max_states=4,
                               approach=2, stride=1000)
    for e in episodes:
        bags.write_episode(tmp_path / f"r{e.episode_id}", P, e)
    back = bags.read_episodes(tmp_path)
    assert sum(len(e.labels) for e in back) == sum(len(e.labels) for e in episodes)
    X_demo, _ = samples_from_episodes(P, policy.settings, demos)
    X_all, Y_all = samples_from_episodes(P, policy.settings, demos + back)
    assert X_all.shape[0] == X_demo.shape[0] + sum(len(e.labels) for e in episodes)
    np.testing.assert_array_equal(X_all[:X_demo.shape[0]], X_demo)
    np.testing.assert_array_equal(Y_all[X_demo.shape[0]:], np.concatenate([e.labels for e in back]))


@pytest.mark.slow
def test_success_does_not_fall_after_a_round(small_case):
    targets, demos, policy = small_case
    pol = policy.copy()
    before = rollout(P, pol, targets)
    episodes, _ = dagger_round(pol, targets, np.random.default_rng(3), SerialExecutor(), max_states=20)
    X, Y = samples_from_episodes(P, pol.settings, list(demos) + episodes)
    pol.model.fit(X, Y, 20000, rng=np.random.default_rng(4))
    after = rollout(P, pol, targets)
    assert after.reached.sum() >= before.reached.sum()


def test_run_dagger_reports_every_round_and_keeps_the_best(small_case, tmp_path):
    from reach_cli.dagger import run_dagger
    targets, demos, _ = small_case
    out = run_dagger(P, demos, rounds=1, iterations=5000, iterations_per_round=5000, seed=1, jobs=1,
                     relabel_out=str(tmp_path / "relabel"), max_states=4, show=False)
    assert [r["round"] for r in out.rounds] == [0, 1]
    assert out.rounds[0]["planner_calls"] == 0 and 0 < out.rounds[1]["planner_calls"] <= 4
    keys = [(r["success_L"], -r["J_mean_L"]) for r in out.rounds]
    assert out.policy.provenance["dagger_best_round"] == keys.index(max(keys))
    assert len(bags.read_episodes(tmp_path / "relabel")) == len(out.labelled_episodes)


def test_workspace_dagger_labels_fresh_uniform_targets_and_retrains_from_scratch(small_case, tmp_path):
    """run_workspace_dagger: round r labels states on fresh uniform targets (never T), writes them as
    bags, retrains the recipe from scratch on the aggregate (the same policy as train_policy on
    those episodes and seed), and keeps the round best on V."""
    from reach_cli.dagger import run_workspace_dagger, validation_targets
    _, demos, _ = small_case
    small = dict(iterations=2000, condense=500, members=2, xcsf_params=XCSFParams(max_population=60))
    seen = {}
    out = run_workspace_dagger(P, demos, rounds=1, targets_per_round=3, seed=2, jobs=1, max_states=5,
                               relabel_out=str(tmp_path / "ws"), show=False,
                               on_round=lambda row, pol: seen.setdefault(row["round"], pol), **small)
    assert [r["round"] for r in out.rounds] == [0, 1]
    assert out.rounds[0]["planner_calls"] == 0 and 0 < out.rounds[1]["planner_calls"] <= 5
    labelled = out.labelled_episodes
    assert labelled and all(e.labels is not None and e.labels.shape == (e.q.shape[0], 6) for e in labelled)
    T = make_target_sets(P)["T"]
    assert all(np.abs(T - e.target).max(axis=1).min() > 0 for e in labelled)
    assert len(bags.read_episodes(tmp_path / "ws" / "round_01")) == len(labelled)
    best = out.policy.provenance["workspace_dagger_best_round"]
    keys = [(r["success_V"], -r["J_mean_V"]) for r in out.rounds]
    assert best == keys.index(max(keys))
    again = train_policy(P, demos + labelled, "workspace", rng=np.random.default_rng(2), **small)
    np.testing.assert_array_equal(seen[1].get_param_vector(), again.get_param_vector())
    assert out.policy is seen[best]
    assert validation_targets(P).shape == (60, 2)
