# Muscle excitations for the next control period (taken on /arm/command).
# Order: shoulder flexor, shoulder extensor, elbow flexor, elbow extensor, biarticular flexor,
# biarticular extensor.  Six values in [0, 1]; anything else is refused by the simulator.
std_msgs/Header header
float64[] excitation
string controller             # who produced it, e.g. "policy", "nops", "open_loop"
uint32 policy_version         # version of the policy that produced it (0 if none)
uint32 episode_id             # the episode it is meant for (0: whatever runs)
uint32 step                   # the state step it answers (lockstep bookkeeping)
