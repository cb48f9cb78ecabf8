"""NOPSSettings: every constant of the near-optimal planner, in one frozen dataclass.

Units: s for durations, rad and rad/s for joint quantities; cost weights are in units of the scaled
effort (the optimiser divides the discounted effort by an estimate of its size, so it is of order 1).
The fields double as ROS parameters (name, default, description, bounds in the metadata); ``to_dict``
and ``from_dict`` serialise them with a class and version key, and unknown keys raise.
"""

from __future__ import annotations

from dataclasses import dataclass

from arm_sim.settings import SettingsMixin, setting
from .ilqr import ILQRSettings

_ILQR_FIELDS = ("tol_rel", "tol_abs", "tol_grad", "reg_init", "reg_min", "reg_max", "reg_factor",
                "line_search", "armijo", "qp_max_iterations", "qp_tol", "al_penalty_init",
                "al_penalty_growth", "al_penalty_max", "al_shrink")


@dataclass(frozen=True)
class NOPSSettings(SettingsMixin):
    """Constants of the inner iLQR problem, of the duration search and of the closed loop."""

    # Inner problem: fixed duration, terminal constraint x_N = (q*, 0), joint-range penalty.
    terminal_q_scale: float = setting(1e-3, "unit of the terminal joint-angle residual (conditioning "
                                      "of the terminal constraint)", "rad", 1e-6, 0.1)
    terminal_qd_scale: float = setting(1e-2, "unit of the terminal joint-velocity residual", "rad/s",
                                       1e-6, 1.0)
    terminal_tol: float = setting(0.1, "terminal residual accepted, in those units: |q_N - q*| <= "
                                  "terminal_tol terminal_q_scale, |qd_N| <= terminal_tol "
                                  "terminal_qd_scale", "", 1e-8, 100.0)
    joint_margin: float = setting(0.02, "plans keep this far inside the joint stops (a start or target "
                                  "closer to a stop widens the allowed range to include it)",
                                  "rad", 0.0, 0.5)
    barrier_weight: float = setting(1e5, "weight of the quadratic penalty on leaving the allowed joint "
                                    "range, per rad^2 per step", "1/rad^2", 0.0, 1e12)
    backend: str = setting("compiled", "inner-solver implementation: 'compiled' (numba kernels, "
                           "linear muscle law with analytic derivatives; other cases use numpy) or "
                           "'numpy' (the reference implementation)", choices=("compiled", "numpy"))
    derivatives: str = setting("auto", "dynamics Jacobians: 'analytic' (linear law only), 'fd' "
                               "(batched central differences) or 'auto' (analytic when possible)",
                               choices=("auto", "analytic", "fd"))
    fd_eps: float = setting(1e-6, "finite-difference step for 'fd' derivatives", "", 1e-10, 1e-2)
    initial_command: float = setting(0.0, "cold-start command for every muscle and step (zero or "
                                     "tiny: larger values lead to co-contracting local optima)",
                                     "", 0.0, 1.0)
    # iLQR / augmented Lagrangian.
    max_iterations: int = setting(60, "iLQR iterations per augmented-Lagrangian stage, cold solves",
                                  "", 1, 100000)
    replan_iterations: int = setting(3, "iLQR iterations per stage when re-planning warm", "",
                                     1, 100000)
    al_max_outer: int = setting(10, "multiplier updates at most per solve", "", 1, 1000)
    max_total_iterations: int = setting(200, "iLQR iterations at most per cold solve over all its "
                                        "stages (checked between stages)", "", 1, 10 ** 6)
    tol_rel: float = setting(1e-6, "iLQR stops when the cost decrease < tol_rel |J| + tol_abs", "",
                             0.0, 1.0)
    tol_abs: float = setting(1e-9, "absolute cost-decrease tolerance (scaled effort units)", "",
                             0.0, 1.0)
    tol_grad: float = setting(1e-6, "iLQR gradient tolerance (relative feedforward size)", "", 0.0, 1.0)
    reg_init: float = setting(1e-2, "initial Levenberg-Marquardt regularisation", "", 0.0, 1e10)
    reg_min: float = setting(1e-6, "smallest nonzero regularisation", "", 0.0, 1e10)
    reg_max: float = setting(1e8, "regularisation at which iLQR gives up on a problem", "", 1e-6, 1e20)
    reg_factor: float = setting(1.6, "regularisation schedule factor", "", 1.01, 100.0)
    line_search: tuple = setting((1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.001),
                                 "line-search step sizes, evaluated together", "", 0.0, 1.0)
    armijo: float = setting(0.0, "accept a step whose actual/predicted reduction exceeds this", "",
                            0.0, 1.0)
    qp_max_iterations: int = setting(50, "box-QP projected-Newton iterations at most", "", 1, 1000)
    qp_tol: float = setting(1e-9, "box-QP relative gradient tolerance", "", 0.0, 1.0)
    al_penalty_init: float = setting(1e-5, "initial terminal penalty weight", "", 1e-12, 1e12)
    al_penalty_growth: float = setting(30.0, "terminal penalty growth factor", "", 1.0, 1e6)
    al_penalty_max: float = setting(1e6, "largest terminal penalty weight", "", 1e-12, 1e16)
    al_shrink: float = setting(0.25, "residual shrink expected per multiplier update before the "
                               "penalty grows", "", 0.0, 1.0)
    # Duration search.
    duration_objective: str = setting("episode", "task cost that picks the duration: 'episode' (the "
                                      "plan's cost as an episode, which ends on entry into G) or "
                                      "'plan' (reward paid at the plan's last step)",
                                      choices=("episode", "plan"))
    t_min: float = setting(0.15, "shortest movement duration searched (open-loop plan)", "s",
                           0.01, 100.0)
    t_max: float = setting(2.0, "longest movement duration searched", "s", 0.01, 100.0)
    duration_rtol: float = setting(0.02, "Brent tolerance on the duration, relative (on log T); the "
                                   "integer neighbours of the result are checked anyway", "",
                                   1e-6, 1.0)
    # Closed loop.
    replan_every: int = setting(1, "re-plan every this many control steps (feedback on the plan "
                                "in between)", "", 1, 10000)
    replan_max_outer: int = setting(2, "multiplier updates at most per re-plan", "", 1, 1000)
    replan_bracket: int = setting(1, "re-planning tries remaining step counts within this of the "
                                  "previous plan's (the bracket widens if the best is at its edge)",
                                  "", 0, 100)
    coast_check: bool = setting(True, "send zero commands when coasting one step lands in the goal "
                                "set (exactly optimal there)")
    research_when_unprofitable: bool = setting(True, "when a warm re-plan finds no plan with a "
                                               "negative task cost, search all durations again "
                                               "from the state before sending zero commands (a "
                                               "re-plan stopped after a few iterations can miss "
                                               "a plan that still pays); False: the original "
                                               "closed loop")
    zero_when_unprofitable: bool = setting(True, "send zero commands when no plan has a negative "
                                           "task cost (reaching would cost more effort than the "
                                           "reward; doing nothing costs 0)")

    def __post_init__(self):
        super().__post_init__()
        if self.t_min >= self.t_max:
            raise ValueError("NOPSSettings.t_min must be below t_max")
        if not self.line_search or max(self.line_search) <= 0.0:
            raise ValueError("NOPSSettings.line_search needs a positive step size")

    def ilqr_settings(self, warm: bool = False) -> ILQRSettings:
        """The iLQR solver settings (replan_iterations and replan_max_outer when warm)."""
        d = {name: getattr(self, name) for name in _ILQR_FIELDS}
        d["max_iterations"] = self.replan_iterations if warm else self.max_iterations
        d["al_max_outer"] = self.replan_max_outer if warm else self.al_max_outer
        d["constraint_tol"] = self.terminal_tol
        d["max_total_iterations"] = (self.replan_iterations * self.replan_max_outer if warm
                                     else self.max_total_iterations)
        return ILQRSettings(**d)
