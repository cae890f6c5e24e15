"""Plots of the map (the counterpart of the paper's Fig. 2) and of recorded episodes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patheffects  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from sim.map import IntersectionMap  # noqa: E402
from sim.state import ACTIVE, COLLIDED, OFFROAD  # noqa: E402

DRAWN = (ACTIVE, COLLIDED, OFFROAD)
"""The status codes whose footprint a frame draws (collided red, off the road grey)."""


def draw_map(ax, world: IntersectionMap, conflicts: bool = True, xlim=(-30, 30)) -> None:
    """Road, lane centre lines, corridors and (optionally) conflict points."""
    e, hl = world.road_edge_y_m, world.road_half_length_m
    ax.add_patch(Polygon([(-hl, -e), (hl, -e), (hl, e), (-hl, e)], closed=True, color="0.85", zorder=0))
    ax.axhline(e, color="0.3", lw=1.5)
    ax.axhline(-e, color="0.3", lw=1.5)
    ax.axhline(0.0, color="gold", lw=1.2)
    for lane in world.lanes:
        (x0, y0), (x1, y1) = lane.start_xy_m, lane.end_xy_m
        ax.plot([x0, x1], [y0, y1], ls="--", color="white", lw=0.8)
        ax.annotate(
            "",
            xy=(x0 + 0.06 * (x1 - x0), y0),
            xytext=(x0 + 0.02 * (x1 - x0), y0),
            arrowprops={"arrowstyle": "->", "color": "0.4"},
        )
    for cor in world.corridors:
        (x0, y0), (x1, y1) = cor.start_xy_m, cor.end_xy_m
        ax.plot([x0, x1], [y0, y1], color="tab:green", lw=2.0, alpha=0.7)
        lx, ly = (x0, y0 - 1.2) if cor.diagonal else (x1, y1 + 0.4)
        ax.text(lx, ly, cor.name, fontsize=7, ha="center", color="tab:green")
    if conflicts:
        pts = world.conflict_points()
        vr = np.array([p.xy_m for p in pts if p.kind == "vehicle-robot"])
        rr = np.array([p.xy_m for p in pts if p.kind == "robot-robot"])
        if len(vr):
            ax.scatter(
                vr[:, 0],
                vr[:, 1],
                s=28,
                marker="o",
                color="tab:red",
                zorder=5,
                label=f"vehicle-robot conflict ({len(vr)})",
            )
        if len(rr):
            ax.scatter(
                rr[:, 0],
                rr[:, 1],
                s=36,
                marker="D",
                color="tab:blue",
                zorder=5,
                label=f"robot-robot conflict ({len(rr)})",
            )
    ax.set_xlim(*xlim)
    ax.set_ylim(-13, 13)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_layout(world: IntersectionMap, path: str | Path) -> Path:
    """Writes the layout with its conflict points (cf. the paper's Fig. 2)."""
    fig, ax = plt.subplots(figsize=(10, 5))
    draw_map(ax, world)
    ax.set_title("Arterial intersection: lanes, robot corridors and conflict points")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _box(x, y, h, hx, hy):
    c, s = np.cos(h), np.sin(h)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _trail(status: np.ndarray, k: int, t: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The steps of agent ``k``'s last 2 s up to step ``t`` on which it is drawn, and those of them a
    whole multiple of 0.5 s before ``t`` (the dots)."""
    seen = np.nonzero(np.isin(status[: t + 1, k], DRAWN))[0]
    past = seen[seen >= t - int(round(2.0 / dt_s))]
    return past, past[(t - past) % int(round(0.5 / dt_s)) == 0]


def _name_at(pose: np.ndarray, half: np.ndarray) -> tuple[float, float]:
    """The point above an agent's centre at the height of its footprint's highest corner, where its name
    is written."""
    return float(pose[0]), float(_box(*pose, *half)[:, 1].max())


def _name(ax, name: str, xy, fontsize: int):
    """Writes a highlighted agent's name just above ``xy`` (see ``_name_at``), in magenta with a white
    edge, so that the name never hides the agent (a robot is smaller than its name)."""
    return ax.annotate(
        name,
        xy,
        xytext=(0, 3),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=fontsize,
        fontweight="bold",
        color="m",
        path_effects=[patheffects.withStroke(linewidth=2.5, foreground="w")],
    )


def render_episode(
    world: IntersectionMap,
    poses: np.ndarray,
    status: np.ndarray,
    is_vehicle: np.ndarray,
    half: np.ndarray,
    path: str | Path,
    dt_s: float,
    every: int = 2,
    highlight: tuple[int, ...] = (),
    png_step: int | None = None,
    note: str = "",
    focus_m: float | None = None,
    labels: tuple[str, ...] = (),
) -> Path:
    """Animates a recorded episode to a GIF (or a PNG of one frame for ``.png`` paths).

    Args:
        poses: (T, N, 3) x, y, heading; status: (T, N) status codes; half: (N, 2).
        highlight: slots drawn with a thick magenta outline (a counterexample's colliding pair).
        png_step: the step a PNG shows (default: the last frame).
        note: added to every frame's title.
        focus_m: for a PNG with ``highlight``, the half width of a view centred on the highlighted agents.
        labels: a name written on each highlighted agent (in ``highlight``'s order).

    Each highlighted agent trails its last 2 s of centres, a dot each 0.5 s, in the PNG and in every GIF
    frame alike; the GIF keeps the whole map in view.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    path = Path(path)
    fig, ax = plt.subplots(figsize=(10, 5))
    draw_map(ax, world, conflicts=False, xlim=(-60, 60))
    patches = []
    colours = ["tab:blue" if v else "tab:orange" for v in is_vehicle]
    for k in range(poses.shape[1]):
        marked = k in highlight
        p = Polygon(
            np.zeros((4, 2)),
            closed=True,
            fc=colours[k],
            ec="m" if marked else "k",
            lw=2.5 if marked else 0.5,
            visible=False,
        )
        ax.add_patch(p)
        patches.append(p)
    title = ax.set_title("")

    def draw(t):
        for k, p in enumerate(patches):
            st = int(status[t, k])
            p.set_visible(st in DRAWN)
            if st in DRAWN:
                p.set_xy(_box(*poses[t, k], *half[k]))
                p.set_facecolor({COLLIDED: "red", OFFROAD: "grey"}.get(st, colours[k]))
        title.set_text(f"t = {t * dt_s:5.1f} s   (red: collided){'   ' + note if note else ''}")
        return patches

    frames = list(range(0, poses.shape[0], every))
    png = path.suffix == ".png"
    if not png:
        fig.set_size_inches(12, 3.4)  # the whole road, 120 m by 26 m, with little margin
        fig.tight_layout()
    # where the pair came from, and who they are: one set of artists, moved by every frame
    trails = [(ax.plot([], [], "m-", lw=1.0)[0], ax.plot([], [], "m.", ms=5)[0]) for _ in highlight]
    names = [_name(ax, name, (0.0, 0.0), fontsize=9 if png else 8) for name in labels[: len(highlight)]]

    def frame(t):
        drawn = draw(t)
        for k, (line, dot) in zip(highlight, trails, strict=True):
            past, dots = _trail(status, k, t, dt_s) if int(status[t, k]) in DRAWN else ([], [])
            line.set_data(poses[past, k, 0], poses[past, k, 1])
            dot.set_data(poses[dots, k, 0], poses[dots, k, 1])
        for k, text in zip(highlight, names, strict=False):
            text.xy = _name_at(poses[t, k], half[k])
            text.set_visible(int(status[t, k]) in DRAWN)
        return drawn

    if png:
        shown = png_step if png_step is not None else (frames[-1] if frames else 0)
        frame(shown)
        if focus_m is not None and highlight:
            cx, cy = poses[shown, list(highlight), :2].mean(axis=0)
            ax.set_xlim(cx - focus_m, cx + focus_m)
            ax.set_ylim(cy - focus_m / 2, cy + focus_m / 2)
        fig.savefig(path, dpi=110)
    else:
        anim = FuncAnimation(fig, frame, frames=frames, blit=False)
        anim.save(path, writer=PillowWriter(fps=int(round(1.0 / (dt_s * every)))))
    plt.close(fig)
    return path
