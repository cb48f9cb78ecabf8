"""PNG figures: performance maps over the workspace (the paper's Fig. 3/6), paths and speed profiles.  matplotlib with the Agg backend (no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(plt, fig, path) -> Path:
    """Lay out, write the PNG (making its folder) and close the figure."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def performance_map(p, targets: np.ndarray, values: np.ndarray, path, title: str,
                    learning: Optional[np.ndarray] = None, relative: bool = False,
                    label: str = "J (lower is better)") -> Path:
    """Values at targets interpolated over the workspace; learning targets white circles, start a star."""
    from scipy.interpolate import griddata
    from arm_sim.plant import reachable

    plt = _plt()
    targets = np.asarray(targets, dtype=float)
    values = np.asarray(values, dtype=float)
    xs = np.linspace(-0.65, 0.65, 261)
    ys = np.linspace(-0.05, 0.65, 141)
    gx, gy = np.meshgrid(xs, ys)
    grid = griddata(targets, values, (gx, gy), method="linear")
    mask = ~reachable(p, np.stack([gx, gy], axis=-1).reshape(-1, 2)).reshape(gx.shape)
    grid = np.ma.array(grid, mask=mask | ~np.isfinite(grid))
    fig, ax = plt.subplots(figsize=(7.5, 4.6), dpi=110)
    if relative:
        lim = float(np.nanmax(np.abs(values))) or 1e-9
        im = ax.pcolormesh(gx, gy, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="auto")
    else:
        im = ax.pcolormesh(gx, gy, grid, cmap="viridis", shading="auto")
    fig.colorbar(im, ax=ax, label=label)
    ax.scatter(targets[:, 0], targets[:, 1], s=4, c="k", alpha=0.3)
    if learning is not None:
        ax.scatter(learning[:, 0], learning[:, 1], s=28, facecolors="none", edgecolors="white", linewidths=1.2,
                   label="learning targets L")
    ax.plot([p.start_xy[0]], [p.start_xy[1]], marker="*", ms=16, color="gold", mec="k", label="start")
    ax.plot([0], [0], marker="o", color="k", ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="lower left", fontsize=8)
    return _save(plt, fig, path)


def paths_and_speeds(p, runs: Sequence[tuple[str, list]], path, title: str) -> Path:
    """Hand paths (left) and hand speed profiles (right) for a few targets, one style per controller.

    runs: [(controller name, [episode dicts with 'hand' (K+1, 2) and 'target'])].
    """
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.3), dpi=110)
    styles = ["-", "--", ":", "-."]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for s, (name, eps) in enumerate(runs):
        for i, e in enumerate(eps):
            h = np.asarray(e["hand"], dtype=float)
            c = colors[i % len(colors)]
            a1.plot(h[:, 0], h[:, 1], styles[s % 4], color=c, lw=1.4, label=name if i == 0 else None)
            a1.plot(*e["target"], "o", color=c, ms=5)
            v = np.linalg.norm(np.diff(h, axis=0), axis=1) / p.dt_control
            a2.plot(np.arange(1, len(h)) * p.dt_control, v, styles[s % 4], color=c, lw=1.2,
                    label=name if i == 0 else None)
    a1.plot([p.start_xy[0]], [p.start_xy[1]], "*", ms=14, color="gold", mec="k")
    a1.set_aspect("equal")
    a1.set_xlabel("x (m)")
    a1.set_ylabel("y (m)")
    a1.set_title("hand paths")
    a1.legend(fontsize=8)
    a2.set_xlabel("time (s)")
    a2.set_ylabel("hand speed (m/s)")
    a2.set_title("speed profiles")
    a2.legend(fontsize=8)
    fig.suptitle(title)
    return _save(plt, fig, path)


def cost_vs_time(curves: dict, path, title: str, references: Optional[dict] = None) -> Path:
    """Mean J of the tuned policy against tuning wall time, one panel per target set (the paper's Fig. 7).

    curves: {method label: {set name: [(elapsed s, mean J), ...]}}; references: {set name: (label, J)}
    drawn as dashed horizontal lines (e.g. NOPS).
    """
    plt = _plt()
    sets = sorted({s for c in curves.values() for s in c}, key=lambda s: (s != "T", s))
    fig, axes = plt.subplots(1, len(sets), figsize=(5.5 * len(sets), 4.2), dpi=110, squeeze=False)
    for ax, sname in zip(axes[0], sets):
        for label, c in curves.items():
            if sname in c:
                pts = np.asarray(c[sname], dtype=float)
                ax.plot(pts[:, 0], pts[:, 1], "-o", ms=3, lw=1.4, label=label)
        if references and sname in references:
            rlabel, rj = references[sname]
            ax.axhline(rj, ls="--", color="k", lw=1.0, label=rlabel)
        ax.set_xlabel("tuning wall time (s)")
        ax.set_ylabel(f"mean J over {sname} (lower is better)")
        ax.set_title(f"{sname}")
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return _save(plt, fig, path)


def learning_curve_plot(doc: dict, path) -> Path:
    """Success and J / NOPS over T (and success over R) against the planner labels learned from,
    for each learner in doc (benchmarks/learning_curve.py's JSON); cloning and DAgger stages marked."""
    plt = _plt()
    stages = doc["stages"]
    n = np.array([s["samples"] for s in stages])
    learners = [k for k in ("xcsf", "mlp") if all(k in s for s in stages)]
    names = {"xcsf": "XCSF (train --profile workspace)", "mlp": "MLP 512-512-256 (peer)"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, colour in zip(learners, ("C0", "C1")):
        axes[0].plot(n, [100 * s[name]["success_T"] for s in stages], "o-", color=colour,
                     label=f"{names[name]}, T")
        axes[0].plot(n, [100 * s[name]["success_R"] for s in stages], "s--", color=colour, alpha=0.6,
                     label=f"{names[name]}, R (uniform)")
        axes[1].plot(n, [s[name]["J_over_nops_T"] for s in stages], "o-", color=colour, label=names[name])
    last_cloning = max((i for i, s in enumerate(stages) if s["kind"] == "cloning"), default=None)
    for ax in axes:
        if last_cloning is not None and last_cloning + 1 < len(stages):
            ax.axvspan(n[0] * 0.9, (n[last_cloning] + n[last_cloning + 1]) / 2, color="0.92", zorder=0)
        ax.set_xlabel("planner labels learned from (grey: plain cloning, then DAgger)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (%)")
    axes[0].set_ylim(0, 102)
    axes[1].set_ylabel("mean J / NOPS mean J over T (1 = the planner)")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    fig.suptitle("Learning curve: T never trained on")
    return _save(plt, fig, path)
