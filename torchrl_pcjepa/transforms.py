"""Evaluation-time sensor degradations as TorchRL transforms (paper Appendix D.2).

Both act on clouds in the sensor frame with misses at the sentinel. Noise moves each return along its
own ray (a range sensor errs in range); dropout turns returns into misses, so dropped points leave
through the same filter as genuine misses. Goal clouds (keys starting with ``goal_``) are degraded once
per episode at reset and then held, as a stored goal would be.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_pcjepa.sensor import SENTINEL

__all__ = ["CloudPerturbation", "RangeNoise", "ReturnDropout", "valid_mask"]


def valid_mask(cloud: torch.Tensor) -> torch.Tensor:
    """``(..., N)`` True where a point is a return, False at the sentinel."""
    return ~(cloud == SENTINEL).all(-1)


class CloudPerturbation(Transform):
    """The base of the cloud degradations: its own generator, goal clouds held per episode."""

    def __init__(self, in_keys=("point_cloud",), seed: int = 0) -> None:
        keys = list(in_keys)
        super().__init__(in_keys=keys, out_keys=keys)
        self.generator = torch.Generator().manual_seed(seed)
        self._held: dict = {}

    def reseed(self, seed: int) -> None:
        """Restart the generator (an evaluation reseeds it per episode, so outcomes do not depend
        on the episodes a worker ran before)."""
        self.generator.manual_seed(seed)

    def perturb(self, cloud: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _apply_transform(self, cloud: torch.Tensor) -> torch.Tensor:
        if cloud.shape[-1] != 3:
            raise ValueError(f"{type(self).__name__}: expected clouds (..., N, 3), got {tuple(cloud.shape)}")
        return self.perturb(cloud)

    @staticmethod
    def _is_held(key) -> bool:
        name = key if isinstance(key, str) else key[-1]
        return name.startswith("goal_")

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if self._is_held(key) and key in self._held:
                next_tensordict.set(key, self._held[key].clone())
            elif key in next_tensordict.keys(include_nested=True):
                next_tensordict.set(key, self._apply_transform(next_tensordict.get(key)))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        for key in self.in_keys:
            if key not in tensordict_reset.keys(include_nested=True):
                continue
            new = self._apply_transform(tensordict_reset.get(key))
            if self._is_held(key):
                if mask is not None and key in self._held:
                    # Partial reset of a batch: only the reset environments get a new goal perturbation.
                    keep = ~mask.reshape(mask.shape[: new.ndim - 2]).bool()
                    new[keep] = self._held[key][keep]
                self._held[key] = new.clone()
            tensordict_reset.set(key, new)
        return tensordict_reset


class RangeNoise(CloudPerturbation):
    """Along-ray Gaussian range noise, σ = ``fraction`` × the frame's valid-point bounding-box diagonal.

    Args:
        fraction: noise scale relative to the frame's extent (paper: 0.0025 and 0.005).
        in_keys: clouds to perturb, e.g. ``["point_cloud", "goal_point_cloud"]``.
        seed: seed of the transform's own generator.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_pcjepa import make_env
        >>> env = TransformedEnv(make_env("tworoom"), RangeNoise(0.005, seed=1))
        >>> env.reset()["point_cloud"].shape
        torch.Size([10000, 3])
    """

    def __init__(self, fraction: float, in_keys=("point_cloud",), seed: int = 0) -> None:
        if not 0 <= fraction < 1:
            raise ValueError(f"RangeNoise fraction must be in [0, 1), got {fraction}")
        super().__init__(in_keys, seed)
        self.fraction = float(fraction)

    def perturb(self, cloud: torch.Tensor) -> torch.Tensor:
        valid = valid_mask(cloud)
        big = torch.finfo(cloud.dtype).max
        lo = torch.where(valid[..., None], cloud, big).amin(-2)
        hi = torch.where(valid[..., None], cloud, -big).amax(-2)
        diag = torch.where(valid.any(-1), (hi - lo).norm(dim=-1), 0.0)
        rng = cloud.norm(dim=-1)
        eps = torch.randn(rng.shape, generator=self.generator, dtype=cloud.dtype)
        new_rng = (rng + eps * self.fraction * diag[..., None]).clamp_min(0)
        scale = torch.where(valid, new_rng / rng.clamp_min(1e-12), 1.0)
        return torch.where(valid[..., None], cloud * scale[..., None], cloud)


class ReturnDropout(CloudPerturbation):
    """Turn a ``fraction`` of each frame's returns into misses (the sentinel), chosen uniformly.

    Examples:
        >>> cloud = torch.rand(100, 3) + 1
        >>> out = ReturnDropout(0.25, seed=0).perturb(cloud)
        >>> int((out == -1).all(-1).sum())
        25
    """

    def __init__(self, fraction: float, in_keys=("point_cloud",), seed: int = 0) -> None:
        if not 0 <= fraction <= 1:
            raise ValueError(f"ReturnDropout fraction must be in [0, 1], got {fraction}")
        super().__init__(in_keys, seed)
        self.fraction = float(fraction)

    def perturb(self, cloud: torch.Tensor) -> torch.Tensor:
        valid = valid_mask(cloud)
        n_drop = torch.round(valid.sum(-1) * self.fraction).long()
        # Random keys for valid points, +inf for misses; the n_drop smallest keys are dropped.
        keys = torch.rand(valid.shape, generator=self.generator)
        keys = torch.where(valid, keys, torch.inf)
        rank = keys.argsort(-1).argsort(-1)
        drop = rank < n_drop[..., None]
        return torch.where(drop[..., None], torch.full_like(cloud, SENTINEL), cloud)
