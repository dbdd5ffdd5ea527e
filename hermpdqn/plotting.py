"""Pictures of the navigation tasks: arena, target area, supply and UAV trajectories.

The paper's Figures 1 and 2 (top views of the direct and relay tasks) and Figure 7 (flight
paths of the trained UAV: a red dotted path with a red arrow for the final heading). Drawing
uses matplotlib's object API with the Agg canvas, so nothing here touches pyplot's global
backend or needs a display.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrow, Rectangle

from hermpdqn import keys

__all__ = [
    "Episode",
    "draw_arena",
    "draw_trajectory",
    "episode_from_rollout",
    "mean_band",
    "plot_episode_grid",
    "plot_episodes",
    "plot_seed_bands",
    "plot_training_curve",
    "render_frame",
]

ArrayLike = np.ndarray | torch.Tensor | Sequence[float] | Sequence[Sequence[float]]


def _np(x: ArrayLike | None) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


@dataclass
class Episode:
    """One UAV flight, as drawn: positions ``[T + 1, 2]`` from the start to the last state.

    ``headings`` ``[T + 1]`` (rad) optional; ``target`` ``[2]``; ``supply`` ``[2]`` the supply's
    starting place (relay task) or None; ``catch_step`` the index into ``positions`` where the
    supply was picked up, or None; ``success`` whether the episode ended in the goal.
    ``obstacles`` ``[M, 3]`` the no-fly zones (cx, cy, r) or None. With several supply–target
    pairs, ``supplies`` and ``targets`` are ``[K, 2]`` and ``stage_steps`` the indices into
    ``positions`` where each stage was reached (stage 1 = the first catch, 2 = its delivery, …).
    """

    positions: np.ndarray
    target: np.ndarray
    headings: np.ndarray | None = None
    supply: np.ndarray | None = None
    catch_step: int | None = None
    success: bool = False
    obstacles: np.ndarray | None = None
    supplies: np.ndarray | None = None
    targets: np.ndarray | None = None
    stage_steps: list[int] | None = None

    def arena(self) -> dict[str, Any]:
        """The keyword arguments of :func:`draw_arena` for this episode."""
        return {
            "target": self.target,
            "target_radius": 0.06 if self.supply is not None else 0.1,
            "supply": self.supply,
            "obstacles": self.obstacles,
            "supplies": self.supplies,
            "targets": self.targets,
        }


def episode_from_rollout(data: Any, env_index: int = 0, episode: int = 0) -> Episode:
    """Cut one episode of one env out of a ``[N, T]`` (or ``[T]``) env rollout TensorDict.

    Works on the output of ``env.rollout(...)`` or a collector batch of
    :class:`~hermpdqn.envs.DirectNavigationEnv` / :class:`~hermpdqn.envs.RelayNavigationEnv`:
    it reads ``("state", ...)`` at t and ``("next", "state", ...)``, and splits at ``"done"``.
    """
    if data.batch_dims == 2:
        data = data[env_index]
    elif data.batch_dims != 1:
        raise ValueError(f"expected a [N, T] or [T] rollout, got batch size {tuple(data.shape)}")
    done = data["next", keys.DONE].reshape(-1).cpu()
    ends = done.nonzero().reshape(-1).tolist()
    starts = [0] + [e + 1 for e in ends]
    if episode >= len(starts) or starts[episode] >= done.numel():
        raise ValueError(f"episode {episode} not in this rollout ({len(ends)} finished)")
    start = starts[episode]
    stop = ends[episode] + 1 if episode < len(ends) else done.numel()
    part = data[start:stop]
    positions = torch.cat((part[keys.STATE_POSITION][:1], part["next", *keys.STATE_POSITION]), 0)
    headings = torch.cat(
        (part[keys.STATE_HEADING][:1], part["next", *keys.STATE_HEADING]), 0
    ).reshape(-1)
    supply = catch_step = None
    names = part.keys(True)
    if ("state", "supply") in names:
        supply = _np(part[keys.STATE_SUPPLY][0])
        carrying = part["next", *keys.STATE_CARRYING].reshape(-1)
        if bool(carrying.any()):
            catch_step = int(carrying.nonzero()[0, 0]) + 1
    success = (
        bool(part["next", keys.SUCCESS].reshape(-1)[-1]) if keys.SUCCESS in part["next"] else False
    )
    extra: dict[str, Any] = {}
    if ("state", "obstacles") in names:
        extra["obstacles"] = _np(part["state", "obstacles"][0])
    if ("state", "stage") in names:
        extra["supplies"] = _np(part["state", "supplies"][0])
        extra["targets"] = _np(part["state", "targets"][0])
        stage = torch.cat((part["state", "stage"][:1], part["next", "state", "stage"]), 0)
        stage = stage.reshape(-1)
        steps = (stage[1:] != stage[:-1]).nonzero().reshape(-1).add(1).tolist()
        # the last delivery ends the episode without a stage change
        extra["stage_steps"] = steps + ([stage.numel() - 1] if success else [])
    return Episode(
        positions=_np(positions),
        target=_np(part[keys.STATE_TARGET][0]),
        headings=_np(headings),
        supply=supply,
        catch_step=catch_step,
        success=success,
        **extra,
    )


def draw_arena(
    ax: Axes,
    target: ArrayLike,
    *,
    target_radius: float = 0.1,
    supply: ArrayLike | None = None,
    catch_radius: float = 0.09,
    half_width: float = 1.0,
    margin: float = 0.1,
    obstacles: ArrayLike | None = None,
    supplies: ArrayLike | None = None,
    targets: ArrayLike | None = None,
) -> None:
    """The square arena ``[-half_width, half_width]²``, the target area and (relay) the supply.

    ``obstacles`` ``[M, 3]`` draws the no-fly zones; ``supplies`` and ``targets`` ``[K, 2]``
    draw every pair of the multi-stage relay task, numbered in the order they are done (then
    ``target`` and ``supply`` are the first pair's).
    """
    ax.add_patch(
        Rectangle(
            (-half_width, -half_width),
            2 * half_width,
            2 * half_width,
            fill=False,
            lw=1.5,
            ec="black",
        )
    )
    t = _np(target)
    ax.add_patch(
        Circle((t[0], t[1]), target_radius, color="tab:green", alpha=0.35, label="target area")
    )
    ax.plot([t[0]], [t[1]], marker="x", color="tab:green")
    if supply is not None:
        s = _np(supply)
        ax.add_patch(Circle((s[0], s[1]), catch_radius, color="tab:orange", alpha=0.25))
        ax.plot([s[0]], [s[1]], marker="s", color="tab:orange", ls="none", label="supply")
    if supplies is not None and targets is not None:
        for i, (s, g) in enumerate(zip(_np(supplies), _np(targets), strict=True)):
            if i:  # pair 0 is drawn above
                ax.add_patch(Circle((g[0], g[1]), target_radius, color="tab:green", alpha=0.35))
                ax.add_patch(Circle((s[0], s[1]), catch_radius, color="tab:orange", alpha=0.25))
                ax.plot([s[0]], [s[1]], marker="s", color="tab:orange", ls="none")
            ax.annotate(f"S{i + 1}", (s[0], s[1]), textcoords="offset points", xytext=(5, 5))
            ax.annotate(f"T{i + 1}", (g[0], g[1]), textcoords="offset points", xytext=(5, 5))
    if obstacles is not None:
        for j, (cx, cy, r) in enumerate(_np(obstacles)):
            ax.add_patch(
                Circle(
                    (cx, cy),
                    r,
                    color="dimgray",
                    alpha=0.6,
                    label="no-fly zone" if j == 0 else None,
                )
            )
    lim = half_width + margin
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (km)")
    ax.set_ylabel("y (km)")


def draw_trajectory(
    ax: Axes,
    positions: ArrayLike,
    *,
    headings: ArrayLike | None = None,
    color: str = "red",
    label: str | None = None,
    catch_step: int | None = None,
    arrow_length: float = 0.08,
    stage_steps: Sequence[int] | None = None,
) -> None:
    """A flight path (dotted, as in the paper's Fig. 7), its start, and an arrow for the heading.

    ``stage_steps`` (multi-stage relay) numbers the places where each stage was reached.
    """
    p = _np(positions)
    ax.plot(p[:, 0], p[:, 1], ls=":", lw=1.5, color=color, label=label)
    ax.plot([p[0, 0]], [p[0, 1]], marker="o", color=color, ms=4, ls="none", label="start")
    for n, step in enumerate(stage_steps or (), start=1):
        if 0 <= step < len(p):
            ax.annotate(
                str(n), (p[step, 0], p[step, 1]), color=color, fontsize="small", weight="bold"
            )
    if catch_step is not None and 0 <= catch_step < len(p):
        ax.plot(
            [p[catch_step, 0]],
            [p[catch_step, 1]],
            marker="*",
            color="tab:orange",
            ms=10,
            ls="none",
            label="catch",
        )
    if headings is not None:
        h = float(_np(headings).reshape(-1)[-1])
        ax.add_patch(
            FancyArrow(
                p[-1, 0],
                p[-1, 1],
                arrow_length * math.cos(h),
                arrow_length * math.sin(h),
                width=0.008,
                head_width=0.04,
                color=color,
                length_includes_head=True,
            )
        )


def _figure(size_px: int = 480, dpi: int = 100) -> tuple[Figure, Axes]:
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def plot_episodes(
    path: str | Path,
    episodes: Episode | Sequence[Episode],
    *,
    target_radius: float | None = None,
    title: str | None = None,
    size_px: int = 600,
) -> Path:
    """Draw one or more episodes (sharing the first one's target and supply) to a PNG file.

    The paper's Figures 1 and 2 (one episode) and 7 (trained flights). ``target_radius``
    defaults to the task's goal radius (0.06 when a supply is present, else 0.1).
    """
    eps = [episodes] if isinstance(episodes, Episode) else list(episodes)
    if not eps:
        raise ValueError("plot_episodes needs at least one episode")
    first = eps[0]
    radius = (
        target_radius if target_radius is not None else (0.06 if first.supply is not None else 0.1)
    )
    fig, ax = _figure(size_px)
    draw_arena(ax, **{**first.arena(), "target_radius": radius})
    colors = ["red", "tab:blue", "tab:purple", "tab:brown", "tab:pink", "tab:gray"]
    for i, ep in enumerate(eps):
        draw_trajectory(
            ax,
            ep.positions,
            headings=ep.headings,
            color=colors[i % len(colors)],
            label=f"UAV {i}" + (" (success)" if ep.success else ""),
            catch_step=ep.catch_step,
            stage_steps=ep.stage_steps,
        )
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out


def render_frame(
    target: ArrayLike,
    position: ArrayLike,
    heading: float,
    *,
    target_radius: float = 0.1,
    supply: ArrayLike | None = None,
    trail: ArrayLike | None = None,
    size_px: int = 320,
    obstacles: ArrayLike | None = None,
) -> np.ndarray:
    """The current scene as an ``[H, W, 3]`` uint8 RGB array (gymnasium ``rgb_array``)."""
    fig, ax = _figure(size_px)
    draw_arena(ax, target, target_radius=target_radius, supply=supply, obstacles=obstacles)
    p = _np(position).reshape(1, 2)
    positions = p if trail is None else np.concatenate((_np(trail).reshape(-1, 2), p), 0)
    draw_trajectory(ax, positions, headings=[heading])
    fig.tight_layout()
    canvas = fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _save_atomic(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    fig.savefig(tmp, format="png")
    tmp.replace(out)
    return out


def plot_episode_grid(path: str | Path, episodes: Sequence[Episode], *, title: str = "") -> Path:
    """Each episode in its own panel (own target and supply), e.g. trained flights (paper Fig. 7)."""
    n = max(len(episodes), 1)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4 * cols, 4 * rows), dpi=100)
    FigureCanvasAgg(fig)
    for i, ep in enumerate(episodes):
        ax = fig.add_subplot(rows, cols, i + 1)
        draw_arena(ax, **ep.arena())
        draw_trajectory(
            ax,
            ep.positions,
            headings=ep.headings,
            catch_step=ep.catch_step,
            label="UAV path",
            stage_steps=ep.stage_steps,
        )
        ax.set_title(f"episode {i}: {'success' if ep.success else 'failure'}", fontsize="small")
        ax.set_aspect("equal")
    if title:
        fig.suptitle(title)
    if episodes:
        # One legend below the panels (every panel draws the same kinds of marks), so that no
        # panel's arena is covered.
        handles, labels = fig.axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize="small")
        fig.tight_layout(rect=(0, 0.05, 1, 1))
    else:
        fig.tight_layout()
    return _save_atomic(fig, path)


def plot_training_curve(
    path: str | Path,
    records: Sequence[dict[str, Any]],
    *,
    title: str = "",
) -> Path:
    """Training success rate (last 10 and last 100 episodes) and greedy evaluation success rate
    (online and target networks) against training episodes, from ``metrics.jsonl`` records (paper Figs. 5 and 6, one run)."""
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for key, style in (
        ("train/success_rate_10", dict(lw=0.8, alpha=0.6)),
        ("train/success_rate_100", dict(lw=1.8)),
        # Greedy evaluations of both kinds of networks (runs of older code: eval/success_rate).
        ("eval/success_rate_online", dict(marker="o", ms=3, lw=1.2)),
        ("eval/success_rate_target", dict(marker="s", ms=3, lw=1.2)),
        *(
            [("eval/success_rate", dict(marker="o", ms=3, lw=1.2))]
            if not any("eval/success_rate_online" in r for r in records)
            else []
        ),
    ):
        pts = [(r["episode"], r[key]) for r in records if r.get(key) is not None]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.plot(xs, ys, label=key, **style)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save_atomic(fig, path)


def mean_band(
    curves: Sequence[tuple[np.ndarray, np.ndarray]], grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std across runs of curves ``(x, y)`` interpolated onto ``grid``, each run only
    within its own range (a point beyond a run's records does not count it; points no run
    covers are NaN, left undrawn)."""
    stack = np.full((len(curves), grid.size), np.nan)
    for i, (x, y) in enumerate(curves):
        inside = (grid >= x[0]) & (grid <= x[-1]) if len(x) else np.zeros(grid.size, bool)
        stack[i, inside] = np.interp(grid[inside], x, y)
    with warnings.catch_warnings():  # all-NaN columns stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(stack, axis=0), np.nanstd(stack, axis=0)


def plot_seed_bands(
    path: str | Path,
    panels: Sequence[tuple[str, dict[str, Sequence[tuple[np.ndarray, np.ndarray]]]]],
    *,
    episodes: int,
    title: str = "",
) -> Path:
    """Success curves over seeds (the paper's Figs. 5 and 6): one panel per ``(y label, {line
    label: [(episodes, values) per seed]})``, each line its mean with a ±1 std band."""
    fig = Figure(figsize=(5.5 * len(panels), 4.2), dpi=100)
    FigureCanvasAgg(fig)
    grid = np.linspace(0, episodes, 201)
    for i, (ylabel, lines) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for label, curves in lines.items():
            mean, std = mean_band(curves, grid)
            seeds = f"{len(curves)} seed" + ("s" if len(curves) != 1 else "")
            (line,) = ax.plot(grid, mean, label=f"{label} ({seeds})")
            lo, hi = np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)
            ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set(xlabel="training episode", ylabel=ylabel, ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return _save_atomic(fig, path)
