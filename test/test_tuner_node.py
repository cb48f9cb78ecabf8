"""The tuner node over DDS on loopback: Adapt on B improves its J, the accepted version is saved and
the policy node reports it; a corrupt policy file is refused at start."""

import numpy as np
import pytest

from arm_sim import make_target_sets
from helpers import ROOT, Spinner, make_sim, needs_ros

pytestmark = [needs_ros, pytest.mark.ros]
POLICY = ROOT / "policies" / "pi0.npz"


def test_adapt_on_B_improves_and_the_policy_node_reports_the_new_version(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from ceps_tuner.node import CEPSTunerNode
    from reach_cli.ros_client import RosClient
    from xcsf_policy.node import XCSFPolicyNode
    from xcsf_policy.policy import XCSFPolicy

    sim = make_sim(tmp_path, mode="lockstep", idle_rate=10.0)
    pol = XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY))])
    tuner = CEPSTunerNode(parameter_overrides=[Parameter("policy_file", value=str(POLICY)),
                                               Parameter("online", value=False),
                                               # the node's default weighting (protected) at bringup's
                                               # sigma2_0 (the paper's 0.1 with the paper's mask makes the
                                               # policy worse in 8 iterations: see README)
                                               Parameter("cem.sigma2_init", value=0.01),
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


def test_corrupt_policy_file_refused_at_start(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from xcsf_policy.node import XCSFPolicyNode
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(SystemExit, match="cannot start"):
        XCSFPolicyNode(parameter_overrides=[Parameter("policy_file", value=str(bad))])
