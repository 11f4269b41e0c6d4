"""The same latent MPC loop with our CEM, TorchRL's CEMPlanner and TorchRL's MPPIPlanner.

    python examples/swap_planner.py [--ckpt checkpoints/cube-point-lewm-cpu.json] [--iterations 5]

Planners are interchangeable because they share TorchRL's ``MPCPlannerBase`` interface and all read
the same LatentEnv state. TorchRL's planners return one block per solve, so they replan every block.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa import make_env
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.planning import PLANNERS, CEMConfig, LatentEnv, LatentMPC, make_planner, mpc_env

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=str(HERE.parent / "checkpoints" / "cube-point-lewm-cpu.json"))
    ap.add_argument("--iterations", type=int, default=5, help="CEM iterations per solve (paper: 30)")
    ap.add_argument("--blocks", type=int, default=4, help="blocks of 5 actions per episode")
    args = ap.parse_args()
    env = make_env("cube", seed=0)
    wm = load_world_model(args.ckpt, env=env)
    latent = LatentEnv(wm.model, wm.action_mean, wm.action_std)
    for kind in PLANNERS:
        torch.manual_seed(0)  # TorchRL's planners draw from the global generator; ours is seeded 0
        policy = LatentMPC(make_planner(kind, latent, CEMConfig(iterations=args.iterations)))
        menv = mpc_env(env, policy)
        env.set_seed(0)
        td = menv.reset()
        goal = env.scene.goal_state[14:17]
        menv.rollout(args.blocks, policy, tensordict=td, auto_reset=False, break_when_any_done=False)
        dist = np.linalg.norm(env.scene.get_state()[14:17] - goal)
        print(f"{kind:12s} {len(policy.solve_times)} solves, median {np.median(policy.solve_times):.2f} s; "
              f"cube {dist:.3f} m from its target")


if __name__ == "__main__":
    main()
