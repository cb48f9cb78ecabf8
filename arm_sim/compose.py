"""The old name of reach_ros.compose (several nodes in one process), kept so that existing imports
and `python -m arm_sim.compose` go on working.

Every attribute is reach_ros.compose's own object; new code imports reach_ros.compose.
"""

import sys

import reach_ros.compose as _moved


def __getattr__(name):
    return getattr(_moved, name)


def __dir__():
    return dir(_moved)


if __name__ == "__main__":
    sys.exit(_moved.main())
