# New weights for the XCSF policy (published on /policy/parameters, applied between control steps).
std_msgs/Header header
uint32 policy_version         # version these parameters become
uint32 base_version           # version they were computed from (a sparse update applies to it)
bool sparse                   # false: theta is the full vector; true: theta[indices] = values
float64[] theta
uint32[] indices
float64[] values
string source                 # who produced them, e.g. "lceps target (0.20, 0.50)"
