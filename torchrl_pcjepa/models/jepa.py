"""A whole point-cloud JEPA in one file: encode, predict, roll out, and the two training objectives.

    z_t   = projector(encoder(o_t))                              latents, never decoded
    ẑ_t+1 = pred_proj(predictor(z_≤t, embed(a_≤t)))              causal, context of 3
    cost  = Σ_D (ẑ_t+H − z_goal)²                                what planning minimises
    loss  = MSE(ẑ, z) + 0.09·SIGReg(z)                          Point-LeWM
    loss  = MSE(ẑ, z) + 10·MSE(decoder(z_t+5 − z_t), a_t:t+5)   Point-Delta-JEPA

Actions are blocks of the ``cfg.predictor.frameskip`` raw actions of one model step (5 in the
paper), z-scored with the dataset's statistics; the context (3 latents for Point-LeWM, 5 for
Point-Delta-JEPA) is ``cfg.predictor.context``. The encoder and predictor are exposed as
``TensorDictModule``s over named keys so that users can rewire them (``encoder_module``,
``predictor_module``); the planners use them and :meth:`PointJEPA.plan_cost`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcjepa.models.config import WorldModelConfig
from torchrl_pcjepa.models.encoder import PointEncoder
from torchrl_pcjepa.models.objectives import ActionDecoder, sigreg
from torchrl_pcjepa.models.predictor import ActionEmbedder, Predictor, Projector

__all__ = ["PointJEPA", "Encode", "PredictNext", "clip_windows", "history_groups", "slide_rollout"]


class PointJEPA(nn.Module):
    """Point-LeWM or Point-Delta-JEPA, by ``cfg.model`` (only the objective differs).

    Examples:
        >>> from torchrl_pcjepa.models.config import preset
        >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
        >>> clouds = torch.rand(2, 4, 400, 3) * 2 + torch.tensor([3.0, -1.0, -0.5])
        >>> z = jepa.encode(clouds)
        >>> z.shape, jepa.predict(z[:, :3], torch.zeros(2, 3, 10)).shape
        (torch.Size([2, 4, 96]), torch.Size([2, 3, 96]))
    """

    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        e, p, o = cfg.encoder, cfg.predictor, cfg.objective
        if p.width != e.latent:
            raise ValueError(f"predictor width {p.width} must equal the encoder latent {e.latent}")
        self.encoder = PointEncoder(e)
        self.encoder.random_fps = cfg.train.fps_start == "random"
        self.projector = Projector(e.latent, p.projector_hidden)
        self.action_embed = ActionEmbedder(p.action_dim, p.action_conv, p.action_hidden, p.width)
        self.predictor = Predictor(p, max_frames=max(cfg.train.window, p.context))
        self.pred_proj = Projector(p.width, p.projector_hidden)
        self.decoder = ActionDecoder(o, p.width, p.action_dim) if o.kind == "action" else None
        if cfg.train.frozen_encoder:
            for part in self.frozen_parts():
                part.requires_grad_(False)

    def frozen_parts(self) -> list[nn.Module]:
        """The parts that ``TrainConfig.frozen_encoder`` keeps fixed (and in eval mode): the encoder,
        its projector and the action decoder, whose loss only shapes the encoder."""
        if not self.cfg.train.frozen_encoder:
            return []
        return [m for m in (self.encoder, self.projector, self.decoder) if m is not None]

    def train(self, mode: bool = True) -> "PointJEPA":
        super().train(mode)
        for part in self.frozen_parts():
            part.eval()
        return self

    @property
    def context(self) -> int:
        return self.cfg.predictor.context

    @property
    def latent_dim(self) -> int:
        return self.cfg.encoder.latent

    def encode(self, clouds: torch.Tensor) -> torch.Tensor:
        """Clouds ``(..., N, 3)`` → latents ``(..., D)``."""
        lead = clouds.shape[:-2]
        z = self.projector(self.encoder(clouds.reshape(-1, *clouds.shape[-2:])))
        return z.reshape(*lead, -1)

    def goal_cost(self, latents: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``Σ_D (z − z_g)²``: how far latents ``(..., D)`` are from the goal latent; what planning minimises."""
        return (latents - goal).square().sum(-1)

    def embed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Action blocks ``(..., T, A)`` → the predictor's per-frame conditions ``(..., T, W)``."""
        p = self.cfg.predictor
        if actions.shape[-1] != p.action_dim:
            raise ValueError(f"action blocks must have {p.action_dim} values ({p.frameskip} × the scene's "
                             f"action size), got {actions.shape[-1]}")
        return self.action_embed(actions)

    def predict(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Next latents for every position of a ``(B, T ≤ context, D)`` history and its action blocks."""
        return self.pred_proj(self.predictor(latents, self.embed_actions(actions)))

    def predict_last(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The latent after the last frame only, ``(B, D)``: planning needs no other, and in eval mode
        the projector treats positions independently."""
        return self.pred_proj(self.predictor(latents, self.embed_actions(actions))[:, -1])

    def rollout(self, latents: torch.Tensor, actions: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """Autoregressive latents after each planned block: ``(B, H, D)``.

        ``latents (B, T, D)`` is the history up to now, ``actions (B, T − 1, A)`` the blocks executed
        between its frames, ``plan (B, H, A)`` the blocks to come. The window slides over the last
        ``context`` frames, as at training time.
        """
        return slide_rollout(self.predict_last, self.context, latents, actions, plan)

    def rollout_candidates(self, latents: torch.Tensor, actions: torch.Tensor,
                           plans: torch.Tensor) -> torch.Tensor:
        """:meth:`rollout` of ``S`` candidate plans per history at once: ``(B, S, H, D)``.

        ``latents (B, T, D)`` and ``actions (B, T − 1, A)`` are each history, ``plans (B, S, H, A)``
        its candidates. Equal to :meth:`rollout` on the histories repeated ``S`` times, with less
        work (:meth:`Predictor.rollout` computes what the candidates share once).
        """
        b, s, horizon, _ = plans.shape
        if actions.shape[1] != latents.shape[1] - 1:
            raise ValueError(f"a history of {latents.shape[1]} latents needs {latents.shape[1] - 1} "
                             f"action blocks, got {actions.shape[1]}")
        n = min(latents.shape[1], self.context)  # the window never looks further back than the context
        latents, actions = latents[:, latents.shape[1] - n:], actions[:, actions.shape[1] - n + 1:]
        past = self.embed_actions(actions) if n > 1 else None
        out = self.predictor.rollout(latents, past, self.embed_actions(plans.reshape(b * s, horizon, -1)),
                                     self.pred_proj)
        return out.reshape(b, s, horizon, -1)

    def plan_cost(self, latent_history: torch.Tensor, action_history: torch.Tensor,
                  history_len: torch.Tensor, plans: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The terminal :meth:`goal_cost` of candidate plans ``(B, S, H, A)``: ``(B, S)``, float32.

        Each history is a context window ``latent_history (B, ℓ, D)`` whose first ``history_len (B, 1)``
        rows hold latents, ``action_history (B, ℓ, A)`` the blocks executed after each of them;
        ``goal (B, D)`` the goal latents. Histories of different lengths are rolled out apart. The
        rollout runs in the model's dtype (a bfloat16 copy plans faster on CPUs), the cost in float32.
        """
        dtype = self.predictor.time.dtype

        def cost(n, z, a, p, g):
            final = self.rollout_candidates(z[:, :n].to(dtype), a[:, :n - 1].to(dtype), p.to(dtype))[:, :, -1]
            return self.goal_cost(final.float(), g[:, None])

        groups = list(history_groups(history_len, self.context))
        if groups[0][1] is None:
            return cost(groups[0][0], latent_history, action_history, plans, goal)
        out = torch.empty(plans.shape[:2], device=plans.device)
        for n, rows in groups:
            out[rows] = cost(n, latent_history[rows], action_history[rows], plans[rows], goal[rows])
        return out

    def forward(self, batch: TensorDict, sigreg_clouds: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The training losses of a batch of windows (what DDP wraps); see :meth:`loss`."""
        return self.loss(batch, sigreg_clouds)

    def loss(self, batch: TensorDict, sigreg_clouds: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Losses on a batch of windows ``point_cloud (B, T, N, 3)``, ``action (B, T, A)``.

        ``sigreg_clouds (M, N, 3)``, independent frames (``TrainConfig.sigreg_frames``), give
        Point-LeWM's SIGReg statistic in place of the windows' latents.

        A batch of clips longer than the training window ``T`` (``TrainConfig.windows_per_clip``)
        is encoded frame by frame once and cut into every window it holds, ``(B·(L − T + 1), T)``:
        each window's loss is the one it would have alone, and a clip's frames are encoded once.
        With a frozen encoder the batch holds its cached latents ``latent (B, T, D)`` instead, and
        the loss is the prediction term alone (the objectives only shape the encoder), plus
        :meth:`rollout_loss` when ``cfg.train.rollout_steps`` is set (windows of context + K frames).
        """
        steps, frames = self.cfg.train.window, batch["action"].shape[1]
        if frames < steps:
            raise ValueError(f"a training window has {steps} frames, the batch holds {frames}")
        frozen = self.cfg.train.frozen_encoder
        if frozen != ("latent" in batch.keys()):
            raise ValueError("a model with a frozen encoder trains on cached latents ('latent'), "
                             "any other on clouds ('point_cloud')")
        z = batch["latent"] if frozen else self.encode(batch["point_cloud"])
        a = batch["action"]
        with_rollout = frozen and self.cfg.train.rollout_steps > 0
        if not with_rollout:  # a rollout window keeps its frames: its first ``steps`` are the one-step window
            z, a = clip_windows(z, steps), clip_windows(a, steps)
        ctx = self.context
        pred = F.mse_loss(self.predict(z[:, :ctx], a[:, :ctx]), z[:, 1:ctx + 1])
        out = {"pred": pred}
        o = self.cfg.objective
        if frozen:
            out["loss"] = pred
            if with_rollout:
                out["rollout"] = self.rollout_loss(z, a)
                out["loss"] = pred + out["rollout"]
        elif o.kind == "sigreg":
            spread = z.transpose(0, 1) if sigreg_clouds is None else self.encode(sigreg_clouds)
            out["sigreg"] = sigreg(spread, o.sigreg_projections, o.sigreg_knots)
            out["loss"] = pred + o.sigreg_weight * out["sigreg"]
        else:
            n = o.action_horizon
            out["action"] = self.decoder.loss(z[:, n] - z[:, 0], a[:, :n])
            out["loss"] = pred + o.action_weight * out["action"]
        out["latents"] = z.detach()
        return out

    def rollout_loss(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the open-loop rollout over windows ``latents (B, ℓ + K, D)``,
        ``actions (B, ℓ + K, A)`` (ℓ the context, K ``cfg.train.rollout_steps``): from the latents
        before frame ℓ, the last 1 to ℓ of them (drawn once per call, as planning meets every
        history length), the predictor rolls out the next K blocks on its own outputs, scored
        against the latents of frames ℓ … ℓ + K − 1.

        Examples:
            >>> from torchrl_pcjepa.models.config import preset
            >>> cfg = preset("cpu", "tworoom")
            >>> cfg.train.rollout_steps = 5
            >>> jepa = PointJEPA(cfg)
            >>> float(jepa.rollout_loss(torch.randn(4, 8, 96), torch.randn(4, 8, 10))) > 0
            True
        """
        k, ctx = self.cfg.train.rollout_steps, self.context
        if latents.shape[1] < ctx + k:
            raise ValueError(f"a rollout of {k} blocks after a context of {ctx} needs windows of {ctx + k} "
                             f"frames, got {latents.shape[1]}")
        n = int(torch.randint(1, ctx + 1, ()))
        roll = self.rollout(latents[:, ctx - n:ctx], actions[:, ctx - n:ctx - 1], actions[:, ctx - 1:ctx - 1 + k])
        return F.mse_loss(roll, latents[:, ctx:ctx + k])

    def encoder_module(self, in_key: str = "point_cloud", out_key: str = "latent") -> TensorDictModule:
        """``point_cloud → latent`` as a ``TensorDictModule`` (keys renamable, e.g. for a goal cloud)."""
        return TensorDictModule(Encode(self), in_keys=[in_key], out_keys=[out_key])

    def predictor_module(self) -> TensorDictModule:
        """``(latent_history, action_history, history_len) → next_latent`` as a ``TensorDictModule``.

        Reads context windows as :class:`~torchrl_pcjepa.planning.LatentEnv` carries them: the first
        ``history_len`` rows of each window are latents, and the action row of the newest one is the
        block to predict from.

        Examples:
            >>> from tensordict import TensorDict
            >>> from torchrl_pcjepa.models.config import preset
            >>> jepa = PointJEPA(preset("cpu", "tworoom")).eval()
            >>> td = TensorDict({"latent_history": torch.randn(2, 3, 96), "action_history": torch.randn(2, 3, 10),
            ...                  "history_len": torch.tensor([[1], [3]])}, [2])
            >>> jepa.predictor_module()(td)["next_latent"].shape
            torch.Size([2, 96])
        """
        return TensorDictModule(PredictNext(self), in_keys=["latent_history", "action_history", "history_len"],
                                out_keys=["next_latent"])


def slide_rollout(predict_last, context: int, latents: torch.Tensor, actions: torch.Tensor,
                  plan: torch.Tensor) -> torch.Tensor:
    """Autoregressive rollout ``(B, H, D)`` of any model's ``predict_last`` over a window that slides
    over the last ``context`` frames (the arguments as :meth:`PointJEPA.rollout` takes them)."""
    z, a, out = latents, actions, []
    for h in range(plan.shape[1]):
        a = torch.cat([a, plan[:, h:h + 1]], 1)[:, -context:]
        z = z[:, -context:]
        nxt = predict_last(z, a)[:, None]
        out.append(nxt)
        z = torch.cat([z, nxt], 1)
    return torch.cat(out, 1)


def clip_windows(x: torch.Tensor, steps: int) -> torch.Tensor:
    """Every window of ``steps`` consecutive frames of clips ``(B, L, ...)``: ``(B·(L − steps + 1), steps, ...)``.

    Examples:
        >>> clip_windows(torch.arange(5.0).reshape(1, 5, 1), 4).squeeze(-1)
        tensor([[0., 1., 2., 3.],
                [1., 2., 3., 4.]])
    """
    if x.shape[1] == steps:
        return x
    w = x.unfold(1, steps, 1)  # (B, L − steps + 1, ..., steps)
    return w.movedim(-1, 2).reshape(-1, steps, *x.shape[2:])


def history_groups(history_len: torch.Tensor, context: int):
    """``(n, rows)`` for each history length ``n`` in a batch of windows, ``rows`` the indices of the
    windows of that length, or ``None`` when every window has it (nothing to gather)."""
    n = history_len.reshape(-1)
    lengths = n.unique().tolist()
    if lengths[0] < 1 or lengths[-1] > context:
        raise ValueError(f"history_len must be in [1, {context}], got {lengths}")
    if len(lengths) == 1:
        yield lengths[0], None
        return
    for k in lengths:
        yield k, (n == k).nonzero().squeeze(-1)


class Encode(nn.Module):
    """Encoder and projector: the latent a planner compares."""

    def __init__(self, jepa: PointJEPA) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.jepa.encode(clouds)


class PredictNext(nn.Module):
    """The latent after the newest frame of context windows ``(…, ℓ, D)`` of ``history_len`` frames."""

    def __init__(self, jepa: PointJEPA) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, latents: torch.Tensor, actions: torch.Tensor, history_len: torch.Tensor) -> torch.Tensor:
        lead = latents.shape[:-2]
        z = latents.reshape(-1, *latents.shape[-2:])
        a = actions.reshape(-1, *actions.shape[-2:])
        groups = list(history_groups(history_len, self.jepa.context))
        if groups[0][1] is None:
            n = groups[0][0]
            return self.jepa.predict_last(z[:, :n], a[:, :n]).reshape(*lead, -1)
        out = z.new_empty(z.shape[0], z.shape[-1])
        for n, rows in groups:
            out[rows] = self.jepa.predict_last(z[rows, :n], a[rows, :n])
        return out.reshape(*lead, -1)
