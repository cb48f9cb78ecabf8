"""The old name of reach_ros.ros_client (the command line's client node), kept so that existing
imports go on working.

Every attribute is reach_ros.ros_client's own object; new code imports reach_ros.ros_client.
"""

import reach_ros.ros_client as _moved


def __getattr__(name):
    return getattr(_moved, name)


def __dir__():
    return dir(_moved)
