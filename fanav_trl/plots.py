"""Top-down pictures of a room with trajectories, outcome markers as in the paper's Fig. 5.

Markers: start = green circle, goal = blue star, success = green dot at the end point, crash =
red ``x``, timeout = orange square.  Positions are metres in the room frame ``[0, W] x [0, H]``.

Also here: :func:`result_panels` (Fig.-5 panels from evaluation results) and
:func:`save_sweep_figure` (SR and CR against the collision share rho, with intervals).

Imports :mod:`fanav_trl.sim.scenario` and :mod:`fanav_trl.stats` only (no PyBullet, no learner).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon, Rectangle  # noqa: E402

from fanav_trl.sim.scenario import Scenario  # noqa: E402
from fanav_trl.stats import room_rates  # noqa: E402

__all__ = ["draw_room", "draw_trajectories", "save_room_figure", "OUTCOME_STYLE"]

OBSTACLE_COLOR = "0.35"
WALL_COLOR = "0.15"

# outcome -> (trajectory colour, end marker, marker colour, label)
OUTCOME_STYLE = {
    "success": ("tab:green", "o", "tab:green", "success"),
    "collision": ("tab:red", "x", "tab:red", "crash"),
    "timeout": ("tab:orange", "s", "tab:orange", "timeout"),
}
_ALIASES = {"crash": "collision", "collided": "collision", "succeeded": "success", "truncated": "timeout"}


def draw_room(ax, scenario: Scenario, *, show_tasks: bool = False, title: str | None = None):
    """Draw the room's perimeter, interior walls, boxes and cylinders on ``ax`` (equal aspect)."""
    t = scenario.wall_thickness
    n_perimeter = 4
    for i, b in enumerate(scenario.all_boxes()):
        wall = i < n_perimeter + len(scenario.walls)
        ax.add_patch(Polygon(b.corners(), closed=True,
                             facecolor=WALL_COLOR if wall else OBSTACLE_COLOR, edgecolor="none", zorder=2))
    for c in scenario.cylinders:
        ax.add_patch(Circle((c.x, c.y), c.r, facecolor=OBSTACLE_COLOR, edgecolor="none", zorder=2))
    ax.add_patch(Rectangle((0, 0), scenario.width, scenario.height, facecolor="white", edgecolor="none",
                           zorder=0))
    if show_tasks:
        for trial in scenario.trials:
            for task in trial:
                ax.plot([task.sx, task.gx], [task.sy, task.gy], color="0.8", lw=0.5, zorder=1)
    ax.set_xlim(-t - 0.05, scenario.width + t + 0.05)
    ax.set_ylim(-t - 0.05, scenario.height + t + 0.05)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title if title is not None else scenario.name)
    return ax


def _outcome(o) -> str:
    key = str(o).lower()
    key = _ALIASES.get(key, key)
    if key not in OUTCOME_STYLE:
        raise ValueError(f"unknown outcome {o!r}; use one of {sorted(OUTCOME_STYLE)} (or 'crash')")
    return key


def draw_trajectories(ax, trajectories: Sequence[np.ndarray], outcomes: Sequence[str] | None = None,
                      starts: np.ndarray | None = None, goals: np.ndarray | None = None, *,
                      goal_radius: float | None = None, lw: float = 1.0, alpha: float = 0.85,
                      legend: bool = True):
    """Draw paths ``trajectories[i]`` (``(T_i, >=2)`` arrays of x, y [m]) coloured by outcome.

    ``outcomes[i]`` is ``"success"``, ``"collision"`` (or ``"crash"``) or ``"timeout"``; ``starts``
    and ``goals`` are ``(n, >=2)`` arrays (default: each path's first point / no goal marker).
    """
    n = len(trajectories)
    outcomes = ["success"] * n if outcomes is None else [_outcome(o) for o in outcomes]
    if len(outcomes) != n:
        raise ValueError(f"got {n} trajectories but {len(outcomes)} outcomes; pass one outcome per path")
    used = set()
    for traj, out in zip(trajectories, outcomes):
        traj = np.asarray(traj, dtype=float)
        if traj.ndim != 2 or traj.shape[1] < 2 or len(traj) == 0:
            raise ValueError(f"a trajectory must be a (T, 2+) array of x, y metres, got shape {traj.shape}")
        col, mk, mcol, _ = OUTCOME_STYLE[out]
        ax.plot(traj[:, 0], traj[:, 1], color=col, lw=lw, alpha=alpha, zorder=3)
        ax.plot(traj[-1, 0], traj[-1, 1], marker=mk, color=mcol, ms=7 if mk == "x" else 5,
                mew=2 if mk == "x" else 1, ls="none", zorder=5)
        used.add(out)
    st = np.asarray(starts, dtype=float) if starts is not None else (
        np.array([np.asarray(t)[0, :2] for t in trajectories]) if n else np.zeros((0, 2)))
    if len(st):
        ax.plot(st[:, 0], st[:, 1], "o", mfc="none", mec="tab:green", ms=7, mew=1.5, ls="none", zorder=4)
    if goals is not None and len(goals):
        gl = np.asarray(goals, dtype=float)
        ax.plot(gl[:, 0], gl[:, 1], "*", color="tab:blue", ms=10, ls="none", zorder=4)
        if goal_radius:
            for g in gl:
                ax.add_patch(Circle((g[0], g[1]), goal_radius, fill=False, ec="tab:blue", lw=0.6, zorder=4))
    if legend:
        handles = [plt.Line2D([], [], marker="o", mfc="none", mec="tab:green", ls="none", label="start")]
        if goals is not None:
            handles.append(plt.Line2D([], [], marker="*", color="tab:blue", ls="none", label="goal"))
        for out in ("success", "collision", "timeout"):
            if out in used:
                col, mk, mcol, lab = OUTCOME_STYLE[out]
                handles.append(plt.Line2D([], [], marker=mk, color=mcol, ls="-", lw=1, label=lab))
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    return ax


def save_room_figure(path: str | os.PathLike, scenario: Scenario, trajectories=None, outcomes=None,
                     starts=None, goals=None, *, title: str | None = None, show_tasks: bool = False,
                     goal_radius: float | None = None, size: float = 6.0, dpi: int = 120) -> Path:
    """Draw the room (and trajectories, if any) and save it to ``path`` (folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(size, size * scenario.height / scenario.width))
    draw_room(ax, scenario, show_tasks=show_tasks, title=title)
    if trajectories is not None:
        draw_trajectories(ax, trajectories, outcomes, starts, goals, goal_radius=goal_radius)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_method_panels(path: str | os.PathLike, scenario: Scenario, panels: dict, *, title: str | None = None,
                       goal_radius: float | None = 0.2, panel_size: float = 4.2, dpi: int = 120,
                       cols: int | None = None) -> Path:
    """The paper's Fig. 5: one panel per method in one room, every task's trajectory with markers.

    ``panels`` maps a panel title (e.g. the method name) to a mapping with ``trajectories`` (list of
    ``(T_i, >=2)`` x, y [m] arrays), ``outcomes`` (one of success / collision / timeout per path),
    and optional ``starts`` / ``goals`` (``(n, 2)`` m) and ``subtitle`` (e.g. its SR / CR / TR).
    Only the first panel carries the legend.  Returns the written path.
    """
    if not panels:
        raise ValueError("save_method_panels needs at least one panel (method -> trajectories, outcomes)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    k = len(panels)
    cols = int(cols or min(k, 4))
    rows = math.ceil(k / cols)
    aspect = scenario.height / scenario.width
    fig, axes = plt.subplots(rows, cols, figsize=(panel_size * cols, panel_size * aspect * rows + 0.4),
                             squeeze=False)
    for i, (name, p) in enumerate(panels.items()):
        ax = axes[i // cols][i % cols]
        sub = p.get("subtitle")
        draw_room(ax, scenario, title=f"{name}\n{sub}" if sub else str(name))
        draw_trajectories(ax, p["trajectories"], p.get("outcomes"), p.get("starts"), p.get("goals"),
                          goal_radius=goal_radius, lw=0.8, alpha=0.8, legend=(i == 0))
    for j in range(k, rows * cols):
        axes[j // cols][j % cols].axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def result_panels(results: dict, room: str) -> dict:
    """:func:`save_method_panels`'s ``panels`` from evaluation results in ``room``.

    ``results`` maps a panel title (e.g. a method's display name) to one
    :class:`~fanav_trl.evaluate.EvalResult` (trajectories kept); each panel gets that result's
    trajectories, outcomes, task starts and goals, and its SR / CR / TR in ``room`` as subtitle.
    """
    panels = {}
    for name, r in results.items():
        if room not in r.episodes:
            raise ValueError(f"{name}: no episodes in room {room!r}, only in {list(r.episodes)}")
        tasks = r.tasks[room]
        rr = room_rates(r.episodes[room]["success"].numpy(), r.episodes[room]["collision"].numpy())
        panels[name] = {
            "trajectories": r.trajectories[room],
            "outcomes": r.outcomes(room),
            "starts": np.array([[t.sx, t.sy] for t in tasks]),
            "goals": np.array([[t.gx, t.gy] for t in tasks]),
            "subtitle": f"SR {rr['SR'][0]:.0f}%  CR {rr['CR'][0]:.0f}%  TR {rr['TR'][0]:.0f}%",
        }
    return panels


def save_sweep_figure(path: str | os.PathLike, rows: Sequence[dict], *, dpi: int = 120) -> Path:
    """SR and CR (with their intervals) against the critic batch's collision share rho, log axis.

    ``rows``: one mapping per rho with ``rho`` (a number or ``"natural"``), ``rho_value`` (its share),
    and ``SR``, ``SR_lo``, ``SR_hi``, ``CR``, ``CR_lo``, ``CR_hi`` in %; rho = 0 is drawn at 0.001.
    Returns the written path.
    """
    if not rows:
        raise ValueError("save_sweep_figure needs at least one row (rho, rho_value, SR, SR_lo, ...)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: r["rho_value"])
    x = np.array([r["rho_value"] for r in rows])
    xp = np.maximum(x, 1e-3)  # rho = 0 drawn at 0.001 on the log axis
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for metric, col in (("SR", "tab:green"), ("CR", "tab:red")):
        y = np.array([r[metric] for r in rows])
        lo = np.array([r[f"{metric}_lo"] for r in rows])
        hi = np.array([r[f"{metric}_hi"] for r in rows])
        ax.errorbar(xp, y, yerr=[y - lo, hi - y], color=col, marker="o", capsize=3, label=metric)
    ax.set_xscale("log")
    ax.set_xticks(xp)
    ax.set_xticklabels([("natural\n" if r["rho"] == "natural" else "") + f"{r['rho_value']:.3g}" for r in rows],
                       fontsize=8)
    ax.set_xlabel("collision share rho of the critic batch (0 drawn at 0.001)")
    ax.set_ylabel("validation rate [%]")
    ax.set_ylim(-2, 102)
    ax.legend()
    ax.set_title("IQL-CA over rho (validation tasks)")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


__all__ += ["save_method_panels", "result_panels", "save_sweep_figure", "save_tradeoff_figure"]


def save_tradeoff_figure(path: str | os.PathLike, points: dict, rooms: Sequence[str], *, title: str = "",
                         dpi: int = 120) -> Path:
    """The safety / success trade-off: SR against CR (both with their intervals), one panel per room.

    ``points``: label (a method, or a method with the shield) -> ``"<room> SR"`` / ``"<room> CR"`` ->
    (mean, lo, hi) in % (``recipes/shield_trials.py``'s rates); ``rooms``: the panels, e.g.
    ``["SEnv1", "SEnv2", "SEnv3", "Overall"]``.  Returns the written path.
    """
    if not points or not rooms:
        raise ValueError("save_tradeoff_figure needs at least one point and one room")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(rooms), figsize=(3.2 * len(rooms), 3.2), squeeze=False)
    for ax, room in zip(axes[0], rooms, strict=True):
        for k, (label, rates) in enumerate(points.items()):
            (cr, cr_lo, cr_hi), (sr, sr_lo, sr_hi) = rates[f"{room} CR"], rates[f"{room} SR"]
            ax.errorbar([cr], [sr], xerr=[[cr - cr_lo], [cr_hi - cr]], yerr=[[sr - sr_lo], [sr_hi - sr]],
                        marker="os^Dv"[k % 5], capsize=3, label=label)
        ax.set_title(room)
        ax.set_xlabel("collision rate CR [%]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate SR [%]")
    axes[0][-1].legend(fontsize=8, loc="lower left")
    return _save(fig, path, title, dpi)


__all__ += ["save_budget_figure"]


def _save(fig, path: Path, title: str, dpi: int) -> Path:
    """Title (if any), tight layout, write ``path``, close: the end of every multi-panel figure here."""
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_budget_figure(path: str | os.PathLike, rows: Sequence[dict], *, title: str = "", dpi: int = 120) -> Path:
    """Validation SR and CR (with their intervals) against the number of updates, one line per method.

    ``rows``: one mapping per (method, step) with ``method``, ``step`` and ``SR``, ``SR_lo``, ``SR_hi``,
    ``CR``, ``CR_lo``, ``CR_hi`` in % (``recipes/budget_curve.py``'s rows).  Returns the written path.
    """
    if not rows:
        raise ValueError("save_budget_figure needs at least one row (method, step, SR, SR_lo, ...)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.6))
    for ax, metric in zip(axes, ("SR", "CR"), strict=True):
        for k, m in enumerate(methods):
            mine = sorted((r for r in rows if r["method"] == m), key=lambda r: r["step"])
            x = np.array([r["step"] for r in mine]) / 1000.0
            y, lo, hi = (np.array([r[f"{metric}{s}"] for r in mine]) for s in ("", "_lo", "_hi"))
            ax.errorbar(x + (k - (len(methods) - 1) / 2) * 2.0, y, yerr=[y - lo, hi - y], marker="os^Dv"[k % 5],
                        capsize=3, label=m)  # methods side by side at each step
        ax.set_xlabel("updates [thousands]")
        ax.set_ylabel(f"validation {metric} [%]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    return _save(fig, path, title, dpi)
