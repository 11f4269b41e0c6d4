"""One CEM solve (300 × 30 × H5): our LatentCEM against TorchRL's CEMPlanner on the same LatentEnv.

The paper-size predictor (random weights, with random AdaLN conditioning: an untrained predictor
ignores its actions, which would make every plan cost the same) and the CPU-size Cube model this
project ships (a CPU-size one with random weights where the shipped card no longer loads);
batches of 1 and 8 environments; a history of 1 latent (an episode's first solve) and of 3 (every
later one). Medians over repeats in one run, with the default precision ("auto": bf16 where the
CPU or GPU has fast bf16 units, fp32 elsewhere, printed first), and the terminal cost (under fp32)
of the bf16 plan against the fp32 plan of the same seed.

    python benchmarks/planning.py [--repeats 3] [--iterations 30]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from timing import median_seconds
from torchrl_pcjepa.models import CheckpointError, PointJEPA, load_world_model, preset
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, make_planner
from torchrl_pcjepa.planning.cem import fast_bf16

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "cube-point-lewm-cpu.json"


def _random(size: str) -> LatentEnv:
    jepa = PointJEPA(preset(size, "cube", action_size=5)).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for blk in jepa.predictor.blocks:
            blk.ada[1].weight.copy_(torch.randn(blk.ada[1].weight.shape, generator=g) * 0.02)
    return LatentEnv(jepa, torch.zeros(5), torch.ones(5))


def _models():
    yield "paper (random)", _random("paper")
    try:
        wm = load_world_model(SHIPPED)
    except CheckpointError as err:
        print(f"the shipped model does not load ({err}); timing a CPU-size one with random weights",
              file=sys.stderr)
        yield "cpu (random)", _random("cpu")
        return
    yield "cpu (shipped Cube)", LatentEnv(wm.model, wm.action_mean, wm.action_std)


def _states(env, batch: int, history: int):
    d, a = env.observation_spec["goal_latent"].shape[-1], env.action_spec.shape[-1]
    g = torch.Generator().manual_seed(0)
    tds = []
    for _ in range(batch):
        td = env.initial_state(torch.randn(d, generator=g), torch.randn(d, generator=g))
        td["latent_history"][:history] = torch.randn(history, d, generator=g)
        td["action_history"][:history - 1] = torch.randn(history - 1, a, generator=g)
        tds.append(td.set("history_len", torch.full((1,), history)))
    return tds[0] if batch == 1 else torch.stack(tds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=30)
    args = ap.parse_args()
    print(f"default precision on this CPU: {'bf16' if fast_bf16('cpu') else 'fp32'} (fast bf16 units: "
          f"{fast_bf16('cpu')})")
    print("| predictor | batch | history | ours s/solve | TorchRL CEMPlanner s/solve | ratio "
          "| terminal cost, bf16 / fp32 plan |")
    print("|---|---|---|---|---|---|---|")
    cfg = CEMConfig(iterations=args.iterations)
    bf16_cfg = CEMConfig(iterations=args.iterations, precision="bf16")
    fp32_cfg = CEMConfig(iterations=args.iterations, precision="fp32")
    for name, env in _models():
        for batch in (1, 8):
            for history in (1, 3):
                td = _states(env, batch, history)
                ours = make_planner("ours", env, cfg, seed=0)
                torch.manual_seed(0)  # TorchRL's planner draws from the global generator
                stock = make_planner("torchrl-cem", env, cfg)
                t_ours = median_seconds(lambda: ours(td.clone()), args.repeats)
                t_stock = median_seconds(lambda: stock(td.clone()), args.repeats)
                fp32 = make_planner("ours", env, fp32_cfg, seed=0)
                tdb = td.unsqueeze(0) if batch == 1 else td
                shape = (batch, 1, cfg.horizon, -1)
                plan16 = make_planner("ours", env, bf16_cfg, seed=0)(td.clone())["plan"].reshape(shape)
                plan32 = fp32(td.clone())["plan"].reshape(shape)
                c16 = fp32.terminal_cost(tdb, plan16).mean()
                c32 = fp32.terminal_cost(tdb, plan32).mean()
                print(f"| {name} | {batch} | {history} | {t_ours:.2f} | {t_stock:.2f} "
                      f"| {t_stock / t_ours:.1f}x | {float(c16):.3f} / {float(c32):.3f} |", flush=True)


if __name__ == "__main__":
    main()
