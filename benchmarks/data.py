"""Data speed: collected-and-sensed frames per second with one and two workers (worker start-up
included), window sampling
against what one CPU-preset training step consumes, and bytes per frame.

    python benchmarks/data.py [--episodes 6]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from timing import median_seconds
from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.data.windows import TrainingWindows
from torchrl_pcjepa.models import PointJEPA, preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--scenes", nargs="+", default=["tworoom", "pusht", "reacher", "cube"])
    args = ap.parse_args()
    print("| scene | frames/s, 1 worker | frames/s, 2 workers | bytes/frame | windows/s sampled "
          "| windows/s one training step consumes |")
    print("|---|---|---|---|---|---|")
    for name in args.scenes:
        rates = {}
        with tempfile.TemporaryDirectory() as tmp:
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}"
                t = time.perf_counter()
                ds = collect(name, args.episodes, out, workers=workers, max_steps=100, progress=False)
                rates[workers] = len(ds) / (time.perf_counter() - t)
            size = sum(p.stat().st_size for p in (out / "frames").glob("**/*.memmap")) / ds.meta.capacity
            cfg = preset("cpu", name, action_size=ds.meta.action_dim)
            windows = TrainingWindows(ds, cfg.train.window, "train", cfg.train.batch_size, val_fraction=0.2)
            sample_s = median_seconds(windows.sample, 5)
            model = PointJEPA(cfg)
            batch = windows.sample()
            step_s = median_seconds(lambda: model(batch)["loss"].backward(), 3)
        b = cfg.train.batch_size
        print(f"| {name} | {rates[1]:.0f} | {rates[2]:.0f} | {size:,.0f} | {b / sample_s:.0f} | {b / step_s:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
