"""``LatentEnv``: a trained world model as a TorchRL ``ModelBasedEnvBase`` (one step = one predictor call).

State carried in the tensordict: the context window (``latent_history``, ``action_history``,
``history_len``, see :mod:`~torchrl_pcjepa.planning.window`) and ``goal_latent`` (D). A step is a
``TensorDictSequential`` over named keys: record the action block in the window, predict the next
latent with the model's :meth:`~torchrl_pcjepa.models.PointJEPA.predictor_module`, score it, slide
the window. The reward of a step is the decrease of the model's
:meth:`~torchrl_pcjepa.models.PointJEPA.goal_cost` from the newest latent to the predicted one;
summed over a horizon it telescopes to ``cost(z_t) − cost(ẑ_{t+H})``, whose first term is the same
for every candidate, so returns rank candidates exactly as the terminal cost does and TorchRL's own
``CEMPlanner`` and ``MPPIPlanner`` run on it unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from torchrl_pcjepa.planning.window import WINDOW_KEYS, append, newest, record_action, start

__all__ = ["LatentEnv", "LATENT_KEYS", "block_bounds"]

LATENT_KEYS = (*WINDOW_KEYS, "goal_latent")


def block_bounds(action_mean: torch.Tensor, action_std: torch.Tensor, frameskip: int):
    """Bounds of z-scored action blocks that keep every raw action inside [-1, 1]."""
    lo = ((-1 - action_mean) / action_std).repeat(frameskip)
    hi = ((1 - action_mean) / action_std).repeat(frameskip)
    return lo.float(), hi.float()


class _GoalProgress(nn.Module):
    """The reward of a latent step: how much closer to the goal the predicted latent is."""

    def __init__(self, jepa) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, latent_history, history_len, next_latent, goal_latent):
        now = newest(latent_history, history_len)
        reward = self.jepa.goal_cost(now, goal_latent) - self.jepa.goal_cost(next_latent, goal_latent)
        if not torch.isfinite(reward).all():
            raise FloatingPointError("non-finite latent cost in a LatentEnv step")
        return reward.unsqueeze(-1)


class LatentEnv(ModelBasedEnvBase):
    """A world model's latent dynamics as a TorchRL env with unbatched specs (``batch_locked=False``).

    Args:
        jepa: a :class:`~torchrl_pcjepa.models.PointJEPA` (put in eval mode).
        action_mean, action_std: the dataset's raw action statistics; actions here are z-scored blocks
            of ``cfg.predictor.frameskip`` raw actions, bounded so that every raw action stays in [-1, 1].
        device: where the latent tensors live; by default the model's device.

    ``reset()`` starts from the state keys of the input tensordict (a planner's starting point,
    e.g. :meth:`initial_state`); keys it lacks take a default, a one-latent window of zeros and a
    zero goal.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> env = LatentEnv(PointJEPA(preset("cpu", "tworoom")).eval(), torch.zeros(2), torch.ones(2))
        >>> check_env_specs(env)
        >>> td = env.reset(env.initial_state(torch.randn(96), torch.randn(96)))
        >>> td = env.rand_step(td)
        >>> td["next", "reward"].shape, td["next", "history_len"].item()
        (torch.Size([1]), 2)
    """

    def __init__(self, jepa, action_mean: torch.Tensor, action_std: torch.Tensor, device=None) -> None:
        jepa.eval()
        p = jepa.cfg.predictor
        if action_mean.numel() * p.frameskip != p.action_dim:
            raise ValueError(f"action statistics of {action_mean.numel()} values do not match the model's "
                             f"blocks of {p.action_dim} ({p.frameskip} × {p.action_dim // p.frameskip})")
        world_model = TensorDictSequential(
            TensorDictModule(record_action, in_keys=["action_history", "history_len", "action"],
                             out_keys=["action_history"]),
            jepa.predictor_module(),
            TensorDictModule(_GoalProgress(jepa), in_keys=["latent_history", "history_len", "next_latent",
                                                           "goal_latent"], out_keys=["reward"]),
            TensorDictModule(append, in_keys=[*WINDOW_KEYS, "next_latent"], out_keys=list(WINDOW_KEYS)))
        super().__init__(world_model, device=device or next(jepa.parameters()).device)
        self.jepa, self.frameskip = jepa, p.frameskip
        self.register_buffer("action_mean", action_mean.float().to(self.device))
        self.register_buffer("action_std", action_std.float().to(self.device))
        ctx, d, a = jepa.context, jepa.latent_dim, p.action_dim
        lo, hi = block_bounds(self.action_mean, self.action_std, self.frameskip)
        self.action_spec = Bounded(lo, hi, shape=(a,), dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(
            latent_history=Unbounded(shape=(ctx, d)), action_history=Unbounded(shape=(ctx, a)),
            history_len=Bounded(1, ctx, shape=(1,), dtype=torch.int64), goal_latent=Unbounded(shape=(d,)),
            device=self.device)
        self.reward_spec = Unbounded(shape=(1,), device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = () if tensordict is None else tensordict.batch_size
        d = self.observation_spec["goal_latent"].shape[-1]
        zeros = torch.zeros(*batch, d, device=self.device)
        out = self.initial_state(zeros, zeros)
        if tensordict is not None:
            given = tensordict.select(*LATENT_KEYS, strict=False)
            if "goal_latent" in given.keys() and given["goal_latent"].shape[-1] != d:
                raise ValueError(f"goal_latent has {given['goal_latent'].shape[-1]} values, the model's "
                                 f"latents have {d}")
            out.update(given.to(self.device))
        self._check_history_len(out["history_len"])
        false = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        return out.set("done", false).set("terminated", false.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_history_len(tensordict["history_len"])  # before it indexes the window
        return super()._step(tensordict)

    def _check_history_len(self, history_len: torch.Tensor) -> None:
        ctx = self.jepa.context
        if history_len.numel() and (history_len.min() < 1 or history_len.max() > ctx):
            raise ValueError(f"history_len must be in [1, {ctx}], got {history_len.unique().tolist()}")

    def initial_state(self, latent: torch.Tensor, goal_latent: torch.Tensor) -> TensorDict:
        """The state at the start of an episode: a one-latent window and the goal."""
        latent, goal_latent = latent.to(self.device), goal_latent.to(self.device)
        return TensorDict({**start(latent, self.jepa.context, self.action_spec.shape[-1]),
                           "goal_latent": goal_latent}, latent.shape[:-1], device=self.device)

    def raw_actions(self, block: torch.Tensor) -> torch.Tensor:
        """z-scored blocks ``(…, frameskip·A)`` → the raw actions ``(…, frameskip, A)`` they stand for,
        clamped to the envs' action box [-1, 1]."""
        raw = block.reshape(*block.shape[:-1], self.frameskip, -1)
        return (raw * self.action_std.to(block.device) + self.action_mean.to(block.device)).clamp(-1, 1)
