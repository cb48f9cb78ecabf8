"""xcsf_policy package: the XCSF learner, the reaching policy and its node."""

#: The policy the live system runs when none is given (relative to the repository or share folder):
#: the workspace policy, trained by `adaptive-reach train --profile workspace`
#: (docs/workspace_policy.md).
DEFAULT_POLICY = "policies/pi_workspace.npz"
