"""``LatentEnv``: a trained world model as a TorchRL ``ModelBasedEnvBase`` (one step = one predictor call).

State carried in the tensordict: ``latent_history`` (ℓ, D) the context latents (the first
``history_len`` rows valid), ``action_history`` (ℓ, A) the action block executed after each of them
(the last valid row is overwritten by the block being stepped), and ``goal_latent`` (D). The reward
of a step is the decrease of ``Σ_D (z − z_g)²`` from the latest latent to the predicted one; summed
over a horizon it telescopes to ``cost(z_t) − cost(ẑ_{t+H})``, whose first term is the same for every
candidate, so returns rank candidates exactly as the terminal cost does and TorchRL's own
``CEMPlanner`` and ``MPPIPlanner`` run on it unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

__all__ = ["LatentEnv", "LatentStep", "LATENT_KEYS", "block_bounds"]

LATENT_KEYS = ("latent_history", "action_history", "history_len", "goal_latent")


def block_bounds(action_mean: torch.Tensor, action_std: torch.Tensor, frameskip: int = 5):
    """Bounds of z-scored action blocks that keep every raw action inside [-1, 1]."""
    lo = ((-1 - action_mean) / action_std).repeat(frameskip)
    hi = ((1 - action_mean) / action_std).repeat(frameskip)
    return lo.float(), hi.float()


def _valid_len(history_len: torch.Tensor, context: int) -> int:
    n = history_len.reshape(-1)
    if not (n == n[0]).all():
        raise ValueError("every environment of a batch must carry the same history_len")
    n = int(n[0])
    if not 1 <= n <= context:
        raise ValueError(f"history_len must be in [1, {context}], got {n}")
    return n


class LatentStep(nn.Module):
    """One latent transition: append the predicted next latent, slide the window, score it."""

    def __init__(self, jepa) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, latents, actions, history_len, goal, action):
        ctx = latents.shape[-2]
        n = _valid_len(history_len, ctx)
        lead = latents.shape[:-2]
        z = latents.reshape(-1, ctx, latents.shape[-1])[:, :n]
        a = actions.reshape(-1, ctx, actions.shape[-1])[:, :n].clone()
        a[:, -1] = action.reshape(-1, action.shape[-1])
        nxt = self.jepa.predict_last(z, a)
        g = goal.reshape(-1, goal.shape[-1])
        reward = (z[:, -1] - g).square().sum(-1) - (nxt - g).square().sum(-1)
        if not torch.isfinite(reward).all():
            raise FloatingPointError("non-finite latent cost in a LatentEnv step")
        if n < ctx:  # the window grows until it holds `context` latents
            z = torch.cat([z, nxt[:, None], latents.reshape(-1, ctx, latents.shape[-1])[:, n + 1:]], 1)
            a = torch.cat([a, torch.zeros_like(a[:, :1]), actions.reshape(-1, ctx, a.shape[-1])[:, n + 1:]], 1)
            n += 1
        else:
            z = torch.cat([z[:, 1:], nxt[:, None]], 1)
            a = torch.cat([a[:, 1:], torch.zeros_like(a[:, :1])], 1)
        return (z.reshape(*lead, ctx, -1), a.reshape(*lead, ctx, -1),
                torch.full_like(history_len, n), reward.reshape(*lead, 1))


class LatentEnv(ModelBasedEnvBase):
    """A world model's latent dynamics as a TorchRL env with unbatched specs (``batch_locked=False``).

    Args:
        jepa: a :class:`~torchrl_pcjepa.models.PointJEPA` (put in eval mode).
        action_mean, action_std: the dataset's raw action statistics; actions here are z-scored blocks
            of 5 raw actions, bounded so that every raw action stays in [-1, 1].

    Examples:
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> env = LatentEnv(PointJEPA(preset("cpu", "tworoom")).eval(), torch.zeros(2), torch.ones(2))
        >>> td = env.reset(env.fake_tensordict().select(*LATENT_KEYS).apply(torch.zeros_like)
        ...                .set("history_len", torch.ones(1, dtype=torch.int64)))
        >>> env.rand_step(td)["next", "reward"].shape
        torch.Size([1])
    """

    def __init__(self, jepa, action_mean: torch.Tensor, action_std: torch.Tensor,
                 device="cpu") -> None:
        jepa.eval()
        module = TensorDictModule(LatentStep(jepa), in_keys=[*LATENT_KEYS, "action"],
                                  out_keys=["latent_history", "action_history", "history_len", "reward"])
        super().__init__(module, device=device)
        self.jepa = jepa
        ctx, d, a = jepa.context, jepa.cfg.encoder.latent, jepa.cfg.predictor.action_dim
        if action_mean.numel() * 5 != a:
            raise ValueError(f"action statistics of {action_mean.numel()} values do not match the "
                             f"model's blocks of {a} (5 × {a // 5})")
        lo, hi = block_bounds(action_mean, action_std)
        self.action_spec = Bounded(lo, hi, shape=(a,), dtype=torch.float32)
        self.observation_spec = Composite(
            latent_history=Unbounded(shape=(ctx, d)), action_history=Unbounded(shape=(ctx, a)),
            history_len=Unbounded(shape=(1,), dtype=torch.int64), goal_latent=Unbounded(shape=(d,)))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or any(k not in tensordict.keys() for k in LATENT_KEYS):
            raise KeyError(f"LatentEnv.reset needs {list(LATENT_KEYS)} in the input tensordict")
        d = self.observation_spec["goal_latent"].shape[-1]
        if tensordict["goal_latent"].shape[-1] != d:
            raise ValueError(f"goal_latent has {tensordict['goal_latent'].shape[-1]} values, the model's "
                             f"latents have {d}")
        out = tensordict.select(*LATENT_KEYS).clone()
        out.set("done", torch.zeros(*out.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*out.batch_size, 1, dtype=torch.bool))
        return out

    def initial_state(self, latent: torch.Tensor, goal_latent: torch.Tensor) -> TensorDict:
        """The state at the start of an episode: a one-latent context."""
        ctx, a = self.jepa.context, self.jepa.cfg.predictor.action_dim
        lead = latent.shape[:-1]
        hist = torch.zeros(*lead, ctx, latent.shape[-1])
        hist[..., 0, :] = latent
        return TensorDict({"latent_history": hist, "action_history": torch.zeros(*lead, ctx, a),
                           "history_len": torch.ones(*lead, 1, dtype=torch.int64),
                           "goal_latent": goal_latent}, lead)
