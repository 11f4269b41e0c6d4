"""A frozen per-point network that can be built anywhere: random Fourier features of a point's position.

``frozen-wm`` (docs/models.md) wraps any frozen per-point network; Utonia-WM is that adapter around
Utonia's pretrained Point Transformer V3, whose weights the user installs. This module is the
stand-in that needs nothing installed: each point's canonical coordinates through a fixed, seeded
random Fourier map and one fixed random layer. It holds where the points are and nothing learnt,
so it runs the whole frozen-wm path (token cache, predictor, planning, evaluation) end to end, and
a frozen-wm run on it is the random-feature baseline against which a pretrained backbone's
features can be judged. It is not Utonia.

    pcjepa train --model frozen-wm --backbone torchrl_pcjepa.models.backbones:random_features \\
        --backbone-features 64 --data data/tworoom --out runs/tworoom-random-features --preset cpu
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["RandomPointFeatures", "random_features"]


class RandomPointFeatures(nn.Module):
    """Coordinates ``(M, 3)`` → features ``(M, features)``: ``[sin(2π B x), cos(2π B x)]`` with
    ``B ~ N(0, frequency²)`` (``features / 2`` rows), then a fixed random linear layer and GELU.

    Every weight is a buffer drawn from ``seed``: the network has no parameters to train, and two
    instances built with the same arguments compute the same features.

    Args:
        features: output width (even).
        frequency: standard deviation of the Fourier frequencies, in cycles per input unit; frozen-wm
            multiplies canonical coordinates (metres) by its ``input_scale`` (4.0) first.
        seed: seed of every weight.

    Examples:
        >>> net = RandomPointFeatures(8)
        >>> net(torch.zeros(5, 3)).shape
        torch.Size([5, 8])
        >>> torch.equal(net(torch.ones(2, 3)), RandomPointFeatures(8)(torch.ones(2, 3)))
        True
    """

    def __init__(self, features: int = 64, frequency: float = 1.0, seed: int = 0) -> None:
        super().__init__()
        if features < 2 or features % 2:
            raise ValueError(f"features must be an even number of at least 2, got {features}")
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("freqs", frequency * torch.randn(3, features // 2, generator=g))
        self.register_buffer("mix", torch.randn(features, features, generator=g) / math.sqrt(features))
        self.features = features

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        if xyz.shape[-1] != 3:
            raise ValueError(f"expected coordinates (..., 3), got shape {tuple(xyz.shape)}")
        phase = 2 * math.pi * xyz @ self.freqs
        return nn.functional.gelu(torch.cat([phase.sin(), phase.cos()], -1) @ self.mix)


def random_features() -> nn.Module:
    """The ``--backbone torchrl_pcjepa.models.backbones:random_features`` factory: 64 features,
    frequency 1, seed 0, in eval mode (give ``--backbone-features 64``)."""
    return RandomPointFeatures(64).eval()
