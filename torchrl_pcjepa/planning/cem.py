"""``LatentCEM``: the paper's CEM (SPEC §8) as a TorchRL ``MPCPlannerBase``, computed directly.

Same ``forward`` and keys as TorchRL's ``CEMPlanner`` (it writes ``action``, the first block, and
``plan``, all of them), so the two are swappable. Instead of stepping a tensordict per candidate it
rolls the predictor out on every candidate of every environment of a batch at once, by default with
a bfloat16 copy of the model made once (no per-call weight casts; the plans' terminal costs match
fp32's, see the planning benchmark), through
:meth:`~torchrl_pcjepa.models.PointJEPA.rollout_candidates`, which computes what candidates share
once.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.modules.planners import MPCPlannerBase

from torchrl_pcjepa.planning.latent_env import LatentEnv, _valid_len

__all__ = ["CEMConfig", "LatentCEM"]


@dataclass
class CEMConfig:
    """SPEC §8: 300 samples, 30 iterations, top 30, horizon 5, N(0, 1) start, sample 0 the mean.

    ``clip``: keep candidates inside the z-scored image of the raw action box. The paper's CEM
    (stable-worldmodel's) never clips, so the default does not; either way :class:`LatentMPC`
    clamps the raw actions it hands the env to [-1, 1], the envs' action spec.
    """

    samples: int = 300
    iterations: int = 30
    top_k: int = 30
    horizon: int = 5
    init_std: float = 1.0
    precision: str = "bf16"  # or "fp32": the dtype of the rollouts
    clip: bool = False
    mppi_temperature: float | None = None  # None: elites refit by their plain mean and std
    warm_start: bool = False


class LatentCEM(MPCPlannerBase):
    """Cross-entropy planning in a :class:`LatentEnv`'s latent space.

    Examples:
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> env = LatentEnv(PointJEPA(preset("cpu", "tworoom")).eval(), torch.zeros(2), torch.ones(2))
        >>> planner = LatentCEM(env, CEMConfig(samples=16, iterations=2, top_k=4), seed=0)
        >>> td = env.initial_state(torch.zeros(96), torch.ones(96))
        >>> planner(td)["plan"].shape
        torch.Size([5, 10])
    """

    def __init__(self, env: LatentEnv, cfg: CEMConfig | None = None, seed: int = 0) -> None:
        super().__init__(env=env, action_key="action")
        self.cfg = cfg or CEMConfig()
        if not 1 <= self.cfg.top_k <= self.cfg.samples:
            raise ValueError(f"top_k must be in [1, samples], got {self.cfg.top_k}")
        if self.cfg.top_k < 2 and self.cfg.mppi_temperature is None:
            raise ValueError("top_k = 1 leaves no spread to refit the std from; use top_k >= 2")
        self.generator = torch.Generator().manual_seed(seed)
        self._warm: torch.Tensor | None = None
        self.jepa = env.jepa
        self._rollout_model = (copy.deepcopy(env.jepa).to(torch.bfloat16).eval()
                               if self.cfg.precision == "bf16" else env.jepa)
        self.low, self.high = env.action_spec.space.low, env.action_spec.space.high

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (call between episodes); with ``seed``, restart the generator, so
        that an episode's plans do not depend on the episodes planned before it."""
        self._warm = None
        if seed is not None:
            self.generator.manual_seed(seed)

    def terminal_cost(self, td: TensorDictBase, plans: torch.Tensor) -> torch.Tensor:
        """``Σ_D (ẑ_{t+H} − z_g)²`` of plans ``(B, S, H, A)`` from the states in ``td`` (batch B)."""
        n = _valid_len(td["history_len"], td["latent_history"].shape[-2])
        z = td["latent_history"][:, :n]
        past = td["action_history"][:, : n - 1]
        m = self._rollout_model
        dt = next(m.parameters()).dtype
        with torch.no_grad():
            final = m.rollout_candidates(z.to(dt), past.to(dt), plans.to(dt))[:, :, -1]
        return (final.float() - td["goal_latent"][:, None]).square().sum(-1)

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        c = self.cfg
        single = td.batch_dims == 0
        td = td.unsqueeze(0) if single else td.reshape(-1)
        b, a = td.shape[0], self.action_spec.shape[-1]
        mean = torch.zeros(b, 1, c.horizon, a)
        if c.warm_start and self._warm is not None and self._warm.shape[0] == b:
            mean[:, :, :-1] = self._warm[:, None, 1:]
        std = torch.full_like(mean, c.init_std)
        for it in range(c.iterations):
            eps = torch.randn(b, c.samples, c.horizon, a, generator=self.generator)
            eps[:, 0] = 0  # sample 0 is the current mean
            plans = mean + std * eps
            if c.clip:
                plans = torch.maximum(torch.minimum(plans, self.high), self.low)
            cost = self.terminal_cost(td, plans)
            if not torch.isfinite(cost).all():
                raise FloatingPointError(f"non-finite terminal cost at CEM iteration {it}")
            if c.mppi_temperature is None:
                elite = plans.gather(1, cost.topk(c.top_k, largest=False).indices[..., None, None]
                                     .expand(b, c.top_k, c.horizon, a))
                mean, std = elite.mean(1, keepdim=True), elite.std(1, keepdim=True)
            else:
                w = torch.softmax(-(cost - cost.min(1, keepdim=True).values) / c.mppi_temperature, 1)
                w = w[..., None, None]
                mean = (w * plans).sum(1, keepdim=True)
                std = ((w * (plans - mean).square()).sum(1, keepdim=True)).sqrt()
        plan = mean[:, 0]
        if not torch.isfinite(plan).all():
            raise FloatingPointError("non-finite planned actions after CEM")
        self._warm = plan
        self._plan = plan[0] if single else plan.reshape(*td.batch_size, c.horizon, a)
        return self._plan[..., 0, :]

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        out = super().forward(tensordict, tensordict_out, **kwargs)
        return out.set("plan", self._plan)
