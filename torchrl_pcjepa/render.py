"""Pictures of scans: a 3-D scatter coloured by height beside the simulator's own view (Figure 1)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_pcjepa.sensor import SENTINEL  # noqa: E402

__all__ = ["plot_scan", "save_scan_png", "save_strip"]

TITLES = {"tworoom": "Two-Room", "pusht": "Push-T", "reacher": "Reacher3D", "cube": "OGBench Cube"}


def plot_scan(ax, cloud_sensor: np.ndarray, sensor, ground: np.ndarray | None = None,
              title: str = "") -> None:
    """Scatter a sensor-frame cloud in world coordinates on a 3-D axis, coloured by world height.

    With a per-ray ``ground`` mask the view is cropped to the entities and the floor around them,
    since far ground returns would otherwise shrink the scene to a few pixels.
    """
    valid = ~(cloud_sensor == SENTINEL).all(-1)
    pts = sensor.sensor_to_world(cloud_sensor[valid].astype(np.float64))
    is_ground = np.zeros(len(pts), bool) if ground is None else ground[valid]
    if (~is_ground).sum() > 10:
        things = pts[~is_ground]
        centre = (things.min(0) + things.max(0)) / 2
        half = 0.6 * (things.max(0) - things.min(0))[:2].max() + 0.05
        keep = (np.abs(pts[:, :2] - centre[:2]) <= half).all(1)
        pts, is_ground = pts[keep], is_ground[keep]
    # Entities are drawn larger than the floor so that a small pusher or agent stays visible.
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], cmap="viridis",
               s=np.where(is_ground, 1.5, 6.0), linewidths=0)
    lo, hi = pts.min(0), pts.max(0)
    # Heights are exaggerated (at least a third of the widest extent) so entities stand out.
    ax.set_box_aspect(np.maximum(hi - lo, 0.33 * (hi - lo).max()))
    eye = sensor.origin
    # Seen from the sensor's side, turned 30° so that heights read as heights.
    ax.view_init(elev=35, azim=float(np.degrees(np.arctan2(eye[1], eye[0]))) + 30)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{title}  ({int(valid.sum())} returns, {int((~valid).sum())} misses)", fontsize=9)


def save_scan_png(path, panels: list[tuple]) -> None:
    """One row per scene: ``(name, simulator RGB or None, sensor-frame cloud, sensor, ground mask)``."""
    fig = plt.figure(figsize=(9, 4 * len(panels)))
    for row, (name, rgb, cloud, sensor, ground) in enumerate(panels):
        title = TITLES.get(name, name)
        if rgb is not None:
            ax = fig.add_subplot(len(panels), 2, 2 * row + 1)
            ax.imshow(rgb)
            ax.set_title(f"{title}: simulator view", fontsize=9)
            ax.axis("off")
        ax3 = fig.add_subplot(len(panels), 2, 2 * row + 2, projection="3d")
        plot_scan(ax3, cloud, sensor, ground, f"{title}: range scan")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
