"""The tuner node over DDS on loopback: Adapt on B improves its J, the accepted version is saved and
the policy node reports it; a corrupt policy file is refused at start."""

import numpy as np
import pytest

from arm_sim import make_target_sets
from helpers import ROOT, Spinner, make_sim, needs_ros

pytestmark = [needs_ros, pytest.mark.ros]
POLICY = ROOT / "policies" / "pi0.npz"


@pytest.mark.slow
def test_adapt_on_B_improves_and_the_policy_node_reports_the_new_version(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from ceps_tuner.cem import CEMSettings
    from ceps_tuner.node import CEPSTunerNode
    from reach_cli.ros_client import RosClient
    from xcsf_policy.node import XCSFPolicyNode
    from xcsf_policy.policy import XCSFPolicy

    sim = make_sim(tmp_path, mode="lockstep", idle_rate=10.0)
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY))])
    tuner = CEPSTunerNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                               Parameter("online", value=False),
                                               # pi0 on B in 8 iterations: protected LCEPS, sigma2_0 0.01,
                                               # the paper's cost and elites (the node's defaults are tuned
                                               # for the default policy, whose search starts at a target
                                               # it misses, not for pi0's 8-iteration budget)
                                               Parameter("cem.sigma2_init", value=0.01),
                                               Parameter("goal_weight", value=0.0),
                                               Parameter("cem.elite_fraction", value=CEMSettings().elite_fraction),
                                               Parameter("cem.sigma2_noise", value=CEMSettings().sigma2_noise),
                                               Parameter("save_dir", value=str(tmp_path / "versions"))])
    spin = Spinner(sim, pol, tuner)
    client = RosClient("test_tuner_client")
    try:
        assert client.wait_for_simulator(10.0)
        B = make_target_sets()["B"]
        v0 = pol.runtime.version
        ok, before = client.reach(B, controller="policy")
        assert ok
        feedback = []
        ok, res = client.adapt(B, iterations=8, method="lceps", feedback=lambda fb: feedback.append(fb.feedback))
        assert ok and res.success, res.message
        assert res.cost_after < res.cost_before
        assert res.accepted, res.message
        assert res.cost_checked == pytest.approx(res.cost_after, abs=1e-9)   # lockstep: model == real
        assert res.policy_version == v0 + 1
        assert len(feedback) >= 1
        assert client.wait(lambda: pol.runtime.version == v0 + 1 or None, 10.0)
        saved = XCSFPolicy.load(tmp_path / "versions" / f"policy_v{v0 + 1:04d}.npz")
        assert saved.version == v0 + 1
        ok, after = client.reach(B, controller="policy")
        assert ok and after.result.policy_version == v0 + 1
        assert after.result.cost == pytest.approx(res.cost_after, abs=1e-9)
        assert after.result.cost < before.result.cost
        np.testing.assert_array_equal(saved.get_param_vector(), pol.runtime.policy.get_param_vector())
    finally:
        client.close()
        spin.stop()
        sim.shutdown()
        for n in (sim, pol, tuner):
            n.destroy_node()


def test_the_node_defaults_are_tune_s_default_profile_with_fewer_iterations(ros_context, tmp_path):
    """The online tuner's parameters default to the measured best (TUNE_PROFILES["default"]): not the
    paper's cost, with which a goal the policy misses is 'solved' by not moving (J 0)."""
    from rclpy.parameter import Parameter
    from ceps_tuner.node import CEPSTunerNode, ONLINE_ITERATIONS
    from ceps_tuner.tuning import TUNE_PROFILES
    prof = TUNE_PROFILES["default"]
    tuner = CEPSTunerNode(parameter_overrides=[Parameter("online", value=False),
                                               Parameter("save_dir", value=str(tmp_path / "v"))])
    try:
        value = lambda name: tuner.get_parameter(name).value  # noqa: E731
        assert value("weighting") == prof.weighting and value("goal_weight") == prof.goal_weight > 0
        assert value("iterations") == ONLINE_ITERATIONS < prof.iterations
        for name in ("n_samples", "elite_fraction", "sigma2_init", "sigma2_noise"):
            assert value(f"cem.{name}") == getattr(prof.cem, name), name
        assert tuner.adapter.cem == prof.cem
    finally:
        tuner.destroy_node()


def test_corrupt_policy_file_refused_at_start(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from xcsf_policy.node import XCSFPolicyNode
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(SystemExit, match="cannot start"):
        XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(bad))])
