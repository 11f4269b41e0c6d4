"""The two anti-collapse terms: SIGReg (Point-LeWM) and action reconstruction (Point-Delta-JEPA)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_pcjepa.models.config import ObjectiveConfig
from torchrl_pcjepa.models.predictor import AdaLNBlock

__all__ = ["sigreg", "ActionDecoder"]


def sigreg(z: torch.Tensor, projections: int = 1024, knots: int = 17,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """Epps–Pulley Gaussianity statistic of latents ``(T, B, D)`` (or ``(B, D)``), averaged over
    ``projections`` fresh random unit directions and over time steps.

    ``N · Σ_t w_t [(mean cos(t x) − e^{−t²/2})² + (mean sin(t x))²]`` with 17 knots on [0, 3] and
    trapezoid weights times ``e^{−t²/2}``, doubled since the integrand is even in t and the test
    integrates over the whole line. Calibration at B = 128, D = 192: ≈1.06 for N(0, I), ≈31.7 for
    2·N(0, I), ≈51 for a collapsed (constant zero) batch.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> round(float(sigreg(torch.randn(128, 192, generator=g), generator=g)), 1) < 2
        True
    """
    if z.dim() == 2:
        z = z.unsqueeze(0)
    n, d = z.shape[1], z.shape[2]
    a = torch.randn(d, projections, device=z.device, dtype=torch.float32, generator=generator)
    a = a / a.norm(dim=0, keepdim=True)
    x = z.float() @ a  # (T, B, P)
    t = torch.linspace(0, 3, knots, device=z.device)
    phi = torch.exp(-t.square() / 2)
    trap = torch.full_like(t, 2 * float(t[1] - t[0]))
    trap[0] = trap[-1] = trap[0] / 2
    tx = x.unsqueeze(-1) * t  # (T, B, P, K)
    err = (tx.cos().mean(1) - phi).square() + tx.sin().mean(1).square()  # (T, P, K)
    return n * (err * (trap * phi)).sum(-1).mean()


class ActionDecoder(nn.Module):
    """Recovers the ``horizon`` action blocks executed between two latents from their difference.

    Learned queries pass a non-causal AdaLN transformer conditioned on ``Δ = z_{t+N} − z_t``.
    """

    def __init__(self, cfg: ObjectiveConfig, width: int, action_dim: int) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, cfg.action_horizon, width) * 0.02)
        self.cond = nn.Linear(width, width)
        self.blocks = nn.ModuleList(
            AdaLNBlock(width, cfg.decoder_heads, cfg.decoder_head_dim, cfg.decoder_ffn, 0.0, causal=False)
            for _ in range(cfg.decoder_depth))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)

    def forward(self, delta: torch.Tensor) -> torch.Tensor:  # (B, D) → (B, N, action_dim)
        c = self.cond(delta).unsqueeze(1).expand(-1, self.queries.shape[1], -1)
        x = self.queries.expand(delta.shape[0], -1, -1)
        for blk in self.blocks:
            x = blk(x, c)
        return self.out(self.norm(x))

    def loss(self, delta: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Mean squared error against the executed blocks ``(B, N, action_dim)``."""
        return F.mse_loss(self(delta), actions)
