"""Pictures of scans: a 3-D scatter coloured by height beside the simulator's own view (Figure 1),
and an episode's picture: start, goal and executed scans with the distance to the goal."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_pcjepa.sensor import SENTINEL  # noqa: E402

__all__ = ["plot_scan", "save_scan_png", "save_strip", "save_episode_png", "ground_mask", "moving_mask"]

MOVING_COLOUR = "#d62728"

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


def save_episode_png(path, start: np.ndarray, goal: np.ndarray, executed: list[np.ndarray], sensor,
                     ground_geoms, distances, radius: float, steps_per_scan: int = 5, title: str = "",
                     unit: str = "m", goal_points: np.ndarray | None = None,
                     entity_points: list[np.ndarray] | None = None, distance_every: int = 1) -> None:
    """An episode at a glance: the start and goal scans, the scans after each executed block (moving
    entities in red), and the distance to the goal at every env step against the success radius.

    ``goal_points`` (k, 3) world positions of the goal's target (e.g. where the cube should end up)
    are marked in every panel; ``entity_points``, one (k, 3) array per scan (start, goal, then each
    executed scan), mark where the target entity is in that scan. ``distances`` are taken every
    ``distance_every`` env steps from step 0.
    """
    from matplotlib.ticker import MaxNLocator

    scans = [("start", start), ("goal", goal)] + [(f"after step {steps_per_scan * (i + 1)}", c)
                                                  for i, c in enumerate(executed)]
    cols = min(len(scans), 4)
    rows = -(-len(scans) // cols) + 1
    fig = plt.figure(figsize=(3.2 * cols, 3.0 * rows))
    for i, (name, cloud) in enumerate(scans):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        ax.computed_zorder = False  # markers are drawn over the scan, not sorted into it
        plot_scan(ax, cloud, sensor, ground_mask(cloud, sensor, ground_geoms), name,
                  moving=moving_mask(cloud, sensor))
        if entity_points is not None:
            e = np.asarray(entity_points[i]).reshape(-1, 3)
            ax.scatter(e[:, 0], e[:, 1], e[:, 2], s=110, facecolors="none", edgecolors="k", depthshade=False,
                       linewidths=1.5, label="target entity")
        if goal_points is not None:
            g = np.asarray(goal_points).reshape(-1, 3)
            ax.scatter(g[:, 0], g[:, 1], g[:, 2], s=160, marker="*", c="lime", edgecolors="k",
                       linewidths=0.6, depthshade=False, label="goal position")
        if i == 0 and (entity_points is not None or goal_points is not None):
            ax.legend(fontsize=7, loc="upper left")
        ax.set_axis_off()
    ax = fig.add_subplot(rows, 1, rows)
    d = np.asarray(distances, dtype=float)
    steps = distance_every * np.arange(len(d))
    ax.plot(steps, d, marker=".", color="k", label="distance to the goal")
    ax.axhline(radius, color="tab:green", ls="--", label=f"success radius {radius:g} {unit}")
    hit = np.flatnonzero(d <= radius)
    if hit.size:
        ax.axvline(steps[hit[0]], color="tab:green", alpha=0.4, label=f"within the radius at step {steps[hit[0]]}")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("env step")
    ax.set_ylabel(f"distance ({unit})")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{title}\nred: returns of moving entities; other colours: height", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
