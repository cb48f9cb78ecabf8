# Outcome of one reaching episode (published on /arm/episode_result and stored in every bag).
geometry_msgs/Point target    # m
float64 cost                  # discounted return J (lower is better)
float64 effort                # undiscounted sum of |u|^2 dt
float64 duration              # s, until the goal set was entered (or the time limit)
bool reached
uint32 steps                  # control steps taken
float64 final_distance        # m, hand to target at the end
string controller
uint32 policy_version
uint32 episode_id
uint32 missed_deadlines       # realtime control: steps where a fresh command came too late
string bag_path               # where the episode was recorded ("" if not recorded)
string outcome                # "reached", "timeout", "cancelled", "preempted", "aborted"
