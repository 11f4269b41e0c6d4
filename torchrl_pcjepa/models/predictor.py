"""LeWorldModel's predictor: a causal transformer over latents, each frame modulated by its action.

Each block applies AdaLN-zero conditioning: the frame's action embedding produces a shift, a scale
and a gate for the attention and the MLP branches, from a zero-initialised linear map, so an
untrained predictor starts as the identity on its input (SPEC §4).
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
        self.qkv = nn.Linear(width, 3 * heads * head_dim)
        self.out = nn.Linear(heads * head_dim, width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def attend(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, t, -1))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        s1, c1, g1, s2, c2, g2 = self.ada(cond).chunk(6, -1)
        x = x + g1 * self.attend(_modulate(self.norm1(x), s1, c1))
        return x + g2 * self.mlp(_modulate(self.norm2(x), s2, c2))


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
        self.time = nn.Parameter(torch.zeros(1, max_frames, cfg.width))
        nn.init.trunc_normal_(self.time, std=0.02)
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
