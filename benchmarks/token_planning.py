"""CEM planning speed of the token world models against Point-LeWM, in one run, on Two-Room.

One environment, a history of one latent (an episode's first solve), the protocol's CEM (300
samples, horizon 5) on each model's LatentEnv. Point-LeWM is the shipped CPU Two-Room model (a
random CPU-size one where the card no longer loads) and Vox-WM at the CPU preset (75 tokens, depth
2) with random weights, which time the same as trained ones; with ``--paper`` also Vox-WM at the
paper preset (270 tokens, depth 6), whose single CEM iteration takes several minutes on a CPU core.
Every model is timed per CEM iteration (median over ``--repeats`` solves of ``--iterations``
iterations); the protocol's 30-iteration solve is that times 30.

    python benchmarks/token_planning.py [--repeats 3] [--iterations 2] [--paper]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from timing import median_seconds
from torchrl_pcjepa.models import CheckpointError, PointJEPA, load_world_model, preset
from torchrl_pcjepa.models.token_wm import TokenWorldModel, fit_canonical_frame, token_preset
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, make_planner

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "tworoom-point-lewm-cpu.json"


def _point_lewm() -> tuple[str, LatentEnv]:
    try:
        wm = load_world_model(SHIPPED)
        return "Point-LeWM cpu (shipped)", LatentEnv(wm.model, wm.action_mean, wm.action_std)
    except CheckpointError as err:
        print(f"the shipped model does not load ({err}); timing a random CPU-size one", file=sys.stderr)
        return "Point-LeWM cpu (random)", LatentEnv(PointJEPA(preset("cpu", "tworoom")).eval(), torch.zeros(2),
                                                    torch.ones(2))


def _vox(size: str) -> tuple[str, LatentEnv]:
    g = torch.Generator().manual_seed(0)
    floor = torch.cat([torch.rand(8, 2000, 2, generator=g) * 4 - 2, torch.full((8, 2000, 1), -1.0)], -1)
    wm = TokenWorldModel(fit_canonical_frame(token_preset(size, "tworoom"), floor)).eval()
    name = f"Vox-WM {size} ({wm.cfg.tokens.cells} tokens, depth {wm.cfg.predictor.depth})"
    return name, LatentEnv(wm, torch.zeros(2), torch.ones(2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--paper", action="store_true", help="also the paper-preset Vox-WM (minutes per iteration)")
    args = ap.parse_args()
    cfg = CEMConfig(iterations=args.iterations, precision="fp32")
    print(f"threads: {torch.get_num_threads()}")
    print("| model | latent values | s/CEM iteration | s/solve (30 iterations) | × Point-LeWM |")
    print("|---|---|---|---|---|")
    base = None
    for name, env in (_point_lewm(), _vox("cpu"), *([_vox("paper")] if args.paper else [])):
        d = env.observation_spec["goal_latent"].shape[-1]
        g = torch.Generator().manual_seed(0)
        td = env.initial_state(torch.randn(d, generator=g), torch.randn(d, generator=g))
        planner = make_planner("ours", env, cfg, seed=0)
        per_iteration = median_seconds(lambda: planner(td.clone()), args.repeats) / args.iterations
        base = base or per_iteration
        print(f"| {name} | {d} | {per_iteration:.3f} | {30 * per_iteration:.1f} | {per_iteration / base:.1f}x |",
              flush=True)


if __name__ == "__main__":
    main()
