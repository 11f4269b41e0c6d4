"""``LatentCEM``: the paper's CEM (docs/planning.md) as a TorchRL ``MPCPlannerBase``, computed directly.

Same ``forward`` and keys as TorchRL's ``CEMPlanner`` (it writes ``action``, the first block, and
``plan``, all of them), so the two are swappable. Instead of stepping a tensordict per candidate it
scores every candidate of every environment of a batch at once with the model's
:meth:`~torchrl_pcjepa.models.PointJEPA.plan_cost`, by default on a bfloat16 copy of the model made
once (no per-call weight casts; the plans' terminal costs match fp32's, see the planning benchmark).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.modules.planners import MPCPlannerBase

from torchrl_pcjepa.planning.latent_env import LatentEnv

__all__ = ["CEMConfig", "LatentCEM", "fast_bf16"]


def fast_bf16(device) -> bool:
    """Whether bf16 matrix products beat fp32 on ``device``: CUDA devices that support bf16, and
    CPUs with AVX512-BF16 or AMX-BF16 units. Elsewhere PyTorch's CPU bf16 GEMM takes a slow generic
    path (a 5-iteration CEM solve of the CPU preset: 11.1 s in bf16 against 2.4 s in fp32 on an
    AVX2-only EPYC core)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:  # not Linux: no cheap way to tell, and fp32 is never the slow path
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


@dataclass
class CEMConfig:
    """The paper's settings (docs/planning.md): 300 samples, 30 iterations, top 30, horizon 5,
    N(0, 1) start, sample 0 the mean.

    ``clip``: keep candidates inside the z-scored image of the raw action box. The paper's CEM
    (stable-worldmodel's) never clips, so the default does not; either way :class:`LatentMPC`
    clamps the raw actions it hands the env to [-1, 1], the envs' action spec.

    ``precision``: the dtype of the candidate rollouts, ``"bf16"``, ``"fp32"`` or ``"auto"`` (bf16
    where the planning device has fast bf16 units, see :func:`fast_bf16`; fp32 elsewhere).
    """

    samples: int = 300
    iterations: int = 30
    top_k: int = 30
    horizon: int = 5
    init_std: float = 1.0
    precision: str = "auto"
    clip: bool = False


class LatentCEM(MPCPlannerBase):
    """Cross-entropy planning in a :class:`LatentEnv`'s latent space, on the env's device.

    Args:
        env: the latent env whose model, action bounds and device it plans with.
        cfg: the CEM settings (the paper's, docs/planning.md, by default).
        seed: seeds the planner's own generator (:meth:`set_seed` restarts it).

    A batch of environments draws its candidates from one generator, or, after
    :meth:`set_seeds`, each environment from its own: row ``i`` of a batch then plans exactly
    what it would plan alone from seed ``seeds[i]``, so several episodes can share one planner
    call without changing any of them (``evaluate(batch=...)``).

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
        if not 2 <= self.cfg.top_k <= self.cfg.samples:
            raise ValueError(f"top_k must be in [2, samples] (the elites' spread refits the std), "
                             f"got {self.cfg.top_k}")
        if self.cfg.precision not in ("bf16", "fp32", "auto"):
            raise ValueError(f"precision must be 'bf16', 'fp32' or 'auto', got {self.cfg.precision!r}")
        self.precision = self.cfg.precision
        if self.precision == "auto":
            self.precision = "bf16" if fast_bf16(env.device) else "fp32"
        self.generators = [torch.Generator(device=env.device).manual_seed(seed)]
        self._rollout_model = (copy.deepcopy(env.jepa).to(torch.bfloat16).eval()
                               if self.precision == "bf16" else env.jepa)
        self.low, self.high = env.action_spec.space.low, env.action_spec.space.high

    @property
    def planning_horizon(self) -> int:
        """Blocks per plan (the name TorchRL's planners use)."""
        return self.cfg.horizon

    def set_seed(self, seed: int) -> None:
        """One generator for the whole batch, restarted at ``seed``, so that an episode's plans do
        not depend on the episodes planned before it."""
        self.set_seeds([seed])

    def set_seeds(self, seeds) -> None:
        """One generator per environment of the batches to come (row ``i`` draws from ``seeds[i]``'s)."""
        self.generators = [torch.Generator(device=self.env.device).manual_seed(int(s)) for s in seeds]

    def keep_rows(self, rows) -> None:
        """Keep the per-environment generators of ``rows`` only, in that order (environments
        whose episodes ended leave the batch)."""
        if len(self.generators) == 1:
            return
        self.generators = [self.generators[i] for i in rows]

    def _noise(self, b: int, shape: tuple[int, ...]) -> torch.Tensor:
        gens, device = self.generators, self.env.device
        if len(gens) == 1:
            return torch.randn(b, *shape, generator=gens[0], device=device)
        if len(gens) != b:
            raise ValueError(f"the planner holds {len(gens)} per-environment generators (set_seeds) for a "
                             f"batch of {b} environments; set_seed gives the whole batch one generator")
        return torch.stack([torch.randn(*shape, generator=g, device=device) for g in gens])

    def terminal_cost(self, td: TensorDictBase, plans: torch.Tensor) -> torch.Tensor:
        """The model's plan cost of plans ``(B, S, H, A)`` from the states in ``td`` (batch B)."""
        with torch.no_grad():
            return self._rollout_model.plan_cost(td["latent_history"], td["action_history"], td["history_len"],
                                                 plans, td["goal_latent"])

    def plan(self, td: TensorDictBase) -> torch.Tensor:
        """The final CEM mean ``(*td.batch_size, H, A)``: the whole plan."""
        c = self.cfg
        device = self.env.device
        flat = td.select(*self.in_keys).to(device).reshape(-1)
        b, a = flat.shape[0], self.action_spec.shape[-1]
        mean = torch.zeros(b, 1, c.horizon, a, device=device)
        std = torch.full_like(mean, c.init_std)
        for it in range(c.iterations):
            eps = self._noise(b, (c.samples, c.horizon, a))
            eps[:, 0] = 0  # sample 0 is the current mean
            plans = mean + std * eps
            if c.clip:
                plans = torch.maximum(torch.minimum(plans, self.high), self.low)
            cost = self.terminal_cost(flat, plans)
            if not torch.isfinite(cost).all():
                raise FloatingPointError(f"non-finite terminal cost at CEM iteration {it}")
            elite = plans.gather(1, cost.topk(c.top_k, largest=False).indices[..., None, None]
                                 .expand(b, c.top_k, c.horizon, a))
            mean, std = elite.mean(1, keepdim=True), elite.std(1, keepdim=True)
        plan = mean[:, 0]
        if not torch.isfinite(plan).all():
            raise FloatingPointError("non-finite planned actions after CEM")
        return plan.reshape(*td.batch_size, c.horizon, a)

    def planning(self, td: TensorDictBase) -> torch.Tensor:
        return self.plan(td)[..., 0, :]

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        plan = self.plan(tensordict)
        out = tensordict if tensordict_out is None else tensordict_out
        return out.set("action", self.action_spec.project(plan[..., 0, :])).set("plan", plan)
