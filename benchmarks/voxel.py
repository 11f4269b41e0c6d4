"""Vox-WM token speed: the vectorised tokens against the cell-by-cell reference, in one run.

On real scans of each scene (ground plane and grid fitted from the same scans), prints the median
ms per cloud of :func:`vox_tokens` at batch 1 and 32 and of :func:`reference_vox_tokens` (one cloud),
their ratio, and the largest difference between the two. Fast and reference alternate within each
repeat so they share the machine's load.

    python benchmarks/voxel.py [--repeats 5] [--scenes tworoom cube]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models.voxel import GRID_DIMS, fit_grid, fit_ground_plane, reference_vox_tokens, vox_tokens


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenes", nargs="+", default=["tworoom", "pusht", "reacher", "cube"])
    args = ap.parse_args()
    print(f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.2f} at start\n")
    print("| scene | cells | fast, batch 1 (ms/cloud) | fast, batch 32 (ms/cloud) | reference (ms/cloud) | "
          "ratio (reference / fast batch 1) | max difference |")
    print("|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        env = make_env(scene, seed=0)
        clouds = torch.stack([env.reset()["point_cloud"] for _ in range(32)])
        plane = fit_ground_plane(clouds)
        grid = fit_grid(clouds, plane, GRID_DIMS[scene])
        times = {"one": [], "batch": [], "ref": []}
        for r in range(args.repeats):
            c = clouds[r % 32]
            for key, fn in (("one", lambda: vox_tokens(c, grid, plane)),
                            ("batch", lambda: vox_tokens(clouds, grid, plane)),
                            ("ref", lambda: reference_vox_tokens(c, grid, plane))):
                t = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t)
        med = {k: 1000 * float(np.median(v)) for k, v in times.items()}
        med["batch"] /= 32
        diff = float((vox_tokens(clouds[0], grid, plane) - reference_vox_tokens(clouds[0], grid, plane)).abs().max())
        print(f"| {scene} | {grid.cells} | {med['one']:.1f} | {med['batch']:.1f} | {med['ref']:.1f} | "
              f"{med['ref'] / med['one']:.1f}x | {diff:.1e} |")


if __name__ == "__main__":
    main()
