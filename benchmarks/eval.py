"""Protocol evaluation speed: `pcjepa eval`'s wall time on a fixed set of episodes, per process layout.

The shipped Two-Room Point-LeWM and Vox-WM on the same start–goal pairs (a small Two-Room
collection made here, or ``--data``), each evaluated three ways in one run:

- one process on torch's default threads (every core);
- ``--workers`` processes on torch's default threads each, as evaluation ran before workers were
  given their share of the cores (``workers`` × cores threads on the machine);
- ``--workers`` processes on ``cores // workers`` threads each, what ``evaluate`` does today.

Each row reports the wall time (pool start-up and model loading included, as a user meets them),
the ratio against the earlier layout, and whether every episode's outcome equals the
one-process run's. Every episode is seeded by its own number, so outcomes may differ only where a
different thread count sums a matrix product in another order.

    python benchmarks/eval.py [--seeds 1,25] [--episodes 3] [--workers 2] [--data FOLDER]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.evaluate import EvalConfig, evaluate, parse_seeds
from torchrl_pcjepa.workers import usable_cores

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"Point-LeWM": ROOT / "checkpoints" / "tworoom-point-lewm-cpu.json",
          "Vox-WM": ROOT / "checkpoints" / "tworoom-vox-wm-cpu.json"}


def _outcomes(out: Path) -> dict[int, bool]:
    lines = (out / "episodes.jsonl").read_text().splitlines()[1:]
    return {e["episode"]: e["success"] for e in map(json.loads, lines)}


def _timed(data, cfg, ckpt, out: Path, workers: int, threads: int | None) -> tuple[float, dict, dict]:
    t = time.perf_counter()
    summary = evaluate(data, cfg, ckpt=ckpt, out=out, workers=workers, progress=False, threads=threads)
    return time.perf_counter() - t, summary, _outcomes(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,25")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--data", default=None, help="a Two-Room dataset (None: 20 episodes collected here)")
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    args = ap.parse_args()
    cores = usable_cores()
    cfg = EvalConfig(seeds=parse_seeds(args.seeds), episodes=args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = args.data
        if data is None:
            data = tmp / "tworoom"
            collect("tworoom", 20, data, seed=0, workers=min(2, cores), progress=False)
        layouts = [("1 process, default threads", 1, None),
                   (f"{args.workers} processes, default threads each (earlier)", args.workers, cores),
                   (f"{args.workers} processes, {max(1, cores // args.workers)} thread(s) each (today)",
                    args.workers, max(1, cores // args.workers))]
        print(f"{cores} usable cores; {len(cfg.seeds)} seeds x {cfg.episodes} episodes, the protocol's CEM")
        print("| model | layout | wall s | × earlier | success % | episodes equal to 1 process |")
        print("|---|---|---|---|---|---|")
        for name in args.models:
            rows = [(label, *_timed(data, cfg, MODELS[name], tmp / f"{name}-{i}", w, th))
                    for i, (label, w, th) in enumerate(layouts)]
            reference, earlier = rows[0][3], rows[1][1]
            for label, seconds, summary, outcomes in rows:
                same = sum(outcomes[k] == reference[k] for k in reference)
                print(f"| {name} | {label} | {seconds:.1f} | {earlier / seconds:.2f}x | {summary['mean']:.1f} "
                      f"| {same}/{len(reference)} |", flush=True)


if __name__ == "__main__":
    main()
