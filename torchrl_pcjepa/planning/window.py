"""The context window as tensordict state: how it starts and how it slides.

A window is three entries of fixed shape, so that batched envs, replay buffers and planners can
stack them: ``latent_history (…, ℓ, D)`` whose first ``history_len (…, 1)`` rows are latents (the
rest zeros), and ``action_history (…, ℓ, A)`` the z-scored block executed after each of them (the
newest latent's row is the block about to be executed). Every function works row by row, so the
environments of a batch keep their own history lengths. :class:`LatentEnv` slides it over predicted
latents, :class:`LatentHistory` over encoded observations.

Examples:
    >>> z = torch.zeros(2, 4)
    >>> w = start(z, context=3, action_dim=2)
    >>> w["history_len"].tolist()
    [[1], [1]]
    >>> acts = record_action(w["action_history"], w["history_len"], torch.ones(2, 2))
    >>> lat, acts, n = append(w["latent_history"], acts, w["history_len"], torch.ones(2, 4))
    >>> n.tolist(), lat[0, :, 0].tolist(), acts[0, :, 0].tolist()
    ([[2], [2]], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
"""

from __future__ import annotations

import torch

__all__ = ["WINDOW_KEYS", "start", "newest", "record_action", "append"]

WINDOW_KEYS = ("latent_history", "action_history", "history_len")


def start(latent: torch.Tensor, context: int, action_dim: int) -> dict[str, torch.Tensor]:
    """The window at the start of an episode: the one latent ``(…, D)`` seen so far."""
    lead = latent.shape[:-1]
    hist = latent.new_zeros(*lead, context, latent.shape[-1])
    hist[..., 0, :] = latent
    return {"latent_history": hist, "action_history": latent.new_zeros(*lead, context, action_dim),
            "history_len": torch.ones(*lead, 1, dtype=torch.int64, device=latent.device)}


def _at(row: torch.Tensor, width: int) -> torch.Tensor:
    """Gather/scatter indices ``(…, 1, width)`` of one row ``(…, 1)`` of each window."""
    return row.unsqueeze(-1).expand(*row.shape[:-1], 1, width)


def newest(latent_history: torch.Tensor, history_len: torch.Tensor) -> torch.Tensor:
    """The newest latent of each window, ``(…, D)``."""
    return latent_history.gather(-2, _at(history_len - 1, latent_history.shape[-1])).squeeze(-2)


def record_action(action_history: torch.Tensor, history_len: torch.Tensor,
                  block: torch.Tensor) -> torch.Tensor:
    """The action window with ``block (…, A)`` as the block executed after the newest latent."""
    return action_history.scatter(-2, _at(history_len - 1, action_history.shape[-1]), block.unsqueeze(-2))


def append(latent_history: torch.Tensor, action_history: torch.Tensor, history_len: torch.Tensor,
           latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The window after the next latent ``(…, D)``: it grows until it holds ``ℓ`` latents, then
    drops its oldest one (and that latent's block); the new latent's block is not known yet (zero)."""
    ctx = latent_history.shape[-2]
    full = (history_len == ctx).unsqueeze(-1)
    lat = torch.where(full, latent_history.roll(-1, -2), latent_history)
    acts = torch.where(full, action_history.roll(-1, -2), action_history)
    slot = history_len.clamp(max=ctx - 1)  # the new latent's row
    lat = lat.scatter(-2, _at(slot, lat.shape[-1]), latent.unsqueeze(-2))
    acts = acts.scatter(-2, _at(slot, acts.shape[-1]), acts.new_zeros(*acts.shape[:-2], 1, acts.shape[-1]))
    return lat, acts, (history_len + 1).clamp(max=ctx)
