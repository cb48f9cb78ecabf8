"""Demonstrations: one closed-loop NOPS episode per target, in parallel, written as episode bags.

Each work item carries its own target, index and settings (the planner is deterministic), so the bags
do not depend on the executor or the number of workers.  Bags go to <out>/demo_<index>_x.._y.. in the
arm_sim episode format; targets whose complete bag is already there are skipped (resumable).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from arm_sim import ArmParams, bags, parallel
from arm_sim.plant import PlantState, hand_velocity
from arm_sim.task import in_goal

from . import arm_model
from .nops import NOPSPlanner, NOPSResult
from .settings import NOPSSettings

DEMO_PREFIX = "demo"


@dataclass(frozen=True)
class DemoItem:
    """One unit of work: plan the episode to target (its index fixes the bag name and episode id)."""

    index: int
    target: tuple
    params: dict
    settings: dict


def episode_from_nops(p: ArmParams, res: NOPSResult, episode_id: int, controller: str = "nops",
                      info: Optional[dict] = None) -> bags.Episode:
    """An arm_sim Episode from a closed-loop NOPS result."""
    X = np.asarray(res.states)
    state = arm_model.unpack_state(p, X)
    q, qd = state.q, state.qd
    if p.muscle_law == "linear":
        a = np.vstack([np.zeros((1, 6)), res.commands])     # the linear law's activation is the command
    else:
        a = state.a
    k = res.commands.shape[0]
    goal = bool(in_goal(p, PlantState(q[-1:], qd[-1:], a[-1:]), np.asarray(res.target)[None, :])[0])
    summary = bags.EpisodeSummary(
        target=np.asarray(res.target), cost=float(res.J), effort=float(res.effort),
        duration=float(res.duration), reached=bool(res.reached), steps=k,
        final_distance=float(np.linalg.norm(res.hand[-1] - res.target)), controller=controller,
        episode_id=int(episode_id), outcome="reached" if (res.reached and goal) else "timeout")
    return bags.Episode(episode_id=int(episode_id), target=np.asarray(res.target), controller=controller,
                        policy_version=0, t=np.arange(k + 1) * p.dt_control, q=q, qd=qd, a=a,
                        hand=np.asarray(res.hand), hand_velocity=hand_velocity(p, q, qd),
                        u=np.asarray(res.commands), result=summary, info=dict(info or {}))


def run_item(item: DemoItem) -> tuple[int, NOPSResult]:
    """Worker: plan one closed-loop episode (runs in any executor's worker)."""
    p = ArmParams.from_dict(item.params)
    planner = NOPSPlanner(p, NOPSSettings.from_dict(item.settings))
    return item.index, planner.run(np.asarray(item.target, dtype=float))


def bag_path(out: Path, index: int, target) -> Path:
    return Path(out) / bags.episode_dirname(DEMO_PREFIX, index, target)


def existing_complete(out: Path, index: int, target) -> bool:
    path = bag_path(out, index, target)
    if not path.exists():
        return False
    try:
        eps = bags.read_episodes(path)
    except (bags.BagError, OSError):
        return False
    return len(eps) == 1 and eps[0].complete


TIMING_FILE = "planning_times.json"


def _record_timing(out: Path, results: dict) -> None:
    """Planning wall times go beside the bags, not in them, so the bags stay bit-identical."""
    import json
    path = out / TIMING_FILE
    data = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
    for index, r in results.items():
        data[str(index)] = r["solve_time_s"]
    path.write_text(json.dumps(dict(sorted(data.items(), key=lambda kv: int(kv[0]))), indent=1) + "\n",
                    encoding="utf-8")


def planning_times(out: str | Path) -> dict:
    """{episode index: planning seconds} recorded by generate_demos (empty if none)."""
    import json
    path = Path(out) / TIMING_FILE
    if not path.exists():
        return {}
    return {int(k): float(v) for k, v in json.loads(path.read_text(encoding="utf-8")).items()}


def generate_demos(p: ArmParams, targets: np.ndarray, out: str | Path, jobs: int = 1,
                   scheduler: Optional[str] = None, settings: Optional[NOPSSettings] = None,
                   show: bool = True, first_index: int = 1) -> dict:
    """Plan and record one episode per target; returns a summary (done, skipped, per-target J)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = settings or NOPSSettings()
    items, skipped = [], []
    for i, t in enumerate(np.asarray(targets, dtype=float).reshape(-1, 2)):
        index = first_index + i
        if existing_complete(out, index, t):
            skipped.append(index)
            continue
        path = bag_path(out, index, t)
        if path.exists():     # a cut or broken earlier attempt: plan it again
            import shutil
            shutil.rmtree(path)
        items.append(DemoItem(index, (float(t[0]), float(t[1])), p.to_dict(), settings.to_dict()))
    results: dict[int, dict] = {}

    def write(_, res):
        index, nres = res
        ep = episode_from_nops(p, nres, index, info={"planner_settings": settings.to_dict(),
                                                     "generator": "adaptive-reach demos"})
        bags.write_episode(bag_path(out, index, nres.target), p, ep)
        results[index] = {"J": float(nres.J), "reached": bool(nres.reached), "duration": float(nres.duration),
                          "solve_time_s": float(nres.solve_time_s)}

    if items:
        executor = parallel.make_executor(jobs, scheduler)
        try:
            parallel.run_items(run_item, items, executor, f"NOPS demos ({len(items)} to plan)", on_result=write,
                               show=show)
        finally:
            executor.shutdown(wait=True)
            _record_timing(out, results)
    return {"out": str(out), "planned": sorted(results), "skipped": skipped, "results": results}
