# The xcsf_policy node's parameters a user is most likely to change, at their defaults
# (test/test_parameters.py checks they still are):
#   ros2 run adaptive_reach xcsf_policy --ros-args --params-file config/xcsf_policy.yaml
# policy_file defaults to the shipped policies/pi_workspace.npz (found from the working directory,
# else in the package's share folder); give another one with
#   -p policy_file:=/path/to/policy.npz
xcsf_policy:
  ros__parameters:
    save_dir: policies/versions # where save requests without a path go
    resume: false               # a restart: run the latest version saved in save_dir
