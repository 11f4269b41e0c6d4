"""Latent MPC on a real point-cloud env, through TorchRL transforms and a planner module.

    policy = LatentMPC(planner)        # any MPCPlannerBase on a LatentEnv
    env = mpc_env(base_env, policy)    # TransformedEnv(base_env, Compose(
                                       #     MultiAction(...),                  one outer step = one block
                                       #     InitTracker(),                     is_init: an episode starts
                                       #     LatentHistory(jepa),               the context window
                                       #     GoalCloudToLatent(jepa),           goal_latent, on reset
                                       #     policy.make_tensordict_primer()))  the rest of the plan
    data = env.rollout(10, policy)     # or a Collector; base_env may be a SerialEnv or ParallelEnv

Everything that changes during an episode (the window, the goal latent, the rest of the plan)
travels in the tensordict and is reset per environment through TorchRL's ``_reset`` masks; the
transforms and the policy hold none of it, so batched envs, auto-resets and collectors need no
special case. The planner reads only ``latent_history``, ``action_history``, ``history_len`` and
``goal_latent``; it never knows which transform wrote the goal latent. A planner that returns its
whole ``plan`` (ours) is executed for ``receding`` blocks before replanning (docs/planning.md: 5 blocks = 25
env steps); TorchRL's planners return one block, so they replan every block.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, InitTracker, MultiAction, TensorDictPrimer, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.modules import ValueOperator
from torchrl.modules.planners import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from torchrl_pcjepa.planning.cem import CEMConfig, LatentCEM
from torchrl_pcjepa.planning.latent_env import LATENT_KEYS, LatentEnv
from torchrl_pcjepa.planning.window import WINDOW_KEYS, append, newest, record_action, start

__all__ = ["GoalCloudToLatent", "TargetToLatent", "LatentHistory", "LatentMPC", "make_planner", "mpc_env",
           "PLANNERS"]

PLANNERS = ("ours", "torchrl-cem", "mppi")


def _restarted(tensordict: TensorDictBase, batch_size: torch.Size) -> torch.Tensor | None:
    """The environments a reset restarts (its ``_reset`` mask), or ``None`` for all of them."""
    flags = tensordict.get("_reset", None)
    if flags is None or flags.all():
        return None
    return flags.reshape(batch_size)


def _encoded(encoder, td: TensorDictBase, rows: torch.Tensor | None) -> torch.Tensor:
    """``encoder``'s latents of ``td``'s clouds on ``td``'s device, computed on the model's device;
    rows outside the mask ``rows`` are left zero (the reset merge keeps their old values)."""
    device, home = next(encoder.parameters()).device, td.get(encoder.in_keys[0]).device
    clouds = td.select(*encoder.in_keys)
    with torch.no_grad():
        if rows is None:
            return encoder(clouds.to(device))[encoder.out_keys[0]].to(home)
        z = encoder(clouds[rows].to(device))[encoder.out_keys[0]].to(home)
    out = z.new_zeros(*td.batch_size, z.shape[-1])
    out[rows] = z
    return out


class GoalCloudToLatent(Transform):
    """Writes ``goal_latent``, the encoded ``goal_point_cloud``, on reset, and carries it through the episode.

    Examples:
        >>> from torchrl_pcjepa import make_env
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> env = TransformedEnv(make_env("tworoom"), GoalCloudToLatent(jepa))
        >>> env.reset()["goal_latent"].shape
        torch.Size([96])
    """

    def __init__(self, jepa) -> None:
        super().__init__(in_keys=["goal_point_cloud"], out_keys=["goal_latent"])
        self.encoder = jepa.eval().encoder_module("goal_point_cloud", "goal_latent")  # eval: fixed ball draws
        self.latent_dim = jepa.latent_dim

    def _reset(self, tensordict, tensordict_reset):
        rows = _restarted(tensordict, tensordict_reset.batch_size)
        return tensordict_reset.set("goal_latent", _encoded(self.encoder, tensordict_reset, rows))

    def _step(self, tensordict, next_tensordict):
        return next_tensordict.set("goal_latent", tensordict["goal_latent"])

    def transform_observation_spec(self, spec):
        spec["goal_latent"] = Unbounded(shape=(*spec.shape, self.latent_dim), device=spec.device)
        return spec


class TargetToLatent(Transform):
    """Writes ``goal_latent`` from the commanded 3-D ``goal_target`` through a target-to-latent head.

    The alternative to :class:`GoalCloudToLatent` in the same slot: the planner reads
    ``goal_latent`` and never learns which transform wrote it. A head conditioned on the current
    latent (``head.cfg.use_z``) reads the newest latent of the window :class:`LatentHistory` keeps,
    so it sits after that transform, and recomputes the goal after every outer step: whenever the
    policy replans, the goal reflects the current scene. The shortcut head samples from a noise
    vector drawn from torch's global generator at reset and kept in the tensordict as
    ``goal_noise`` for the episode, so one episode aims at one consistent latent.

    Args:
        head: a :class:`~torchrl_pcjepa.models.target.TargetHead` (:func:`load_target_head`).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_pcjepa import make_env
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> from torchrl_pcjepa.models.target import TargetConfig, TargetHead
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> head = TargetHead(TargetConfig(use_z=True, width=32, hidden=64, blocks=1), "tworoom", 96,
        ...                   jepa.cfg.encoder.centre, jepa.cfg.encoder.scale)
        >>> env = TransformedEnv(make_env("tworoom"), Compose(LatentHistory(jepa), TargetToLatent(head)))
        >>> env.reset()["goal_latent"].shape
        torch.Size([96])
    """

    def __init__(self, head) -> None:
        self.use_z, self.sampled = head.cfg.use_z, head.cfg.head == "shortcut"
        in_keys = ["goal_target"] + (["latent_history", "history_len"] if self.use_z else [])
        super().__init__(in_keys=in_keys, out_keys=["goal_latent"] + (["goal_noise"] if self.sampled else []))
        self.head = head.eval()
        self.latent_dim = head.latent_dim

    def _goal(self, td: TensorDictBase, noise: torch.Tensor | None) -> torch.Tensor:
        if self.use_z and "latent_history" not in td.keys():
            raise KeyError("a z_t-conditioned TargetToLatent reads the latent window: put LatentHistory "
                           "before it (mpc_env does)")
        z = newest(td["latent_history"], td["history_len"]) if self.use_z else None
        param = next(self.head.parameters())
        with torch.no_grad():
            goal = self.head(td["goal_target"].to(param.device), None if z is None else z.to(param.device),
                             None if noise is None else noise.to(param.device))
        return goal.to(td["goal_target"].device)

    def _reset(self, tensordict, tensordict_reset):
        rows = _restarted(tensordict, tensordict_reset.batch_size)
        shape = (*tensordict_reset.batch_size, self.latent_dim)
        noise = torch.randn(shape) if self.sampled else None
        part = tensordict_reset if rows is None else tensordict_reset[rows]
        goal = self._goal(part, None if noise is None else (noise if rows is None else noise[rows]))
        if rows is not None:  # rows outside the mask are left zero; the reset merge keeps their values
            full = goal.new_zeros(shape)
            full[rows] = goal
            goal = full
        if noise is not None:
            tensordict_reset.set("goal_noise", noise)
        return tensordict_reset.set("goal_latent", goal)

    def _step(self, tensordict, next_tensordict):
        noise = tensordict["goal_noise"] if self.sampled else None
        if noise is not None:
            next_tensordict.set("goal_noise", noise)
        goal = self._goal(next_tensordict, noise) if self.use_z else tensordict["goal_latent"]
        return next_tensordict.set("goal_latent", goal)

    def transform_observation_spec(self, spec):
        spec["goal_latent"] = Unbounded(shape=(*spec.shape, self.latent_dim), device=spec.device)
        if self.sampled:
            spec["goal_noise"] = Unbounded(shape=(*spec.shape, self.latent_dim), device=spec.device)
        return spec


class LatentHistory(Transform):
    """The context window of the episode: one latent per outer step and the z-scored blocks between them.

    Encodes ``point_cloud`` after every outer step and slides the window (:mod:`~torchrl_pcjepa.planning.window`)
    with the block just executed, read from ``action_block`` (written by :class:`LatentMPC` beside
    the raw actions it hands to ``MultiAction``). TorchRL's ``CatFrames`` is not used: it keeps the
    frames on the transform, not in the tensordict, pads a short history with copies instead of
    counting it (the predictor's causal window of ``n`` latents differs from a padded one), and
    would not pair each latent with the block executed after it.

    Examples:
        >>> from torchrl_pcjepa import make_env
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> env = TransformedEnv(make_env("tworoom"), LatentHistory(jepa))
        >>> td = env.reset()
        >>> td["latent_history"].shape, td["history_len"].item()
        (torch.Size([3, 96]), 1)
    """

    def __init__(self, jepa) -> None:
        super().__init__(in_keys=["point_cloud", "action_block"], out_keys=list(WINDOW_KEYS))
        self.encoder = jepa.eval().encoder_module()  # eval: fixed ball draws
        self.context, self.latent_dim = jepa.context, jepa.latent_dim
        self.action_dim = jepa.cfg.predictor.action_dim

    def _reset(self, tensordict, tensordict_reset):
        rows = _restarted(tensordict, tensordict_reset.batch_size)
        z = _encoded(self.encoder, tensordict_reset, rows)
        return tensordict_reset.update(start(z, self.context, self.action_dim))

    def _step(self, tensordict, next_tensordict):
        n = tensordict["history_len"]
        acts = record_action(tensordict["action_history"], n, tensordict["action_block"])
        window = append(tensordict["latent_history"], acts, n, _encoded(self.encoder, next_tensordict, None))
        return next_tensordict.update(dict(zip(WINDOW_KEYS, window)))

    def transform_observation_spec(self, spec):
        spec["latent_history"] = Unbounded(shape=(*spec.shape, self.context, self.latent_dim), device=spec.device)
        spec["action_history"] = Unbounded(shape=(*spec.shape, self.context, self.action_dim), device=spec.device)
        spec["history_len"] = Unbounded(shape=(*spec.shape, 1), dtype=torch.int64, device=spec.device)
        return spec


class LatentMPC(TensorDictModuleBase):
    """A receding-horizon policy: plans action blocks with ``planner`` and executes them one outer step at a time.

    Reads the window and goal (``LATENT_KEYS``), ``is_init`` and the rest of the current plan
    (``plan``, ``plan_left``); replans, for the environments of a batch that need it, where an
    episode starts or the plan is used up; writes ``action`` (frameskip, A), the raw actions in
    [-1, 1] for ``MultiAction``, ``action_block`` (frameskip·A,) z-scored for the window, and the
    rest of the plan under ``("next", …)``, as TorchRL's recurrent modules write their state.
    :meth:`make_tensordict_primer` declares that state to the env (``mpc_env`` adds it). Records
    the seconds of each solve in ``solve_times``.

    Args:
        planner: an ``MPCPlannerBase`` on a :class:`LatentEnv` (:func:`make_planner`).
        receding: blocks of a whole plan executed before replanning (docs/planning.md: 5).

    Examples:
        >>> from torchrl_pcjepa import make_env
        >>> from torchrl_pcjepa.models import PointJEPA, preset
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> latent = LatentEnv(jepa, torch.zeros(2), torch.ones(2))
        >>> policy = LatentMPC(make_planner("ours", latent, CEMConfig(samples=8, iterations=1, top_k=2)))
        >>> rollout = mpc_env(make_env("tworoom", seed=0), policy).rollout(3, policy)
        >>> rollout["action"].shape, len(policy.solve_times)
        (torch.Size([3, 5, 2]), 1)
    """

    def __init__(self, planner, receding: int = 5) -> None:
        super().__init__()
        if not isinstance(planner.env, LatentEnv):
            raise TypeError(f"LatentMPC plans on a LatentEnv, got a planner on {type(planner.env).__name__}")
        if receding < 1:
            raise ValueError(f"receding must be >= 1 block, got {receding}")
        self.planner, self.receding = planner, receding
        self.latent_env: LatentEnv = planner.env
        self.jepa, self.frameskip = self.latent_env.jepa, self.latent_env.frameskip
        self.horizon = planner.planning_horizon
        self.in_keys = [*LATENT_KEYS, "is_init", "plan", "plan_left"]
        self.out_keys = ["action", "action_block", ("next", "plan"), ("next", "plan_left")]
        self.solve_times: list[float] = []

    def set_seed(self, seed: int) -> None:
        """Restart a planner that owns its generator (ours); TorchRL's planners draw from torch's
        global generator, which ``torch.manual_seed`` restarts."""
        if isinstance(self.planner, LatentCEM):
            self.planner.set_seed(seed)

    def set_seeds(self, seeds) -> None:
        """Give each environment of the batches to come its own planner generator (ours only),
        so that a batch plans for each environment what it would plan alone from its seed."""
        if not isinstance(self.planner, LatentCEM):
            raise TypeError(f"{type(self.planner).__name__} draws from torch's global generator: it "
                            "cannot give each environment of a batch its own stream")
        self.planner.set_seeds(seeds)

    def keep_rows(self, rows) -> None:
        """Keep the planner generators of the environments ``rows`` (see :meth:`LatentCEM.keep_rows`)."""
        if isinstance(self.planner, LatentCEM):
            self.planner.keep_rows(rows)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The policy's state in the env: ``plan`` (H, A) and ``plan_left`` (1,), zero on reset."""
        a = self.latent_env.action_spec.shape[-1]
        return TensorDictPrimer(plan=Unbounded(shape=(self.horizon, a)),
                                plan_left=Unbounded(shape=(1,), dtype=torch.int64), expand_specs=True)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        missing = [k for k in ("is_init", "plan", "plan_left") if k not in td.keys()]
        if missing:
            raise KeyError(f"LatentMPC reads {missing}, which the env does not carry: run it on "
                           "mpc_env(env, policy), which adds InitTracker and the policy's primer")
        flat = td.select(*self.in_keys).reshape(-1)
        plan, left = flat["plan"].clone(), flat["plan_left"].clone()
        due = (flat["is_init"] | (left <= 0)).reshape(-1)
        if due.any():
            t0 = time.perf_counter()
            state = flat.select(*LATENT_KEYS)[due].to(self.latent_env.device)
            with torch.no_grad():
                out = self.planner(state)
            new = out.get("plan", None)
            new = out["action"].unsqueeze(-2) if new is None else new
            plan[due] = torch.cat([new, new.new_zeros(new.shape[0], self.horizon - new.shape[1], new.shape[2])],
                                  1).to(plan.device)
            left[due] = min(self.receding, new.shape[1])
            self.solve_times.append(time.perf_counter() - t0)
        block = plan[:, 0]
        shape = td.batch_size
        td.set("action_block", block.reshape(*shape, -1))
        td.set("action", self.latent_env.raw_actions(block).reshape(*shape, self.frameskip, -1))
        rest = torch.cat([plan[:, 1:], torch.zeros_like(plan[:, :1])], 1)
        td.set(("next", "plan"), rest.reshape(*shape, *rest.shape[1:]))
        return td.set(("next", "plan_left"), (left - 1).reshape(*shape, 1))


def mpc_env(env, policy: LatentMPC, goal: Transform | None = None) -> TransformedEnv:
    """The real env (one env or a batch) with everything ``policy`` reads: block execution, episode
    starts, the latent window, the goal latent and the policy's plan.

    ``goal`` writes ``goal_latent``: :class:`GoalCloudToLatent` of the policy's model (the default)
    or a :class:`TargetToLatent`.
    """
    jepa = policy.jepa
    goal = GoalCloudToLatent(jepa) if goal is None else goal
    # Kept nested: a TransformedEnv given here (sensor degradations, say) stays the real env the
    # planner's parts sit on.
    return TransformedEnv(env, Compose(MultiAction(reward_aggregation="sum"), InitTracker(), LatentHistory(jepa),
                                       goal, policy.make_tensordict_primer()), auto_unwrap=False)


def make_planner(kind: str, env: LatentEnv, cfg: CEMConfig | None = None, seed: int | None = None,
                 mppi_temperature: float = 0.05):
    """``ours`` (:class:`LatentCEM`), ``torchrl-cem`` (TorchRL's ``CEMPlanner``) or ``mppi``
    (TorchRL's ``MPPIPlanner`` with the summed latent reward as advantage), on the same settings.

    ``seed`` seeds our planner's own generator (0 if omitted); TorchRL's planners draw from torch's
    global generator, so seed those with ``torch.manual_seed``.
    """
    cfg = cfg or CEMConfig()
    if kind == "ours":
        return LatentCEM(env, cfg, seed=0 if seed is None else seed)
    if kind not in PLANNERS:
        raise ValueError(f"unknown planner {kind!r}; valid: {', '.join(PLANNERS)}")
    if seed is not None:
        raise ValueError(f"the {kind} planner draws from torch's global generator: seed it with "
                         "torch.manual_seed, not make_planner(seed=...)")
    if kind == "torchrl-cem":
        return CEMPlanner(env, cfg.horizon, cfg.iterations, cfg.samples, cfg.top_k)
    # A zero value and λ = γ = 1 make the advantage of the first step the summed reward, which
    # telescopes to minus the terminal cost plus a constant.
    value = ValueOperator(_ZeroValue(), in_keys=["goal_latent"])
    adv = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=value)
    return MPPIPlanner(env, adv, mppi_temperature, cfg.horizon, cfg.iterations, cfg.samples, cfg.top_k)


class _ZeroValue(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*x.shape[:-1], 1, device=x.device)
