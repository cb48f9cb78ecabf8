"""Evaluating controllers on target sets: the policy (batched rollouts) and NOPS (parallel episodes)."""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from arm_sim import ArmParams, parallel, rollout
from arm_sim.plant import reachable


def workspace_grid(p: ArmParams, n: int = 25) -> np.ndarray:
    """Reachable targets on an n x n grid over the upper workspace (y > 0), shape (M, 2)."""
    xs = np.linspace(-0.65, 0.65, n)
    ys = np.linspace(0.0, 0.65, max(2, n // 2 + 1))[1:]
    g = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return g[reachable(p, g)]


def evaluate_policy(policy, targets: np.ndarray, record: bool = True) -> dict:
    """Per-target results of an XCSFPolicy (one batched rollout)."""
    p = policy.params
    t0 = time.perf_counter()
    res = rollout(p, policy, targets, record=record)
    wall = time.perf_counter() - t0
    out = _per_target(res, record)
    out["wall_time_s"] = wall
    out["time_per_trajectory_s"] = wall / len(targets)
    return out


def _per_target(res, record: bool) -> dict:
    rows = []
    for b in range(res.J.shape[0]):
        row = {"target": res.targets[b].tolist(), "J": float(res.J[b]), "reached": bool(res.reached[b]),
               "duration": float(res.duration[b]), "effort": float(res.effort[b]),
               "steps": int(res.steps[b]), "final_distance": float(res.final_distance[b])}
        if record:
            ep = res.trajectories.episode(b, int(res.steps[b]))
            row["commands"] = ep["u"].tolist()
            row["hand"] = ep["hand"].tolist()
        rows.append(row)
    return {"episodes": rows, **summarise(rows)}


def summarise(rows) -> dict:
    J = np.array([r["J"] for r in rows])
    ok = np.array([r["reached"] for r in rows])
    d = np.array([r["duration"] for r in rows])
    return {"J_mean": float(J.mean()), "J_std": float(J.std()), "success": float(ok.mean()),
            "duration_mean": float(d.mean()), "n": len(rows)}


def evaluate_nops(p: ArmParams, targets: np.ndarray, jobs: int = 1, scheduler: Optional[str] = None,
                  show: bool = True) -> dict:
    """Per-target closed-loop NOPS results, planned in parallel worker processes."""
    from nops_planner.demos import DemoItem, run_item
    from nops_planner.settings import NOPSSettings

    settings = NOPSSettings()
    items = [DemoItem(i, (float(t[0]), float(t[1])), p.to_dict(), settings.to_dict())
             for i, t in enumerate(np.asarray(targets).reshape(-1, 2))]
    executor = parallel.make_executor(jobs, scheduler)
    t0 = time.perf_counter()
    try:
        results = parallel.run_items(run_item, items, executor, f"NOPS on {len(items)} targets", show=show)
    finally:
        executor.shutdown(wait=True)
    wall = time.perf_counter() - t0
    rows = []
    for _, r in results:
        rows.append({"target": r.target.tolist(), "J": float(r.J), "reached": bool(r.reached),
                     "duration": float(r.duration), "effort": float(r.effort),
                     "steps": int(r.commands.shape[0]),
                     "final_distance": float(np.linalg.norm(r.hand[-1] - r.target)),
                     "solve_time_s": float(r.solve_time_s), "commands": r.commands.tolist(),
                     "hand": r.hand.tolist()})
    out = {"episodes": rows, **summarise(rows)}
    out["wall_time_s"] = wall
    out["time_per_trajectory_s"] = float(np.mean([r["solve_time_s"] for r in rows]))
    return out


def nops_from_demos(p: ArmParams, episodes, timings: Optional[dict] = None) -> dict:
    """NOPS results on the demos' targets read from their bags (no re-planning).

    timings: {episode id: planning seconds} (nops_planner.demos.planning_times of the bag folder),
    used where an episode's info does not carry its solve time."""
    rows = []
    timings = timings or {}
    for e in episodes:
        r = e.result
        solve = e.info.get("solve_time_s", timings.get(int(e.episode_id), float("nan")))
        rows.append({"target": e.target.tolist(), "J": float(r.cost), "reached": bool(r.reached),
                     "duration": float(r.duration), "effort": float(r.effort), "steps": int(r.steps),
                     "final_distance": float(r.final_distance),
                     "solve_time_s": float(solve),
                     "commands": e.u.tolist(), "hand": e.hand.tolist()})
    out = {"episodes": rows, **summarise(rows)}
    times = np.array([r["solve_time_s"] for r in rows], dtype=float)
    out["time_per_trajectory_s"] = float(times[np.isfinite(times)].mean()) if np.isfinite(times).any() else float("nan")
    out["timed_trajectories"] = int(np.isfinite(times).sum())
    return out
