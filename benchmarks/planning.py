"""One CEM solve (300 × 30 × H5): our LatentCEM against TorchRL's CEMPlanner on the same LatentEnv.

Paper-size and CPU-size predictors, batch of 1 and of 8 environments, medians over repeats in one
run; also the terminal cost our bf16 plan reaches against the fp32 plan of the same seed.

    python benchmarks/planning.py [--repeats 3] [--iterations 30]
"""

from __future__ import annotations

import argparse

import torch

from timing import median_seconds
from torchrl_pcjepa.models import PointJEPA, preset
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, make_planner


def _states(env, batch: int):
    d = env.observation_spec["goal_latent"].shape[-1]
    g = torch.Generator().manual_seed(0)
    td = torch.stack([env.initial_state(torch.randn(d, generator=g), torch.randn(d, generator=g))
                      for _ in range(batch)])
    return td[0] if batch == 1 else td


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=30)
    args = ap.parse_args()
    print("| predictor | batch | ours s/solve | TorchRL CEMPlanner s/solve | ratio | bf16 / fp32 terminal cost |")
    print("|---|---|---|---|---|---|")
    for size in ("paper", "cpu"):
        jepa = PointJEPA(preset(size, "tworoom")).eval()
        env = LatentEnv(jepa, torch.zeros(2), torch.ones(2))
        cfg = CEMConfig(iterations=args.iterations)
        for batch in (1, 8):
            td = _states(env, batch)
            ours = make_planner("ours", env, cfg, seed=0)
            stock = make_planner("torchrl-cem", env, cfg, seed=0)
            t_ours = median_seconds(lambda: ours(td.clone()), args.repeats)
            t_stock = median_seconds(lambda: stock(td.clone()), args.repeats)
            fp32 = make_planner("ours", env, CEMConfig(iterations=args.iterations, precision="fp32"), seed=0)
            tdb = td.unsqueeze(0) if batch == 1 else td
            plan16 = make_planner("ours", env, cfg, seed=0)(td.clone())["plan"].reshape(batch, 1, 5, -1)
            plan32 = fp32(td.clone())["plan"].reshape(batch, 1, 5, -1)
            c16 = fp32.terminal_cost(tdb, plan16).mean()
            c32 = fp32.terminal_cost(tdb, plan32).mean()
            print(f"| {size} | {batch} | {t_ours:.2f} | {t_stock:.2f} | {t_stock / t_ours:.1f}x "
                  f"| {float(c16):.3f} / {float(c32):.3f} |", flush=True)


if __name__ == "__main__":
    main()
