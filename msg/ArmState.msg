# State of the simulated planar arm after a control step (published on /arm/state).
# Angles in rad, velocities in rad/s, positions in m (shoulder at the origin, horizontal plane).
std_msgs/Header header
float64[2] q                  # joint angles: shoulder (from +x), elbow (relative, > 0 flexion)
float64[2] qd                 # joint velocities
float64[6] activation         # muscle activations (linear law: the command being applied)
geometry_msgs/Point hand      # hand position (z = 0)
geometry_msgs/Vector3 hand_velocity
geometry_msgs/Point target    # target of the running episode (NaN when no episode runs)
uint32 episode_id             # 0 when no episode runs
uint32 step                   # control steps since the episode started
bool in_goal                  # hand within the goal set of the target
