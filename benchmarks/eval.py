"""Protocol evaluation speed: `pcjepa eval`'s wall time on a fixed set of episodes, per layout.

The shipped Two-Room Point-LeWM and Vox-WM on the same start–goal pairs (a small Two-Room
collection made here, or ``--data``), each evaluated several ways in one run:

- ``--workers`` processes on ``cores // workers`` threads each, one episode at a time: the
  baseline (``evaluate(batch=1)``);
- the same processes each playing ``B`` episodes in lockstep with their CEM solves in one planner
  call, for each ``B`` of ``--batches`` (``evaluate(batch=B)``);
- one process on every core, playing the largest ``B`` in lockstep.

Each row reports the wall time (pool start-up and model loading included, as a user meets them),
the ratio against the baseline, and whether every episode's outcome equals the baseline's. Every
episode is seeded by its own number and, in a batch, draws from its own generator, so outcomes may
differ only where a batched or multi-threaded matrix product sums in another order.

A second table times what batching changes, one CEM iteration's candidate costs
(``plan_cost`` of 300 candidates × 5 blocks from a one-latent history) per environment at batches
of 1 to 8, on one thread and on every core: the median over ``--repeats`` calls, against batch 1.

    python benchmarks/eval.py [--seeds 1,25] [--episodes 10] [--workers 2] [--batches 4,8] [--data FOLDER]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from timing import median_seconds
from torchrl_pcjepa.data.collect import collect
from torchrl_pcjepa.evaluate import EvalConfig, evaluate, parse_seeds
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.workers import usable_cores

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"Point-LeWM": ROOT / "checkpoints" / "tworoom-point-lewm-cpu.json",
          "Vox-WM": ROOT / "checkpoints" / "tworoom-vox-wm-cpu.json"}


def _outcomes(out: Path) -> dict[int, bool]:
    lines = (out / "episodes.jsonl").read_text().splitlines()[1:]
    return {e["episode"]: e["success"] for e in map(json.loads, lines)}


def _timed(data, cfg, ckpt, out: Path, workers: int, threads: int | None, batch: int) -> tuple[float, dict, dict]:
    t = time.perf_counter()
    summary = evaluate(data, cfg, ckpt=ckpt, out=out, workers=workers, progress=False, threads=threads, batch=batch)
    return time.perf_counter() - t, summary, _outcomes(out)


def _plan_cost_rows(name: str, ckpt: Path, cores: int, repeats: int) -> None:
    model = load_world_model(ckpt).model.eval()
    a = model.cfg.predictor.action_dim
    before = torch.get_num_threads()
    for threads in sorted({1, cores}):
        torch.set_num_threads(threads)
        base = None
        for b in (1, 2, 4, 8):
            g = torch.Generator().manual_seed(0)
            args = (torch.randn(b, model.context, model.latent_dim, generator=g),
                    torch.randn(b, model.context, a, generator=g), torch.ones(b, 1, dtype=torch.long),
                    torch.randn(b, 300, 5, a, generator=g), torch.randn(b, model.latent_dim, generator=g))
            with torch.no_grad():
                model.plan_cost(*args)  # warm-up
                per_env = median_seconds(lambda: model.plan_cost(*args), repeats) / b
            base = base or per_env
            print(f"| {name} | {threads} | {b} | {1000 * per_env:.1f} | {base / per_env:.2f}x |", flush=True)
    torch.set_num_threads(before)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,25")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batches", default="4,8", help="comma-separated episodes per planner call to time")
    ap.add_argument("--data", default=None, help="a Two-Room dataset (None: 20 episodes collected here)")
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--repeats", type=int, default=5, help="calls per plan-cost median")
    args = ap.parse_args()
    cores = usable_cores()
    share = max(1, cores // args.workers)
    batches = [int(b) for b in args.batches.split(",")]
    cfg = EvalConfig(seeds=parse_seeds(args.seeds), episodes=args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = args.data
        if data is None:
            data = tmp / "tworoom"
            collect("tworoom", 20, data, seed=0, workers=min(2, cores), progress=False)
        procs = f"{args.workers} processes x {share} thread(s)"
        layouts = [(f"{procs}, batch 1 (baseline)", args.workers, share, 1),
                   *[(f"{procs}, batch {b}", args.workers, share, b) for b in batches],
                   (f"1 process x {cores} threads, batch {max(batches)}", 1, None, max(batches))]
        print(f"{cores} usable cores; {len(cfg.seeds)} seeds x {cfg.episodes} episodes, the protocol's CEM")
        print("| model | layout | wall s | x baseline | success % | episodes equal to the baseline |")
        print("|---|---|---|---|---|---|")
        for name in args.models:
            rows = [(label, *_timed(data, cfg, MODELS[name], tmp / f"{name}-{i}", w, th, b))
                    for i, (label, w, th, b) in enumerate(layouts)]
            base_seconds, reference = rows[0][1], rows[0][3]
            for label, seconds, summary, outcomes in rows:
                same = sum(outcomes[k] == reference[k] for k in reference)
                print(f"| {name} | {label} | {seconds:.1f} | {base_seconds / seconds:.2f}x | {summary['mean']:.1f} "
                      f"| {same}/{len(reference)} |", flush=True)
    print("\n| model | threads | batch | ms per environment, one CEM iteration | x batch 1 |")
    print("|---|---|---|---|---|")
    for name in args.models:
        _plan_cost_rows(name, MODELS[name], cores, args.repeats)


if __name__ == "__main__":
    main()
