"""A whole point-cloud JEPA in one file: encode, predict, roll out, and the two training objectives.

    z_t   = projector(encoder(o_t))                              latents, never decoded
    ẑ_t+1 = pred_proj(predictor(z_≤t, embed(a_≤t)))              causal, context of 3
    loss  = MSE(ẑ, z) + 0.09·SIGReg(z)                          Point-LeWM
    loss  = MSE(ẑ, z) + 10·MSE(decoder(z_t+5 − z_t), a_t:t+5)   Point-Delta-JEPA

Actions are blocks of the 5 raw actions of one model step, z-scored with the dataset's statistics.
The encoder and predictor are exposed as ``TensorDictModule``s over named keys so that users can
rewire them (``encoder_module``, ``predictor_module``).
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

__all__ = ["PointJEPA", "Encode", "PredictNext"]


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
        self.projector = Projector(e.latent, p.projector_hidden)
        self.action_embed = ActionEmbedder(p.action_dim, p.action_conv, p.action_hidden, p.width)
        self.predictor = Predictor(p, max_frames=max(cfg.train.window, p.context))
        self.pred_proj = Projector(p.width, p.projector_hidden)
        self.decoder = ActionDecoder(o, p.width, p.action_dim) if o.kind == "action" else None

    @property
    def context(self) -> int:
        return self.cfg.predictor.context

    def encode(self, clouds: torch.Tensor) -> torch.Tensor:
        """Clouds ``(..., N, 3)`` → latents ``(..., D)``."""
        lead = clouds.shape[:-2]
        z = self.projector(self.encoder(clouds.reshape(-1, *clouds.shape[-2:])))
        return z.reshape(*lead, -1)

    def _predictor_out(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        if actions.shape[-1] != self.cfg.predictor.action_dim:
            raise ValueError(f"action blocks must have {self.cfg.predictor.action_dim} values "
                             f"(5 × the scene's action size), got {actions.shape[-1]}")
        return self.predictor(latents, self.action_embed(actions))

    def predict(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Next latents for every position of a ``(B, T ≤ context, D)`` history and its action blocks."""
        return self.pred_proj(self._predictor_out(latents, actions))

    def predict_last(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The latent after the last frame only, ``(B, D)``: planning needs no other, and in eval mode
        the projector treats positions independently."""
        return self.pred_proj(self._predictor_out(latents, actions)[:, -1])

    def rollout(self, latents: torch.Tensor, actions: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """Autoregressive latents after each planned block: ``(B, H, D)``.

        ``latents (B, T, D)`` is the history up to now, ``actions (B, T − 1, A)`` the blocks executed
        between its frames, ``plan (B, H, A)`` the blocks to come. The window slides over the last
        ``context`` frames, as at training time.
        """
        z, a, out = latents, actions, []
        for h in range(plan.shape[1]):
            a = torch.cat([a, plan[:, h:h + 1]], 1)[:, -self.context:]
            z = z[:, -self.context:]
            nxt = self.predict_last(z, a)[:, None]
            out.append(nxt)
            z = torch.cat([z, nxt], 1)
        return torch.cat(out, 1)

    def rollout_candidates(self, latents: torch.Tensor, actions: torch.Tensor,
                           plans: torch.Tensor) -> torch.Tensor:
        """:meth:`rollout` of ``S`` candidate plans per history at once: ``(B, S, H, D)``.

        ``latents (B, T, D)`` and ``actions (B, T − 1, A)`` are each history, ``plans (B, S, H, A)``
        its candidates. Equal to :meth:`rollout` on the histories repeated ``S`` times, with less
        work: the positions that hold only history are computed once per history, not per
        candidate; while the window grows, the keys and values of earlier positions are reused
        (their time slots have not moved); each block's action conditioning is computed once per
        block of actions; and the last transformer block runs for the newest position only.
        """
        b, s, horizon, _ = plans.shape
        ctx, pred = self.context, self.predictor
        if actions.shape[1] != latents.shape[1] - 1:
            raise ValueError(f"a history of {latents.shape[1]} latents needs {latents.shape[1] - 1} "
                             f"action blocks, got {actions.shape[1]}")
        n = min(latents.shape[1], ctx)  # the window never looks further back than the context
        latents, actions = latents[:, latents.shape[1] - n:], actions[:, actions.shape[1] - n + 1:]

        def mods(blocks):  # each transformer block's AdaLN terms of these action blocks
            cond = self.action_embed(blocks)
            return [blk.ada(cond) for blk in pred.blocks]

        past_mods = mods(actions) if n > 1 else None
        plan_mods = mods(plans.reshape(b * s, horizon, -1))
        latest = latents[:, -1].repeat_interleave(s, 0)
        out, cache, start = [], None, -1
        for h in range(horizon):
            end = n + h  # frames 0 … end − 1 exist: n of history, then h predicted
            first = max(0, end - ctx)
            if first != start:  # the window slid (or this is the first step): recompute it whole
                cache, start, todo = None, first, range(first, end)
            else:  # it grew: only the newest frame is new
                todo = range(end - 1, end)
            shared = [j for j in todo if j < n - 1]  # history frames with executed actions
            if shared:
                lo, hi = shared[0], shared[-1] + 1
                x = latents[:, lo:hi] + pred.time[:, lo - first:hi - first]
                _, cache = pred.extend(x, [m[:, lo:hi] for m in past_mods])
                cache = [(k.repeat_interleave(s, 0), v.repeat_interleave(s, 0)) for k, v in cache]
            own = [j for j in todo if j >= n - 1]  # frames paired with a planned block
            frames = torch.stack([latest if j == n - 1 else out[j - n] for j in own], 1)
            x = frames + pred.time[:, own[0] - first:own[-1] + 1 - first]
            y, cache = pred.extend(x, [m[:, own[0] - n + 1:own[-1] - n + 2] for m in plan_mods],
                                   cache, last_only=True)
            out.append(self.pred_proj(y[:, -1]))
        return torch.stack(out, 1).reshape(b, s, horizon, -1)

    def forward(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        """The training losses of a batch of windows (what DDP wraps); see :meth:`loss`."""
        return self.loss(batch)

    def loss(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        """Losses on a batch of windows ``point_cloud (B, T, N, 3)``, ``action (B, T, A)``."""
        z = self.encode(batch["point_cloud"])
        a = batch["action"]
        ctx = self.context
        pred = F.mse_loss(self.predict(z[:, :ctx], a[:, :ctx]), z[:, 1:ctx + 1])
        out = {"pred": pred}
        o = self.cfg.objective
        if o.kind == "sigreg":
            out["sigreg"] = sigreg(z.transpose(0, 1), o.sigreg_projections, o.sigreg_knots)
            out["loss"] = pred + o.sigreg_weight * out["sigreg"]
        else:
            n = o.action_horizon
            out["action"] = self.decoder.loss(z[:, n] - z[:, 0], a[:, :n])
            out["loss"] = pred + o.action_weight * out["action"]
        out["latents"] = z.detach()
        return out

    def encoder_module(self) -> TensorDictModule:
        """``point_cloud → latent`` as a ``TensorDictModule``."""
        return TensorDictModule(Encode(self), in_keys=["point_cloud"], out_keys=["latent"])

    def predictor_module(self) -> TensorDictModule:
        """``(latent_history, action_history) → next_latent`` as a ``TensorDictModule``."""
        return TensorDictModule(PredictNext(self), in_keys=["latent_history", "action_history"],
                                out_keys=["next_latent"])


class Encode(nn.Module):
    """Encoder and projector: the latent a planner compares."""

    def __init__(self, jepa: PointJEPA) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, clouds: torch.Tensor) -> torch.Tensor:
        return self.jepa.encode(clouds)


class PredictNext(nn.Module):
    """The latent after the last frame of a history ``(…, T, D)`` with its blocks ``(…, T, A)``."""

    def __init__(self, jepa: PointJEPA) -> None:
        super().__init__()
        self.jepa = jepa

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        lead = latents.shape[:-2]
        z = latents.reshape(-1, *latents.shape[-2:])
        a = actions.reshape(-1, *actions.shape[-2:])
        return self.jepa.predict_last(z, a).reshape(*lead, -1)
