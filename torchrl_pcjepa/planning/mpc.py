"""Latent MPC on a real point-cloud env, through TorchRL transforms and a planner module.

    env = TransformedEnv(PointCloudEnv, Compose(
        MultiAction(reward_aggregation="sum"),   # one outer step = one block of 5 raw actions
        LatentHistory(wm),                      # the context window of latents and blocks
        GoalCloudToLatent(wm)))                 # goal_latent from the goal cloud, on reset
    policy = LatentMPC(planner, wm)             # plans with any MPCPlannerBase on a LatentEnv

The planner reads only ``latent_history``, ``action_history``, ``history_len`` and ``goal_latent``; it
never knows which transform wrote the goal latent. A planner that returns its whole ``plan`` (ours)
is executed for ``receding`` blocks before replanning (SPEC §8: 5 blocks = 25 env steps); TorchRL's
planners return one block, so they replan every block.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, MultiAction, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.modules import ValueOperator
from torchrl.modules.planners import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from torchrl_pcjepa.planning.cem import CEMConfig, LatentCEM
from torchrl_pcjepa.planning.latent_env import LATENT_KEYS, LatentEnv

__all__ = ["GoalCloudToLatent", "LatentHistory", "LatentMPC", "make_planner", "mpc_env", "PLANNERS"]

PLANNERS = ("ours", "torchrl-cem", "mppi")


def _encode(jepa, cloud: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return jepa.encode(cloud)


class GoalCloudToLatent(Transform):
    """Encodes ``goal_point_cloud`` into ``goal_latent`` on reset and keeps it through the episode."""

    def __init__(self, jepa) -> None:
        super().__init__(in_keys=["goal_point_cloud"], out_keys=["goal_latent"])
        self.jepa = jepa
        self._goal = None

    def _reset(self, tensordict, tensordict_reset):
        self._goal = _encode(self.jepa, tensordict_reset["goal_point_cloud"])
        return tensordict_reset.set("goal_latent", self._goal)

    def _call(self, next_tensordict):
        return next_tensordict.set("goal_latent", self._goal)

    def transform_observation_spec(self, spec):
        spec["goal_latent"] = Unbounded(shape=(*spec.shape, self.jepa.cfg.encoder.latent))
        return spec


class LatentHistory(Transform):
    """Keeps the last ``context`` latents (one per outer step) and the z-scored blocks between them.

    Reads the executed block from ``action_block`` (written by :class:`LatentMPC` beside the raw
    actions it hands to ``MultiAction``).
    """

    def __init__(self, jepa) -> None:
        super().__init__(in_keys=["point_cloud"], out_keys=list(LATENT_KEYS[:3]))
        self.jepa = jepa
        self.ctx, self.dim, self.adim = jepa.context, jepa.cfg.encoder.latent, jepa.cfg.predictor.action_dim

    def _reset(self, tensordict, tensordict_reset):
        z = _encode(self.jepa, tensordict_reset["point_cloud"])
        lead = z.shape[:-1]
        hist = torch.zeros(*lead, self.ctx, self.dim)
        hist[..., 0, :] = z
        return tensordict_reset.update({"latent_history": hist,
                                        "action_history": torch.zeros(*lead, self.ctx, self.adim),
                                        "history_len": torch.ones(*lead, 1, dtype=torch.int64)})

    def _step(self, tensordict, next_tensordict):
        z = _encode(self.jepa, next_tensordict["point_cloud"])
        hist, acts = tensordict["latent_history"].clone(), tensordict["action_history"].clone()
        n = int(tensordict["history_len"].reshape(-1)[0])
        acts[..., n - 1, :] = tensordict["action_block"]
        if n < self.ctx:
            hist[..., n, :] = z
            n += 1
        else:
            hist = torch.cat([hist[..., 1:, :], z.unsqueeze(-2)], -2)
            acts = torch.cat([acts[..., 1:, :], torch.zeros_like(acts[..., :1, :])], -2)
        return next_tensordict.update({"latent_history": hist, "action_history": acts,
                                       "history_len": torch.full_like(tensordict["history_len"], n)})

    def transform_observation_spec(self, spec):
        spec["latent_history"] = Unbounded(shape=(*spec.shape, self.ctx, self.dim))
        spec["action_history"] = Unbounded(shape=(*spec.shape, self.ctx, self.adim))
        spec["history_len"] = Unbounded(shape=(*spec.shape, 1), dtype=torch.int64)
        return spec


def mpc_env(env, jepa) -> TransformedEnv:
    """The real env with block execution, the latent context window and the goal latent."""
    return TransformedEnv(env, Compose(MultiAction(reward_aggregation="sum"), LatentHistory(jepa),
                                       GoalCloudToLatent(jepa)))


class LatentMPC(TensorDictModuleBase):
    """A policy: plans action blocks with ``planner`` and writes the raw actions of the next block.

    Writes ``action`` (5, A) raw actions in [-1, 1] for ``MultiAction`` and ``action_block`` (5·A,)
    z-scored. Records the seconds of each solve in ``solve_times``.
    """

    def __init__(self, planner, action_mean: torch.Tensor, action_std: torch.Tensor,
                 receding: int = 5) -> None:
        super().__init__()
        self.planner, self.receding = planner, receding
        self.mean, self.std = action_mean.float(), action_std.float()
        self.in_keys, self.out_keys = list(LATENT_KEYS), ["action", "action_block"]
        self.solve_times: list[float] = []
        self._plan, self._next = None, 0

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: drop the plan; ``seed`` reseeds a planner that owns its generator."""
        self._plan, self._next = None, 0
        if isinstance(self.planner, LatentCEM):
            self.planner.reset(seed)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self._plan is None or self._next >= min(self.receding, self._plan.shape[-2]):
            t0 = time.perf_counter()
            out = self.planner(td.select(*LATENT_KEYS).clone())
            self.solve_times.append(time.perf_counter() - t0)
            plan = out.get("plan", None)
            self._plan = plan if plan is not None else out["action"].unsqueeze(-2)
            self._next = 0
        block = self._plan[..., self._next, :]
        self._next += 1
        raw = (block.reshape(*block.shape[:-1], 5, -1) * self.std + self.mean).clamp(-1, 1)
        return td.set("action_block", block).set("action", raw)


def make_planner(kind: str, env: LatentEnv, cfg: CEMConfig | None = None, seed: int = 0,
                 mppi_temperature: float = 0.05):
    """``ours`` (:class:`LatentCEM`), ``torchrl-cem`` (TorchRL's ``CEMPlanner``) or ``mppi``
    (TorchRL's ``MPPIPlanner`` with the summed latent reward as advantage), on the same settings."""
    cfg = cfg or CEMConfig()
    if kind == "ours":
        return LatentCEM(env, cfg, seed=seed)
    torch.manual_seed(seed)  # TorchRL's planners draw from the global generator
    if kind == "torchrl-cem":
        return CEMPlanner(env, cfg.horizon, cfg.iterations, cfg.samples, cfg.top_k)
    if kind == "mppi":
        # A zero value and λ = γ = 1 make the advantage of the first step the summed reward, which
        # telescopes to minus the terminal cost plus a constant.
        value = ValueOperator(_ZeroValue(), in_keys=["goal_latent"])
        adv = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value)
        return MPPIPlanner(env, adv, mppi_temperature, cfg.horizon, cfg.iterations, cfg.samples, cfg.top_k)
    raise ValueError(f"unknown planner {kind!r}; valid: {', '.join(PLANNERS)}")


class _ZeroValue(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*x.shape[:-1], 1, device=x.device)
