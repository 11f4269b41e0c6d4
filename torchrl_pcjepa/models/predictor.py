"""LeWorldModel's predictor: a causal transformer over latents, each frame modulated by its action.

Each block applies AdaLN-zero conditioning: the frame's action embedding produces a shift, a scale
and a gate for the attention and the MLP branches, from a zero-initialised linear map, so an
untrained predictor starts as the identity on its input (docs/models.md). Inside each branch the block
follows the reference: the modulated input passes an affine LayerNorm, qkv has no bias, and dropout
acts on the attention weights, the attention output and after the MLP.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_pcjepa.models.config import PredictorConfig

__all__ = ["ActionEmbedder", "AdaLNBlock", "Predictor", "Projector"]


class ActionEmbedder(nn.Module):
    """``(B, T, 5·A)`` z-scored action blocks → ``(B, T, D)``: Conv1d(k=1) → Linear → SiLU → Linear."""

    def __init__(self, action_dim: int, conv: int, hidden: int, width: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(action_dim, conv, kernel_size=1)
        self.mlp = nn.Sequential(nn.Linear(conv, hidden), nn.SiLU(), nn.Linear(hidden, width))

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.conv(actions.transpose(-1, -2)).transpose(-1, -2))


class Projector(nn.Module):
    """Linear → BatchNorm1d → GELU → Linear over the last dimension, any leading shape."""

    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.BatchNorm1d(hidden), nn.GELU(),
                                 nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.reshape(-1, x.shape[-1])).reshape(x.shape)


def _modulate(x, shift, scale):
    return x * (1 + scale) + shift


class AdaLNBlock(nn.Module):
    """Transformer block whose norms are shifted, scaled and gated by a per-frame condition."""

    def __init__(self, width: int, heads: int, head_dim: int, mlp: int, dropout: float,
                 causal: bool) -> None:
        super().__init__()
        self.heads, self.head_dim, self.causal, self.dropout = heads, head_dim, causal, dropout
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False)
        self.attn_norm = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * heads * head_dim, bias=False)
        self.out = nn.Sequential(nn.Linear(heads * head_dim, width), nn.Dropout(dropout))
        self.mlp = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, mlp), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp, width), nn.Dropout(dropout))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.extend(x, self.ada(cond), fused=True)[0]

    def extend(self, x: torch.Tensor, mod: torch.Tensor, past=None, last_only: bool = False,
               fused: bool = False):
        """New tokens ``x (N, t, W)`` after ``past`` cached keys and values: ``(x', (k, v))``.

        ``mod (N, t, 6W)`` is ``self.ada`` of the tokens' conditions, which depend on the action
        alone, so a rollout computes them once per block. The returned keys and values cover the
        past and the new tokens. With ``last_only`` only the newest token's output is computed
        (the others still contribute keys and values): the last block of a planning step needs
        nothing else. ``fused`` uses PyTorch's fused attention (training: dropout, GPUs, no cache);
        otherwise the product is written out, which on CPU is about 5× faster in bfloat16 for the
        handful of tokens a planning window holds, and takes the offset causal mask a cache needs.
        """
        n, t, _ = x.shape
        s1, c1, rest = mod.split([x.shape[-1], x.shape[-1], 4 * x.shape[-1]], -1)
        q, k, v = (self.qkv(self.attn_norm(_modulate(self.norm1(x), s1, c1)))
                   .view(n, t, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4))
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        if last_only:
            x, q, rest = x[:, -1:], q[:, :, -1:], rest[:, -1:]
        if fused:
            if past is not None or last_only:
                raise ValueError("the fused attention path takes neither a cache nor last_only")
            y = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal,
                                               dropout_p=self.dropout if self.training else 0.0)
        else:
            y = _attention(q, k, v, self.causal, self.dropout if self.training else 0.0)
        g1, s2, c2, g2 = rest.chunk(4, -1)
        x = x + g1 * self.out(y.transpose(1, 2).reshape(n, q.shape[2], -1))
        return x + g2 * self.mlp(_modulate(self.norm2(x), s2, c2)), (k, v)


def _attention(q, k, v, causal: bool, dropout: float) -> torch.Tensor:
    """Softmax attention of queries that are the last ``q.shape[-2]`` of the ``k.shape[-2]`` positions."""
    tq, tk = q.shape[-2], k.shape[-2]
    scores = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5
    if causal and tq > 1:
        keep = torch.ones(tq, tk, dtype=torch.bool, device=q.device).tril(tk - tq)
        scores = scores.masked_fill(~keep, float("-inf"))
    # The softmax is tiny (tk ≤ context); doing it in fp32 keeps bf16 rollouts close to fp32 ones.
    w = F.dropout(scores.float().softmax(-1), dropout).to(v.dtype)
    return w @ v


class Predictor(nn.Module):
    """``(latents (B, T, D), action embeddings (B, T, D)) → next latents (B, T, D)``, causally.

    Position ``t`` of the output predicts the latent of frame ``t + 1`` from frames ``≤ t``, each
    conditioned on the action block executed after it.

    Examples:
        >>> p = Predictor(PredictorConfig(width=32, depth=2, heads=2, head_dim=8, mlp=64))
        >>> p(torch.randn(4, 3, 32), torch.randn(4, 3, 32)).shape
        torch.Size([4, 3, 32])
    """

    def __init__(self, cfg: PredictorConfig, max_frames: int = 16) -> None:
        super().__init__()
        self.cfg = cfg
        self.time = nn.Parameter(torch.randn(1, max_frames, cfg.width))  # std 1, as the reference
        self.blocks = nn.ModuleList(
            AdaLNBlock(cfg.width, cfg.heads, cfg.head_dim, cfg.mlp, cfg.dropout, causal=True)
            for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        t = latents.shape[-2]
        if t > self.time.shape[1]:
            raise ValueError(f"predictor context of {t} frames exceeds its {self.time.shape[1]} time slots")
        x = latents + self.time[:, :t]
        for blk in self.blocks:
            x = blk(x, actions)
        return self.norm(x)

    def extend(self, x: torch.Tensor, mods: list[torch.Tensor], cache=None, last_only: bool = False):
        """Tokens ``x (N, t, W)`` (time slots already added) after a ``cache`` of earlier positions.

        ``mods`` holds each block's ``ada`` output for the tokens, ``cache`` each block's keys and
        values (``None``: no earlier positions). Returns the normed outputs and the extended cache;
        with ``last_only`` the output of the newest token only. Because attention is causal, the
        result equals :meth:`forward` on the whole window at the new positions.
        """
        out = []
        for i, blk in enumerate(self.blocks):
            x, kv = blk.extend(x, mods[i], None if cache is None else cache[i],
                               last_only and i == len(self.blocks) - 1)
            out.append(kv)
        return self.norm(x), out

    def rollout(self, latents: torch.Tensor, past: torch.Tensor | None, plans: torch.Tensor,
                project) -> torch.Tensor:
        """Autoregressive rollouts of ``S`` candidate futures of each history: ``(B·S, H, W)``.

        ``latents (B, n, W)`` is a history of ``n ≤ context`` frames, ``past (B, n − 1, W)`` the
        embeddings of the action blocks executed between them (``None`` when ``n = 1``), ``plans
        (B·S, H, W)`` the embeddings of each candidate's blocks (a history's candidates adjacent),
        and ``project`` turns an output into the next frame (the JEPA's prediction projector). At
        every step the window holds the last ``context`` frames, as in :meth:`forward`, and the
        result equals :meth:`forward` on it; what candidates share is computed once:

        - frames that hold only history are computed once per history, not per candidate;
        - while the window grows, the keys and values of earlier frames are reused (their time
          slots have not moved); once it slides, every slot changes and it is recomputed;
        - each block's AdaLN terms are computed once per action block;
        - the last transformer block runs for the newest frame only.
        """
        b, n, _ = latents.shape
        s, horizon = plans.shape[0] // b, plans.shape[1]
        ctx = self.cfg.context
        if n > ctx:
            raise ValueError(f"a history of {n} frames exceeds the predictor's context of {ctx}")
        past_mods = None if past is None else [blk.ada(past) for blk in self.blocks]
        plan_mods = [blk.ada(plans) for blk in self.blocks]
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
                x = latents[:, lo:hi] + self.time[:, lo - first:hi - first]
                _, cache = self.extend(x, [m[:, lo:hi] for m in past_mods])
                cache = [(k.repeat_interleave(s, 0), v.repeat_interleave(s, 0)) for k, v in cache]
            own = [j for j in todo if j >= n - 1]  # frames paired with a planned block
            frames = torch.stack([latest if j == n - 1 else out[j - n] for j in own], 1)
            x = frames + self.time[:, own[0] - first:own[-1] + 1 - first]
            y, cache = self.extend(x, [m[:, own[0] - n + 1:own[-1] - n + 2] for m in plan_mods],
                                   cache, last_only=True)
            out.append(project(y[:, -1]))
        return torch.stack(out, 1)
