"""Grouping speed: the numba FPS and grid ball query against their plain-torch references, same run.

On real scans of Push-T (K=256 centres, 0.18 m balls) and Cube (K=512, 0.03 m), at batch 1 and 32,
prints the median ms per cloud of FPS, ball query and both (the grouping stage), fast and reference,
their ratio, and whether both gave identical indices; then ``group()`` end to end (packing and
gathering included). Fast and reference alternate within each repeat so they share the machine's load.

    python benchmarks/grouping.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models.grouping import (ball_query, farthest_point_sample, group, pack_valid,
                                            reference_ball_query, reference_fps)

CONFIGS = [("pusht", 256, 0.18), ("cube", 512, 0.03)]  # scene, centres, ball radius (m); docs/models.md
BATCHES = (1, 32)


def scans(scene: str, count: int) -> torch.Tensor:
    """``count`` scans of fresh tasks, (count, 10000, 3) with misses at the sentinel."""
    env = make_env(scene, seed=0)
    return torch.stack([env.reset()["point_cloud"] for _ in range(count)])


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def bench(clouds: torch.Tensor, k: int, radius: float, repeats: int) -> dict:
    """Median seconds per cloud of each stage, fast and reference, and whether their indices agree."""
    points, lengths = pack_valid(clouds)
    fast = (lambda: farthest_point_sample(points, lengths, k),
            lambda c: ball_query(points, lengths, c, radius))
    ref = (lambda: reference_fps(points, lengths, k),
           lambda c: reference_ball_query(points, lengths, c, radius))
    for fps, bq in (fast, ref):  # warm up: numba compiles or loads its cache
        bq(fps())
    times = {name: [] for name in ("fast_fps", "fast_bq", "ref_fps", "ref_bq", "group")}
    agree = True
    for _ in range(repeats):
        results = []
        for name, (fps, bq) in (("fast", fast), ("ref", ref)):
            centres, t_fps = _timed(fps)
            nbr, t_bq = _timed(lambda: bq(centres))
            times[f"{name}_fps"].append(t_fps)
            times[f"{name}_bq"].append(t_bq)
            results.append((centres, nbr))
        (fc, fn), (rc, rn) = results
        agree &= torch.equal(fc, rc) and torch.equal(fn, rn)
        times["group"].append(_timed(lambda: group(clouds, k, radius))[1])
    for name in ("fast", "ref"):
        times[f"{name}_total"] = np.add(times[f"{name}_fps"], times[f"{name}_bq"])
    per_cloud = {name: float(np.median(t)) / len(clouds) for name, t in times.items()}
    return {**per_cloud, "agree": agree, "valid": (int(lengths.min()), int(lengths.max()))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"torch threads {torch.get_num_threads()}, numba threads {numba.get_num_threads()}\n")
    print("| scene | K | radius (m) | batch | valid points | stage | fast ms/cloud | reference ms/cloud "
          "| ratio | identical |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    ends = []
    for scene, k, radius in CONFIGS:
        clouds = scans(scene, max(BATCHES))
        for batch in BATCHES:
            r = bench(clouds[:batch], k, radius, args.repeats)
            lo, hi = r["valid"]
            for stage, label in (("fps", "FPS"), ("bq", "ball query"), ("total", "FPS + ball query")):
                f, ref = 1e3 * r[f"fast_{stage}"], 1e3 * r[f"ref_{stage}"]
                print(f"| {scene} | {k} | {radius} | {batch} | {lo}–{hi} | {label} | {f:.2f} | {ref:.2f} "
                      f"| {ref / f:.1f}× | {'yes' if r['agree'] else 'NO'} |")
            ends.append((scene, batch, 1e3 * r["group"]))
    print("\n| scene | batch | `group()` end to end, ms/cloud |\n|---|---|---|")
    for scene, batch, ms in ends:
        print(f"| {scene} | {batch} | {ms:.2f} |")


if __name__ == "__main__":
    main()
