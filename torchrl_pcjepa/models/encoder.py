"""The point encoder of Point-LeWM and Point-Delta-JEPA: metric-ball tokens into a ViT trunk (docs/models.md).

cloud (B, N, 3), misses at −1 → drop misses → FPS centres + 32-point metric balls → offsets / s into a
LayerNorm mini-PointNet → one token per ball, plus a sinusoidal code of the normalised centre →
CLS + LayerNorm-only transformer → CLS → Linear → latent (B, D).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_pcjepa.models.config import EncoderConfig
from torchrl_pcjepa.models.grouping import drop_low, group

__all__ = ["PointEncoder", "fourier_features", "Block"]


def fourier_features(x: torch.Tensor, bands: int, longest: float, shortest: float) -> torch.Tensor:
    """sin and cos of ``2π x / λ`` for ``bands`` log-spaced wavelengths per coordinate: ``(..., 2·bands·d)``."""
    lam = torch.logspace(math.log10(longest), math.log10(shortest), bands, device=x.device,
                         dtype=x.dtype)
    ang = 2 * math.pi * x.unsqueeze(-1) / lam
    return torch.cat([ang.sin(), ang.cos()], -1).flatten(-2)


class Block(nn.Module):
    """Pre-LayerNorm transformer block (attention + GELU MLP)."""

    def __init__(self, width: int, heads: int, mlp: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp, width), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class Tokenizer(nn.Module):
    """Point-BERT's mini-PointNet with LayerNorm: one token per group of centre-relative offsets.

    Two choices make it cheaper without changing the function: the first linear map of ``second``
    acts on ``[f, max f]``, so its pooled half is applied once per group rather than once per point;
    and pooling is ``max(...).values``, whose backward scatters to the argmax, where ``amax``'s
    backward compares every element with the maximum (16 % of a CPU training step).
    """

    def __init__(self, hidden: tuple[int, int], width: int) -> None:
        super().__init__()
        h1, h2 = hidden
        self.first = nn.Sequential(nn.Linear(3, h1), nn.LayerNorm(h1), nn.GELU(),
                                   nn.Linear(h1, h1), nn.LayerNorm(h1), nn.GELU())
        self.second = nn.Sequential(nn.Linear(2 * h1, h2), nn.LayerNorm(h2), nn.GELU(),
                                    nn.Linear(h2, width))

    def forward(self, offsets: torch.Tensor) -> torch.Tensor:  # (B, K, G, 3) → (B, K, width)
        f = self.first(offsets)
        g = f.max(-2, keepdim=True).values
        lin = self.second[0]
        h1 = f.shape[-1]
        h = F.linear(f, lin.weight[:, :h1], lin.bias) + F.linear(g, lin.weight[:, h1:])
        return self.second[1:](h).max(-2).values


class PointEncoder(nn.Module):
    """``point_cloud (B, N, 3)`` in the sensor frame → ``latent (B, D)``.

    Ball-query sampling is seeded: in eval mode always with ``eval_seed`` (a cloud always encodes the
    same way, whatever the order of its points); in training mode with a fresh seed per call, which
    with ``random_fps`` also draws where each cloud's FPS starts.

    Examples:
        >>> from torchrl_pcjepa.models.config import preset
        >>> enc = PointEncoder(preset("cpu", "tworoom").encoder).eval()
        >>> cloud = torch.rand(2, 500, 3) * torch.tensor([2.0, 2.0, 0.3]) + torch.tensor([3.0, -1.0, -0.5])
        >>> enc(cloud).shape
        torch.Size([2, 96])
    """

    def __init__(self, cfg: EncoderConfig, eval_seed: int = 0) -> None:
        super().__init__()
        self.cfg, self.eval_seed = cfg, eval_seed
        self.random_fps = False  # set by PointJEPA from its training configuration
        self.register_buffer("centre", torch.tensor(cfg.centre, dtype=torch.float32))
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64), persistent=False)
        self.tokenizer = Tokenizer(cfg.tokenizer_hidden, cfg.width)
        self.centre_code = nn.Linear(6 * cfg.fourier_bands, cfg.width)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.width))
        nn.init.trunc_normal_(self.cls, std=0.02)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, cfg.latent)

    def tokens(self, cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(tokens (B, K, W), normalised centres (B, K, 3))`` of a batch of clouds."""
        c = self.cfg
        seed = self.eval_seed if not self.training else int(self.calls) + 1
        if self.training:
            self.calls += 1
        points = cloud.detach().float().cpu()
        if c.ground is not None:
            points = drop_low(points, c.ground, c.min_height)
        centres, groups = group(points, c.tokens, c.radius, c.group_size, seed,
                                random_start=self.training and self.random_fps)
        centres, groups = centres.to(cloud.device), groups.to(cloud.device)
        offsets = (groups - centres.unsqueeze(-2)) / c.scale
        norm_centres = (centres - self.centre) / c.scale
        code = fourier_features(norm_centres, c.fourier_bands, *c.wavelengths)
        return self.tokenizer(offsets) + self.centre_code(code), norm_centres

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        squeeze = cloud.dim() == 2
        if squeeze:
            cloud = cloud.unsqueeze(0)
        lead = cloud.shape[:-2]
        tok, _ = self.tokens(cloud.reshape(-1, *cloud.shape[-2:]))
        x = torch.cat([self.cls.expand(tok.shape[0], -1, -1), tok], 1)
        for blk in self.blocks:
            x = blk(x)
        z = self.head(self.norm(x[:, 0])).reshape(*lead, -1)
        return z[0] if squeeze else z

    @torch.no_grad()
    def attention_weights(self, cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The latents and every trunk block's attention weights, recomputed from the same modules.

        :meth:`forward` asks its attention layers for no weights (that keeps PyTorch's fused kernel);
        this method runs the same tokens through the same blocks with ``need_weights=True``, so the
        latents agree with :meth:`forward` to float rounding. Sequence position 0 is the CLS token,
        position ``1 + k`` the token of FPS centre ``k``. Eval mode only: in training mode each call
        advances the ball query's seed, which would shift the draws of the training that follows.

        Args:
            cloud: ``(B, N, 3)`` sensor-frame clouds, misses at −1.

        Returns:
            ``latents (B, D)`` and ``weights (B, depth, heads, 1 + K, 1 + K)``, each row a
            distribution over the keys.

        Examples:
            >>> from torchrl_pcjepa.models.config import preset
            >>> enc = PointEncoder(preset("cpu", "tworoom").encoder).eval()
            >>> cloud = torch.rand(1, 500, 3) * torch.tensor([2.0, 2.0, 0.3]) + torch.tensor([3.0, -1, -0.5])
            >>> z, w = enc.attention_weights(cloud)
            >>> w.shape, bool(torch.allclose(z, enc(cloud), atol=1e-5))
            (torch.Size([1, 4, 3, 129, 129]), True)
        """
        if self.training:
            raise ValueError("attention_weights needs the encoder in eval mode (call .eval() first)")
        tok, _ = self.tokens(cloud)
        x = torch.cat([self.cls.expand(tok.shape[0], -1, -1), tok], 1)
        weights = []
        for blk in self.blocks:
            h = blk.norm1(x)
            out, w = blk.attn(h, h, h, need_weights=True, average_attn_weights=False)
            x = x + out
            x = x + blk.mlp(blk.norm2(x))
            weights.append(w)
        return self.head(self.norm(x[:, 0])), torch.stack(weights, 1)
