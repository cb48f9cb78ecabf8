"""The old place of reach_cli.dagger (DAgger: the planner labels the states the learned policy
visits), kept so that existing imports go on working.

DAgger spans the planner and the learner, so it lives above both cores; every attribute here is
reach_cli.dagger's own object, and new code imports reach_cli.dagger.
"""

import reach_cli.dagger as _moved


def __getattr__(name):
    return getattr(_moved, name)


def __dir__():
    return dir(_moved)
