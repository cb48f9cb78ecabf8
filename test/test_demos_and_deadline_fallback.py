"""Demonstration generation (deterministic, resumable, executor-independent) and the realtime planner's
deadline fallback."""

import time

import numpy as np
import pytest

from arm_sim import ArmParams, bags, start_state
from arm_sim.plant import control_step
from nops_planner.demos import generate_demos
from nops_planner.nops import NOPSPlanner
from nops_planner.realtime import DeadlinePlanner

P = ArmParams()
TARGETS = np.array([[0.22, 0.50], [0.27, 0.46]])   # short movements: quick to plan


@pytest.mark.slow
def test_demos_are_deterministic_resumable_and_independent_of_the_executor(tmp_path):
    one = generate_demos(P, TARGETS, tmp_path / "serial", jobs=1, show=False)
    assert one["planned"] == [1, 2] and not one["skipped"]
    generate_demos(P, TARGETS, tmp_path / "pool", jobs=2, show=False)
    dirs = lambda p: sorted(d for d in p.iterdir() if d.is_dir())  # noqa: E731
    assert len(dirs(tmp_path / "serial")) == 2
    for a, b in zip(dirs(tmp_path / "serial"), dirs(tmp_path / "pool")):
        assert a.name == b.name
        assert (a / f"{a.name}.mcap").read_bytes() == (b / f"{b.name}.mcap").read_bytes()
    again = generate_demos(P, TARGETS, tmp_path / "serial", jobs=1, show=False)
    assert again["planned"] == [] and again["skipped"] == [1, 2]
    # A cut bag is planned again.
    victim = dirs(tmp_path / "serial")[0]
    (victim / "metadata.yaml").unlink()
    data = (victim / f"{victim.name}.mcap").read_bytes()
    (victim / f"{victim.name}.mcap").write_bytes(data[: len(data) // 3])
    redo = generate_demos(P, TARGETS, tmp_path / "serial", jobs=1, show=False)
    assert redo["planned"] == [1]
    eps = bags.read_episodes(tmp_path / "serial")
    assert len(eps) == 2 and all(e.complete and e.result.reached and e.controller == "nops" for e in eps)
    assert eps[0].info["planner_settings"]["replan_every"] == 1
    from nops_planner.demos import planning_times
    assert set(planning_times(tmp_path / "serial")) == {1, 2}


class SlowReplans(NOPSPlanner):
    """A planner whose every command after the first takes 50 ms (the compiled re-plans can finish
    within a short deadline when the waiting thread is descheduled on a busy machine)."""

    def command(self, state):
        if self._episode.step >= 1:
            time.sleep(0.05)
        return super().command(state)


def test_deadline_planner_falls_back_to_the_last_plan_and_counts_misses():
    planner = SlowReplans(P)
    rt = DeadlinePlanner(planner, deadline=1e-4)        # no re-plan fits in 0.1 ms
    rt.reset(TARGETS[0])
    plan = rt.first_plan()
    assert plan is not None
    s = start_state(P, 1)
    u0 = rt.command(s, 0)              # the first plan is ready: its first command, in time
    np.testing.assert_allclose(u0, np.clip(plan.commands[0], 0, 1), atol=1e-9)
    s = control_step(P, s, u0[None, :])
    u1 = rt.command(s, 1)              # a re-plan is due and cannot make 0.1 ms
    from nops_planner import arm_model
    x = arm_model.pack_state(P, s)[0]
    np.testing.assert_allclose(u1, np.clip(plan.commands[1] + plan.gains[1] @ (x - plan.states[1]), 0, 1),
                               atol=1e-9)
    # Step 1 missed; step 0 (no re-plan, only the first plan's command) may miss 0.1 ms too when
    # the machine is busy.
    assert rt.misses in (1, 2) and rt.fresh + rt.misses == 2
    for k in range(2, 6):
        s = control_step(P, s, u1[None, :])
        u1 = rt.command(s, k)
    assert rt.misses >= 3
    rt.close()


def test_deadline_planner_with_time_to_spare_equals_the_lockstep_planner():
    ref = NOPSPlanner(P)
    ref.reset(TARGETS[1], start=start_state(P, 1))
    rt = DeadlinePlanner(NOPSPlanner(P), deadline=60.0)
    rt.reset(TARGETS[1])
    s = start_state(P, 1)
    for k in range(3):
        u = rt.command(s, k)
        np.testing.assert_allclose(u, ref.command(s), atol=1e-12)
        s = control_step(P, s, u[None, :])
    assert rt.misses == 0
    rt.close()
