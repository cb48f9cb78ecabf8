# The nops_planner node's parameters a user is most likely to change, at their defaults
# (test/test_parameters.py checks they still are):
#   ros2 run adaptive_reach nops_planner --ros-args --params-file config/nops_planner.yaml
# nops.* and deadline can also be set while it runs, from the next episode on:
#   ros2 param set /nops_planner nops.replan_every 2
# mode and goal_topic only here or with -p at start. Every nops.* setting, with its bounds:
# `ros2 param describe /nops_planner nops.<name>` or nops_planner/settings.py.
nops_planner:
  ros__parameters:
    mode: lockstep              # lockstep | realtime (answer within deadline, else the last plan's command)
    deadline: 0.008             # realtime: s a re-plan may take before the fallback command is sent
    goal_topic: false           # also take targets from /goal
    nops.backend: compiled      # compiled (numba) | numpy (the reference)
    nops.replan_every: 1        # re-plan every N control steps
    nops.replan_iterations: 3   # iLQR iterations per stage when re-planning warm
    nops.t_min: 0.15            # shortest movement duration searched, s
    nops.t_max: 2.0             # longest movement duration searched, s
