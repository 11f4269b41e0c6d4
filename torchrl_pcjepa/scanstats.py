"""Scan statistics: how much of each frame is ground, moving entities, or nothing (paper Table 1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs import Scene
from torchrl_pcjepa.sensor import RangeSensor
from torchrl_pcjepa.progress import progress_bar

__all__ = ["ScanStats", "PAPER_TABLE1", "frame_shares", "scene_scan_stats", "dataset_scan_stats",
           "format_table", "format_dataset_table"]

# Paper Table 1: ground share %, moving returns %, misses per frame.
PAPER_TABLE1 = {
    "cube": (79.0, 15.0, 140),
    "tworoom": (80.0, 0.3, 2000),
    "pusht": (98.0, 0.5, 2000),
    "reacher": (97.0, 2.0, 14),
}


@dataclass
class ScanStats:
    """Means over frames: shares are of the returns (hits), misses are per frame."""

    name: str
    frames: int
    ground_share: float
    moving_share: float
    misses: float

    def row(self) -> list[str]:
        paper = PAPER_TABLE1.get(self.name, (float("nan"),) * 3)
        return [self.name, str(self.frames), f"{100 * self.ground_share:.1f}", f"{paper[0]:.0f}",
                f"{100 * self.moving_share:.2f}", f"{paper[1]:.1f}", f"{self.misses:.0f}",
                f"{paper[2]:.0f}"]


def frame_shares(geom: np.ndarray, ground: np.ndarray, moving: np.ndarray) -> tuple[float, float, int]:
    """(ground share, moving share, misses) of one frame from its per-ray geom ids."""
    hit = geom >= 0
    n = max(int(hit.sum()), 1)
    ids = geom[hit]
    return float(np.isin(ids, ground).sum() / n), float(moving[ids].sum() / n), int((~hit).sum())


def scene_scan_stats(scene: Scene, sensor: RangeSensor, frames: int = 300, seed: int = 0,
                     progress: bool = True) -> ScanStats:
    """Statistics over ``frames`` frames of random tasks, each a random number of random steps in."""
    rng = np.random.default_rng(seed)
    ground = np.asarray(scene.ground_geoms)
    rows = []
    for _ in progress_bar(range(frames), desc=f"scanning {scene.name}", disable=not progress):
        start, goal = scene.sample_task(rng)
        scene.reset_to(start, goal)
        for _ in range(int(rng.integers(0, 40))):
            scene.step(rng.uniform(-1, 1, scene.action_dim))
        rows.append(frame_shares(sensor.cast(scene.pose(scene.get_state())).geom, ground,
                                 sensor.moving))
    g, m, miss = np.asarray(rows).mean(0)
    return ScanStats(scene.name, frames, g, m, miss)


def dataset_scan_stats(ds, max_frames: int = 2000) -> tuple[ScanStats, dict]:
    """Table 1 for a dataset folder: scan statistics over evenly spaced frames, and episode counts.

    A recorded range image holds no geom ids, but the sensor's static scan does: a return nearer
    than the static scene's along its ray lies on a moving entity, any other lies on the static
    geom the ray meets, ground or not.
    """
    from envs import make_scene

    scene = make_scene(ds.scene)
    sensor = ds.sensor(scene.model)
    static_dist, static_geom = sensor.static_scan()
    is_ground = np.isin(static_geom, scene.ground_geoms)
    rows = np.linspace(0, len(ds) - 1, min(max_frames, len(ds))).round().astype(int)
    ranges = ds.frames["ranges"][rows].numpy().astype(np.float64)
    hit = ranges >= 0
    moving = hit & ((static_dist < 0) | (ranges < static_dist - 1e-4))
    ground = hit & ~moving & is_ground
    n_hit = np.maximum(hit.sum(1), 1)
    stats = ScanStats(ds.scene, len(rows), float(np.mean(ground.sum(1) / n_hit)),
                      float(np.mean(moving.sum(1) / n_hit)), float(np.mean((~hit).sum(1))))
    lengths = [n for _, n, _ in ds.meta.episodes]
    done = [ok for _, _, ok in ds.meta.episodes if ok is not None]
    counts = {"episodes": len(lengths), "frames": len(ds), "length": f"{min(lengths)}-{max(lengths)}",
              "reached goal": f"{100 * np.mean(done):.0f} %" if done else "n/a"}
    return stats, counts


def format_dataset_table(stats: ScanStats, counts: dict) -> str:
    """Markdown: the dataset's episodes and frames, then its scan statistics beside the paper's."""
    head = "| " + " | ".join(counts) + " |\n|" + "---|" * len(counts) + "\n| " + \
        " | ".join(str(v) for v in counts.values()) + " |"
    return head + "\n\n" + format_table([stats])


def format_table(stats: list[ScanStats]) -> str:
    """A markdown table of our statistics beside the paper's."""
    head = ["scene", "frames", "ground %", "paper", "moving %", "paper", "misses/frame", "paper"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(s.row()) + " |" for s in stats]
    return "\n".join(lines)
