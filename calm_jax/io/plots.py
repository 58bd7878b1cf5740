"""The paper's figures (9-12) from worlds and per-step records (matplotlib, Agg backend)."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from calm_jax.core.constants import D_ROBOT  # noqa: E402
from calm_jax.io.files import write_atomic  # noqa: E402
from calm_jax.model.perception import Perception, noise_sigma  # noqa: E402
from calm_jax.worlds.world import World  # noqa: E402

ROBOT_COLORS = {"r0": "tab:blue", "r1": "tab:orange", "r2": "tab:green"}


def save(fig, path) -> Path:
    """Save a figure as PNG atomically and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())


def noise_field(world: World, perc: Perception, n: int = 200):
    """sigma(x) on an n x n grid over the workspace; -> (xs, ys, sigma (n, n))."""
    lo, hi = np.asarray(world.lo), np.asarray(world.hi)
    xs, ys = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], -1)
    sig = jax.jit(jax.vmap(lambda p: noise_sigma(p, world, perc)))(pts)
    return xs, ys, np.asarray(sig).reshape(n, n)


def draw_world(ax, world: World, perc: Perception | None, *, field=True):
    """Obstacles (grey), h = 0 contours (white), beacons (black), start/goal, route (cyan)."""
    m = np.asarray(world.obstacle_mask)
    if field:
        xs, ys, sig = noise_field(world, perc)
        im = ax.pcolormesh(xs, ys, sig, cmap="viridis", shading="auto")
        plt.colorbar(im, ax=ax, label=r"$\sigma(x)$ [m]", shrink=0.8)
    for c, r in zip(np.asarray(world.centers)[m], np.asarray(world.radii)[m], strict=True):
        ax.add_patch(plt.Circle(c, r, color="0.55", zorder=2))
        ax.add_patch(plt.Circle(c, r + D_ROBOT / 2, fill=False, ec="white", lw=0.8, zorder=2))
    b = np.asarray(world.beacons)[np.asarray(world.beacon_mask)]
    ax.plot(b[:, 0], b[:, 1], "k.", ms=9, zorder=3, label="beacons")
    route = np.asarray(world.route)
    ax.plot(route[:, 0], route[:, 1], "c-", lw=1.5, zorder=3, label="route")
    ax.plot(*np.asarray(world.start), "o", color="limegreen", ms=8, zorder=4, label="start")
    ax.plot(*np.asarray(world.goal), "o", color="red", ms=8, zorder=4, label="goal")
    lo, hi = np.asarray(world.lo), np.asarray(world.hi)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def fig_worlds(worlds: dict[str, World], perc: Perception, path, trajectories=None,
               colors=None, title=""):
    """Figure 9: each world with its noise field; optional true trajectories per world and
    robot, ``trajectories[world][label] = (T, 2)``, coloured by ``colors[label]`` (default:
    :data:`ROBOT_COLORS`)."""
    colors = ROBOT_COLORS if colors is None else colors
    fig, axes = plt.subplots(len(worlds), 1, figsize=(11, 4.2 * len(worlds)))
    for ax, (name, w) in zip(np.atleast_1d(axes), worlds.items(), strict=True):
        draw_world(ax, w, perc)
        for label, xy in (trajectories or {}).get(name, {}).items():
            ax.plot(xy[:, 0], xy[:, 1], "-", lw=1.2, color=colors.get(label, "k"),
                    zorder=5, label=f"{label.upper() if label in ROBOT_COLORS else label} "
                                    "(true path)")
        ax.set_title(f"{name} world{title}")
        ax.legend(loc="upper left", fontsize=7, ncol=4)
    return save(fig, path)


def fig_traces(panels: dict[str, dict[str, tuple]], ylabel: str, path, title: str = ""):
    """Line plots over time: panels[panel][label] = (t (T,), y (T,)) or (t, y, style dict)."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.2 * len(panels)), squeeze=False)
    for ax, (name, lines) in zip(axes[:, 0], panels.items(), strict=True):
        for label, line in lines.items():
            t, y, *style = line
            ax.plot(t, y, label=label, lw=1.0, **(style[0] if style else {}))
        ax.set_title(name)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def fig_study(rows: list[dict], path) -> Path:
    """Distributions of c_eff, time to goal and min true h per robot, and the goal rate
    against the world's narrowest opening."""
    robots = list(dict.fromkeys(r["robot"] for r in rows))
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    panels = (("c_eff", "c_eff [m]"), ("t_goal", "time to goal [s] (reached runs)"),
              ("min_true_h", "min true h [m]"))
    for ax, (key, label) in zip(axes[:3], panels, strict=True):
        vals = {rb: np.array([r[key] for r in rows if r["robot"] == rb and r[key] is not None],
                             float) for rb in robots}
        allv = np.concatenate([v for v in vals.values()] + [np.zeros(0)])
        allv = allv[np.isfinite(allv)]
        bins = np.linspace(allv.min(), allv.max() + 1e-9, 31) if len(allv) else 10
        for rb, v in vals.items():
            v = v[np.isfinite(v)]
            ax.hist(v, bins=bins, histtype="step", lw=1.5, color=ROBOT_COLORS.get(rb, "k"),
                    label=f"{rb.upper()} (n={len(v)})")
        if key == "min_true_h":
            ax.axvline(0.0, color="r", lw=0.8, ls="--")
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[3]
    w = np.array([np.nan if r["narrowest_opening"] is None else r["narrowest_opening"]
                  for r in rows], float)
    finite = np.isfinite(w)
    if np.any(finite):
        edges = np.unique(np.quantile(w[finite], np.linspace(0, 1, 7)))
        for rb in robots:
            sel = np.array([r["robot"] == rb and r["reached_goal"] is not None for r in rows])
            reached = np.array([bool(r["reached_goal"]) for r in rows])
            xs, ys = [], []
            for a, b in itertools.pairwise(edges):
                m = sel & finite & (w >= a) & (w <= b)
                if np.any(m):
                    xs.append(0.5 * (a + b))
                    ys.append(reached[m].mean())
            ax.plot(xs, ys, "o-", color=ROBOT_COLORS.get(rb, "k"), label=rb.upper())
    ax.set_xlabel("narrowest opening on the route [m]")
    ax.set_ylabel("goal rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"seed study: {len(rows)} runs")
    fig.tight_layout()
    return save(fig, path)
