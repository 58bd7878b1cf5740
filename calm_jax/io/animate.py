"""Animated rollouts (``sim.animate=true``): ``rollout.gif`` of one run from its per-step
records — the world, the true body (a disc of diameter d_robot) and its heading (the position's
velocity; for a robot with a barrier point ahead of the body, the unicycle, the segment to that
point), the estimate with its error disc (radius eps), the route, the path so far, and the
binding barrier with its MR-CBF margin, over time (matplotlib's animation writer with
Pillow)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from calm_jax.core.constants import D_ROBOT  # noqa: E402
from calm_jax.dynamics import SINGLE_INTEGRATOR, Dynamics  # noqa: E402
from calm_jax.io.plots import draw_world  # noqa: E402
from calm_jax.worlds.world import World  # noqa: E402

MAX_FRAMES = 100
"""Frames per GIF at most: longer runs are decimated (every k-th step)."""
FPS = 12
HEADING_LENGTH = 0.8
"""Length [m] of the drawn heading of a robot whose barrier point is ahead of its body."""


def frame_steps(alive: np.ndarray, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """The steps drawn: every k-th step the run was alive, and its last one."""
    steps = np.flatnonzero(alive)
    if len(steps) == 0:
        return np.zeros(1, int)
    k = max(1, -(-len(steps) // max_frames))
    return np.unique(np.append(steps[::k], steps[-1]))


def _binding(world: World, x: np.ndarray) -> tuple[int, float]:
    """The obstacle with the smallest true barrier value at x and that value."""
    m = np.asarray(world.obstacle_mask)
    c, r = np.asarray(world.centers)[m], np.asarray(world.radii)[m]
    h = np.linalg.norm(c - x, axis=-1) - (r + D_ROBOT / 2)
    k = int(np.argmin(h))
    return k, float(h[k])


def _heading(dyn: Dynamics, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Per step: the direction from the body to its barrier point (when that is ahead of the
    body: the unicycle's heading), drawn HEADING_LENGTH long, else the position's velocity
    under the applied input (1 s of it); (T, 2)."""
    if dyn.barrier_offset:
        d = np.asarray(jax.vmap(lambda x: dyn.barrier_point(x) - dyn.position(x))(states))
        return HEADING_LENGTH * d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.asarray(jax.vmap(lambda x, u: jax.jvp(
        dyn.position, (x,), (dyn.drift(x) + dyn.input_matrix(x) @ u,))[1])(states, inputs))


def animate_rollout(world: World, rec: dict, dt: float, path, title: str = "",
                    dyn: Dynamics = SINGLE_INTEGRATOR) -> Path:
    """Write the GIF of one run's records ``rec`` (per-step arrays of ``rollout.record``:
    x, x_hat, eps, u, margin, level, beta, v_max, alive, ...) of a robot with dynamics ``dyn``
    in ``world`` to ``path`` atomically; -> path."""
    states, u = np.asarray(rec["x"]), np.asarray(rec["u"])
    head = _heading(dyn, states, u)
    x, x_hat = states[:, :2], np.asarray(rec["x_hat"])[:, :2]  # positions
    eps = np.asarray(rec["eps"])
    margin, level = np.asarray(rec["margin"]), np.asarray(rec["level"])
    beta, vmax = np.asarray(rec["beta"]), np.asarray(rec["v_max"])
    steps = frame_steps(np.asarray(rec["alive"]))
    centers = np.asarray(world.centers)[np.asarray(world.obstacle_mask)]

    span = np.asarray(world.hi) - np.asarray(world.lo)
    fig, ax = plt.subplots(figsize=(10, 10 * float(span[1] / span[0]) + 1.6))
    draw_world(ax, world, None, field=False)  # (no noise field: perception unused)
    path_line, = ax.plot([], [], "-", color="tab:green", lw=1.2, zorder=5, label="true path")
    body = plt.Circle((0, 0), D_ROBOT / 2, fc="tab:green", ec="k", alpha=0.45, zorder=6)
    err = plt.Circle((0, 0), 0.0, fill=False, ec="tab:orange", lw=1.5, zorder=7,
                     label="estimate, error disc (eps)")
    ax.add_patch(body)
    ax.add_patch(err)
    est, = ax.plot([], [], "x", color="tab:orange", ms=7, mew=2, zorder=7)
    heading = ax.quiver([0], [0], [1], [0], color="k", zorder=8, scale_units="xy", angles="xy",
                        scale=1.0, width=0.004)
    bind, = ax.plot([], [], ":", color="tab:red", lw=1.5, zorder=6, label="binding barrier")
    text = ax.text(0.01, 0.99, "", transform=ax.transAxes, va="top", fontsize=9, zorder=9,
                   family="monospace", bbox=dict(fc="white", alpha=0.8, lw=0))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=7, ncol=4)
    if title:
        ax.set_title(title)

    def draw(i):
        t = steps[i]
        p = x[t]
        path_line.set_data(x[:t + 1, 0], x[:t + 1, 1])
        body.center = tuple(p)
        err.center, err.radius = tuple(x_hat[t]), float(eps[t])
        est.set_data([x_hat[t, 0]], [x_hat[t, 1]])
        heading.set_offsets([p])
        heading.set_UVC([head[t, 0]], [head[t, 1]])
        k, h = _binding(world, p)
        bind.set_data([p[0], centers[k, 0]], [p[1], centers[k, 1]])
        text.set_text(f"t = {t * dt:6.2f} s   level {int(level[t])}  beta {float(beta[t]):5.1f}"
                      f"  v_max {float(vmax[t]):.2f} m/s\n"
                      f"h_true {h:6.3f} m  margin {float(margin[t]):.3f}  eps {float(eps[t]):.3f}")
        return path_line, body, err, est, heading, bind, text

    return _save_gif(fig, FuncAnimation(fig, draw, frames=len(steps), blit=False), Path(path))


def _save_gif(fig, anim: FuncAnimation, path: Path) -> Path:
    """Write the animation to ``path`` atomically (a temporary file beside it, then a rename)
    and close the figure; -> path."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.gif", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)
    try:
        anim.save(tmp, writer=PillowWriter(fps=FPS), dpi=80)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
