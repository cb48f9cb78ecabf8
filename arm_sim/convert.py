"""The old name of reach_ros.convert (the ROS layer's QoS profiles, parameters from dataclasses,
message conversions and node runner), kept so that existing imports go on working.

Every attribute is reach_ros.convert's own object; new code imports reach_ros.convert.
"""

import reach_ros.convert as _moved


def __getattr__(name):
    return getattr(_moved, name)


def __dir__():
    return dir(_moved)
