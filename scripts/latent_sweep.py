"""How smoothly a Two-Room model's latent follows the agent: encode scans with the agent moved along
a line in small steps and print the latent distance between neighbouring positions.

    python scripts/latent_sweep.py checkpoints/tworoom-point-lewm-cpu.json [--step 2] [--steps 30]

A latent that a planner can descend moves a little for a small move; jumps as large as the
distance between far-apart positions mean the cost landscape CEM searches is mostly noise.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import load_world_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--start", type=float, nargs=2, default=(40.0, 60.0), help="agent position (arena px)")
    ap.add_argument("--step", type=float, default=2.0, help="px between neighbouring positions, along x")
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    wm = load_world_model(args.ckpt)
    env = make_env(wm.scene, seed=0)
    if wm.scene != "tworoom":
        raise SystemExit(f"{args.ckpt} is a {wm.scene} model; this sweep moves Two-Room's agent")
    state = env.reset()["state"].numpy().copy()
    clouds = []
    for i in range(args.steps + 1):
        state[:] = args.start[0] + i * args.step, args.start[1]
        clouds.append(env.cloud_of(state))
    with torch.no_grad():
        z = wm.model.encode(torch.stack(clouds))
    step = (z[1:] - z[:-1]).norm(dim=-1).numpy()
    far = (z - z[0]).norm(dim=-1).numpy()
    print(f"latent distance between positions {args.step:g} px apart: median {np.median(step):.2f}, "
          f"max {step.max():.2f}; from the first position over {args.steps * args.step:g} px: "
          f"median {np.median(far[1:]):.2f}, max {far.max():.2f}")
    print("neighbours:", " ".join(f"{x:.2f}" for x in step))


if __name__ == "__main__":
    main()
