"""Latent MPC: the world model as a TorchRL env, planners, goal and history transforms, the MPC policy."""

from torchrl_pcjepa.planning.cem import CEMConfig, LatentCEM
from torchrl_pcjepa.planning.latent_env import LATENT_KEYS, LatentEnv, block_bounds
from torchrl_pcjepa.planning.mpc import (PLANNERS, GoalCloudToLatent, LatentHistory, LatentMPC, TargetToLatent,
                                         make_planner, mpc_env)

__all__ = ["CEMConfig", "LatentCEM", "LATENT_KEYS", "LatentEnv", "block_bounds", "PLANNERS", "GoalCloudToLatent",
           "LatentHistory", "LatentMPC", "TargetToLatent", "make_planner", "mpc_env"]
