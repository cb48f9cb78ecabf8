# The arm_sim node's parameters a user is most likely to change, at their defaults
# (test/test_parameters.py checks they still are):
#   ros2 run adaptive_reach arm_sim --ros-args --params-file config/arm_sim.yaml
# The plant (plant.*) is read-only; arm/change changes the arm while it runs.
arm_sim:
  ros__parameters:
    mode: realtime              # realtime (wall clock) | lockstep (one control period per command)
    control_rate: 100.0         # realtime: control steps per second
    record: true                # record every episode to a bag
    bag_dir: bags/sim           # folder for episode bags
    idle_rate: 10.0             # state publications per second when no episode runs (0: none)
    markers: true               # RViz markers of the arm and the target
