# Source after env.sh to keep every DDS packet on this machine (tests, benchmarks, make demo):
# Fast DDS on SHM + UDPv4 bound to 127.0.0.1, ROS discovery limited to localhost, a domain of its own.
_ar_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
export FASTRTPS_DEFAULT_PROFILES_FILE="$_ar_root/config/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$_ar_root/config/fastdds_loopback.xml"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( ($$ % 100) + 110 ))}"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
unset _ar_root
