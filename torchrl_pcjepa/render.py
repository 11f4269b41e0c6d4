"""Pictures of scans: a 3-D scatter coloured by height beside the simulator's own view (Figure 1),
and an episode's picture: start, goal and executed scans with the distance to the goal."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_pcjepa.sensor import SENTINEL  # noqa: E402

__all__ = ["plot_scan", "save_scan_png", "save_strip", "save_plan_png", "ground_mask", "moving_mask"]

MOVING_COLOUR = "#d62728"
TARGET_COLOUR = "#ff00ff"  # magenta: apart from red and from every height colour

TITLES = {"tworoom": "Two-Room", "pusht": "Push-T", "reacher": "Reacher3D", "cube": "OGBench Cube"}


def plot_scan(ax, cloud_sensor: np.ndarray, sensor, ground: np.ndarray | None = None,
              title: str = "", moving: np.ndarray | None = None):
    """Scatter a sensor-frame cloud in world coordinates on a 3-D axis, coloured by world height.

    With a per-ray ``ground`` mask the view is cropped to the entities and the floor around them,
    since far ground returns would otherwise shrink the scene to a few pixels. Returns of a per-ray
    ``moving`` mask are drawn in red over the height-coloured static scene. Returns the scatter of
    the height colours (for a colour bar).
    """
    valid = ~(cloud_sensor == SENTINEL).all(-1)
    pts = sensor.sensor_to_world(cloud_sensor[valid].astype(np.float64))
    is_ground = np.zeros(len(pts), bool) if ground is None else ground[valid]
    is_moving = np.zeros(len(pts), bool) if moving is None else moving[valid]
    if (~is_ground).sum() > 10:
        things = pts[~is_ground]
        centre = (things.min(0) + things.max(0)) / 2
        half = 0.6 * (things.max(0) - things.min(0))[:2].max() + 0.05
        keep = (np.abs(pts[:, :2] - centre[:2]) <= half).all(1)
        pts, is_ground, is_moving = pts[keep], is_ground[keep], is_moving[keep]
    # Entities are drawn larger than the floor so that a small pusher or agent stays visible.
    still = ~is_moving
    heights = ax.scatter(pts[still, 0], pts[still, 1], pts[still, 2], c=pts[still, 2], cmap="viridis",
                         s=np.where(is_ground[still], 1.5, 6.0), linewidths=0)
    if is_moving.any():
        ax.scatter(pts[is_moving, 0], pts[is_moving, 1], pts[is_moving, 2], c=MOVING_COLOUR, s=7.0,
                   linewidths=0, label="moving entities")
    lo, hi = pts.min(0), pts.max(0)
    # Heights are exaggerated (at least a third of the widest extent) so entities stand out.
    ax.set_box_aspect(np.maximum(hi - lo, 0.33 * (hi - lo).max()))
    eye = sensor.origin
    # Seen from the sensor's side, turned 30° so that heights read as heights.
    ax.view_init(elev=35, azim=float(np.degrees(np.arctan2(eye[1], eye[0]))) + 30)
    ax.set_xlabel("x (m)", labelpad=2)
    ax.set_ylabel("y (m)", labelpad=2)
    ax.set_zlabel("z (m)", labelpad=6)
    ax.tick_params(labelsize=7)
    ax.set_title(f"{title}  ({int(valid.sum())} returns, {int((~valid).sum())} misses)", fontsize=9)
    return heights


def save_scan_png(path, panels: list[tuple]) -> None:
    """One row per scene: ``(name, simulator RGB or None, sensor-frame cloud, sensor, ground mask)``."""
    fig = plt.figure(figsize=(9, 4 * len(panels)))
    for row, (name, rgb, cloud, sensor, ground) in enumerate(panels):
        title = TITLES.get(name, name)
        ax = fig.add_subplot(len(panels), 2, 2 * row + 1)
        if rgb is not None:
            ax.imshow(rgb)
        else:
            ax.text(0.5, 0.5, "no simulator view:\nOpenGL (e.g. libosmesa6) is not installed",
                    ha="center", va="center", fontsize=9, transform=ax.transAxes)
        ax.set_title(f"{title}: simulator view", fontsize=9)
        ax.axis("off")
        ax3 = fig.add_subplot(len(panels), 2, 2 * row + 2, projection="3d")
        heights = plot_scan(ax3, cloud, sensor, ground, f"{title}: range scan")
        fig.colorbar(heights, ax=ax3, shrink=0.6, pad=0.12, label="height z (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def moving_mask(cloud_sensor: np.ndarray, sensor) -> np.ndarray:
    """Per ray, whether a return lies on a moving entity: it is nearer than the static scene there."""
    static_dist, _ = sensor.static_scan()
    rng = np.linalg.norm(cloud_sensor, axis=1)
    valid = ~(cloud_sensor == SENTINEL).all(-1)
    return valid & (rng < static_dist - 1e-3)


def ground_mask(cloud_sensor: np.ndarray, sensor, ground_geoms) -> np.ndarray:
    """Per ray, whether a return lies on the ground: it meets the static scene where the static
    scan does (nothing moving in front) and that static geom is ground."""
    static_dist, static_geom = sensor.static_scan()
    rng = np.linalg.norm(cloud_sensor, axis=1)
    valid = ~(cloud_sensor == SENTINEL).all(-1)
    unoccluded = np.abs(rng - static_dist) < 1e-3
    return valid & unoccluded & np.isin(static_geom, ground_geoms)


def save_strip(path, clouds: list[np.ndarray], sensor, ground_geoms, title: str = "",
               per_row: int = 6) -> None:
    """Scans along a trajectory, one panel per executed block, ``per_row`` panels a row."""
    rows = -(-len(clouds) // per_row)
    fig = plt.figure(figsize=(2.8 * min(per_row, len(clouds)), 2.8 * rows))
    for i, cloud in enumerate(clouds):
        ax = fig.add_subplot(rows, min(per_row, len(clouds)), i + 1, projection="3d")
        plot_scan(ax, cloud, sensor, ground_mask(cloud, sensor, ground_geoms), f"step {5 * i}")
        ax.set_axis_off()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def save_plan_png(path, curves: dict, radius: float, scans: list[tuple], sensor, ground_geoms,
                  title: str = "", unit: str = "m", goal_points: np.ndarray | None = None,
                  target_label: str = "target entity") -> None:
    """Episodes at a glance: the distance to the goal of every episode, one panel per policy, and
    the scans of one of them.

    ``curves`` maps a policy's name to its episodes, each ``(env steps, distances, success)``;
    ``scans`` are that episode's ``(name, sensor-frame cloud, target mask)`` panels, the returns of
    the target entity (a per-ray mask, e.g. the cube's geom) drawn in their own colour over the
    other moving entities (red) and the height-coloured scene; ``goal_points`` (k, 3) mark where
    the target should end up. Ticks fall every block of 5 env steps.
    """
    from matplotlib.lines import Line2D

    cols = min(len(scans), 6)
    scan_rows = -(-len(scans) // cols)
    fig = plt.figure(figsize=(2.9 * cols, 3.1 * scan_rows + 4.2))
    grid = fig.add_gridspec(scan_rows + 1, 1, height_ratios=[3.4] + [3.1] * scan_rows, hspace=0.35)
    top = grid[0].subgridspec(1, len(curves), wspace=0.06)
    bottom = grid[1:].subgridspec(scan_rows, cols, wspace=0.02)
    steps_max = max(int(st[-1]) for eps in curves.values() for st, _, _ in eps)
    d_max = max(float(np.max(d)) for eps in curves.values() for _, d, _ in eps)
    share = None
    for k, (name, episodes) in enumerate(curves.items()):
        ax = fig.add_subplot(top[0, k], sharey=share)
        share = share or ax
        for steps, dist, ok in episodes:
            ax.plot(steps, dist, color="tab:green" if ok else "0.55", lw=1.4 if ok else 0.9,
                    alpha=0.9 if ok else 0.6, marker="." if ok else None, ms=3)
        ax.axhline(radius, color="k", ls="--", lw=1)
        wins = sum(ok for *_, ok in episodes)
        ax.set_title(f"{name}: {wins} of {len(episodes)} episodes reach the goal", fontsize=9)
        ax.set_xticks(np.arange(0, steps_max + 1, 5))
        ax.tick_params(labelsize=7)
        ax.set_xlim(0, steps_max)
        ax.set_ylim(0, 1.05 * d_max)
        ax.set_xlabel("env step (a block of 5 actions per tick)", fontsize=8)
        if k == 0:
            ax.set_ylabel(f"{target_label} to its goal ({unit})", fontsize=8)
        else:
            ax.tick_params(labelleft=False)
        ax.grid(alpha=0.25)
    handles = [Line2D([], [], color="tab:green", marker=".", label="episode that reaches the goal"),
               Line2D([], [], color="0.55", label="episode that does not"),
               Line2D([], [], color="k", ls="--", label=f"success radius {radius:g} {unit}")]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 1 - 0.2 / fig.get_figheight()),
               ncol=3, fontsize=8, frameon=False)
    for i, (name, cloud, target) in enumerate(scans):
        ax = fig.add_subplot(bottom[i // cols, i % cols], projection="3d")
        ax.computed_zorder = False  # markers are drawn over the scan, not sorted into it
        moving = moving_mask(cloud, sensor)
        plot_scan(ax, cloud, sensor, ground_mask(cloud, sensor, ground_geoms), name, moving=moving & ~target)
        valid = target & ~(cloud == SENTINEL).all(-1)
        if valid.any():
            t = sensor.sensor_to_world(cloud[valid].astype(np.float64))
            ax.scatter(t[:, 0], t[:, 1], t[:, 2], c=TARGET_COLOUR, s=14, linewidths=0, depthshade=False)
        if goal_points is not None:
            g = np.asarray(goal_points).reshape(-1, 3)
            ax.scatter(g[:, 0], g[:, 1], g[:, 2], s=150, marker="*", c="lime", edgecolors="k",
                       linewidths=0.6, depthshade=False)
        ax.set_axis_off()
    scan_key = [Line2D([], [], ls="", marker="o", color=TARGET_COLOUR, label=target_label),
                Line2D([], [], ls="", marker="o", color=MOVING_COLOUR, label="other moving parts (arm)"),
                Line2D([], [], ls="", marker="*", ms=10, color="lime", markeredgecolor="k",
                       label=f"goal position of the {target_label}"),
                Line2D([], [], ls="", marker="o", color=plt.get_cmap("viridis")(0.6),
                       label="static scene, coloured by height")]
    fig.legend(handles=scan_key, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10, y=1 - 0.05 / fig.get_figheight())
    fig.subplots_adjust(left=0.05, right=0.99, top=1 - 0.75 / fig.get_figheight(),
                        bottom=0.35 / fig.get_figheight())
    fig.savefig(path, dpi=90)
    plt.close(fig)
