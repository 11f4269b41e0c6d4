"""Training windows: T model steps at frameskip 5 inside one episode, with z-scored action blocks.

A window starting at row ``r`` holds the frames ``r, r+5, …, r+5(T−1)`` and, for each, the block of
the 5 raw actions that follow it, concatenated (5·A values) and z-scored with the dataset's
statistics. :class:`WindowSampler` is a TorchRL ``Sampler`` over the dataset's replay buffer that
draws window frames from a chosen set of episodes, which is what keeps train and validation apart;
TorchRL's ``SliceSampler`` samples from every trajectory of a storage and cannot be restricted so.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers.samplers import Sampler

from torchrl_pcjepa.data.dataset import Dataset, DatasetError, ranges_to_cloud

__all__ = ["FRAMESKIP", "WindowSampler", "split_episodes", "aligned_rows", "TrainingWindows", "LatentWindows"]

FRAMESKIP = 5


def split_episodes(num_episodes: int, val_fraction: float = 0.1, seed: int = 0):
    """Episode-disjoint ``(train ids, validation ids)`` drawn by a seed."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(seed))
    n_val = int(round(num_episodes * val_fraction)) if num_episodes > 1 else 0
    if val_fraction > 0 and num_episodes > 1:
        n_val = max(1, n_val)
    return perm[n_val:].sort().values, perm[:n_val].sort().values


def aligned_rows(dataset: Dataset, frameskip: int = FRAMESKIP) -> torch.Tensor:
    """The rows whose step in their episode is a multiple of ``frameskip``: every frame of an
    aligned window (:class:`WindowSampler` with ``aligned=True``) is one of them."""
    return torch.cat([torch.arange(s, s + n, frameskip) for s, n in dataset.episode_bounds.tolist()])


class WindowSampler(Sampler):
    """Samples window frame rows ``(B·T,)`` from the given episodes of a frame storage.

    Args:
        bounds: ``(E, 2)`` start row and frame count of every episode in the storage.
        episodes: ids (rows of ``bounds``) the windows may come from.
        steps: model steps T per window.
        frameskip: raw steps per model step.
        generator: for reproducible sampling.
        aligned: start windows only at frames whose step in the episode is a multiple of
            ``frameskip``, so that every frame drawn is one of those rows (a cache of latents for
            a fifth of the frames then serves every window).

    A window needs ``frameskip·T + 1`` frames (its last action block must end inside the episode);
    shorter episodes are skipped, and a sampler left with none raises.
    """

    def __init__(self, bounds: torch.Tensor, episodes: torch.Tensor, steps: int,
                 frameskip: int = FRAMESKIP, generator: torch.Generator | None = None,
                 aligned: bool = False) -> None:
        super().__init__()
        self.steps, self.frameskip = int(steps), int(frameskip)
        self.stride = self.frameskip if aligned else 1
        span = self.frameskip * self.steps + 1
        b = bounds[episodes]
        starts = b[:, 1] - span + 1  # valid window starts per episode
        starts = torch.where(starts > 0, (starts + self.stride - 1) // self.stride, starts)
        keep = starts > 0
        if not keep.any():
            raise DatasetError(f"no episode is long enough for a window of {self.steps} model steps "
                               f"({span} frames); the longest has {int(b[:, 1].max())} frames")
        self.episode_start, self.num_starts = b[keep, 0], starts[keep]
        self.skipped = int((~keep).sum())
        self.offsets = torch.cumsum(self.num_starts, 0) - self.num_starts
        self.total = int(self.num_starts.sum())
        self.generator = generator

    def __len__(self) -> int:
        return self.total

    def window_starts(self, n: int) -> torch.Tensor:
        """``n`` window start rows, uniform over all valid starts of the chosen episodes."""
        flat = torch.randint(self.total, (n,), generator=self.generator)
        ep = torch.searchsorted(self.offsets, flat, right=True) - 1
        return self.episode_start[ep] + self.stride * (flat - self.offsets[ep])

    def sample(self, storage, batch_size: int):
        if batch_size % self.steps:
            raise ValueError(f"batch_size {batch_size} is not a multiple of the window length {self.steps}")
        starts = self.window_starts(batch_size // self.steps)
        rows = starts[:, None] + self.frameskip * torch.arange(self.steps)
        return rows.reshape(-1), {}

    # A static dataset: the sampler has no state to save, restore or empty.
    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        return None

    def _empty(self) -> None:
        return None

    def dumps(self, path) -> None:
        return None

    def loads(self, path) -> None:
        return None


class TrainingWindows:
    """Batches of windows ``{point_cloud (B, T, N, 3), action (B, T, 5·A), state, episode}``.

    With ``windows_per_clip = k > 1`` a batch of ``B`` windows comes as ``B / k`` clips of
    ``T + k − 1`` consecutive model steps, which :meth:`PointJEPA.loss` cuts into their ``k``
    overlapping windows after encoding each frame once; a clip needs ``5·(k − 1)`` more frames than
    a window, so episodes shorter than that are not drawn (``sampler.skipped`` counts them).

    Examples:
        >>> ds = open_dataset("data/tworoom")                                   # doctest: +SKIP
        >>> train = TrainingWindows(ds, steps=4, split="train", batch_size=8)   # doctest: +SKIP
        >>> train.sample()["action"].shape                                      # doctest: +SKIP
        torch.Size([8, 4, 10])
        >>> TrainingWindows(ds, 4, batch_size=8, windows_per_clip=4).sample()["action"].shape  # doctest: +SKIP
        torch.Size([2, 7, 10])
    """

    def __init__(self, dataset: Dataset, steps: int, split: str = "train", batch_size: int = 128,
                 val_fraction: float = 0.1, seed: int = 0, frameskip: int = FRAMESKIP,
                 windows_per_clip: int = 1, aligned: bool = False) -> None:
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if windows_per_clip < 1 or batch_size % windows_per_clip:
            raise ValueError(f"batch_size {batch_size} must be a positive multiple of windows_per_clip "
                             f"{windows_per_clip}")
        train, val = split_episodes(len(dataset.meta.episodes), val_fraction, seed)
        ids = train if split == "train" else val
        if ids.numel() == 0:
            raise DatasetError(f"{dataset.folder}: the {split} split holds no episode")
        self.dataset, self.steps, self.batch_size, self.frameskip = dataset, steps, batch_size, frameskip
        self.clips, self.clip_steps = batch_size // windows_per_clip, steps + windows_per_clip - 1
        self.sampler = WindowSampler(dataset.episode_bounds, ids, self.clip_steps, frameskip,
                                     torch.Generator().manual_seed(seed + (split == "val")), aligned)
        self.buffer = dataset.replay_buffer(sampler=self.sampler, batch_size=self.clips * self.clip_steps)
        # a block is 5 raw actions side by side, so its statistics are the raw ones tiled
        self.mean = torch.tensor(dataset.meta.action_mean, dtype=torch.float32).repeat(frameskip)
        self.std = torch.tensor(dataset.meta.action_std, dtype=torch.float32).repeat(frameskip)
        self.directions = dataset.directions()
        bounds = dataset.episode_bounds[ids]
        self.rows = torch.cat([torch.arange(int(s), int(s) + int(n)) for s, n in bounds.tolist()])

    def sample_frames(self, n: int) -> torch.Tensor:
        """Clouds ``(n, N, 3)`` of frames drawn uniformly and independently from the split's
        episodes, with the sampler's generator (so a resumed run draws what it would have)."""
        pick = self.rows[torch.randint(len(self.rows), (n,), generator=self.sampler.generator)]
        return ranges_to_cloud(self.dataset.frames["ranges"][pick], self.directions)

    def sample(self) -> TensorDict:
        frames, info = self.buffer.sample(return_info=True)  # (B·T) rows from the memory map
        b, t = self.clips, self.clip_steps
        actions = self._blocks(torch.as_tensor(info["index"]).reshape(b, t))
        return TensorDict({
            "point_cloud": ranges_to_cloud(frames["ranges"], self.directions).reshape(b, t, -1, 3),
            "action": (actions - self.mean) / self.std,
            "state": frames["state"].reshape(b, t, -1),
            "episode": frames["episode"].reshape(b, t),
        }, [b, t])

    def _blocks(self, rows: torch.Tensor) -> torch.Tensor:
        """The 5 raw actions after each frame row, concatenated: ``(B, T, 5·A)``."""
        idx = rows[..., None] + torch.arange(self.frameskip)
        return self.dataset.frames["action"][idx.reshape(-1)].reshape(*rows.shape, -1)


class LatentWindows(TrainingWindows):
    """Windows of precomputed per-frame latents ``latent (B, T, D)`` in place of clouds: the frozen
    token grids of Vox-WM and frozen-wm, computed once for every row of the dataset, or a frozen
    point encoder's latents of the :func:`aligned_rows` only (``aligned=True``: windows start there).

    Examples:
        >>> grids = encode_rows(model, ds, np.arange(len(ds)), "runs/vox/tokens", key)  # doctest: +SKIP
        >>> LatentWindows(ds, grids, steps=2, batch_size=8).sample()["latent"].shape     # doctest: +SKIP
        torch.Size([8, 2, 2250])
    """

    def __init__(self, dataset: Dataset, latents, steps: int, split: str = "train", batch_size: int = 128,
                 val_fraction: float = 0.1, seed: int = 0, frameskip: int = FRAMESKIP,
                 aligned: bool = False) -> None:
        super().__init__(dataset, steps, split, batch_size, val_fraction, seed, frameskip, aligned=aligned)
        self.latents = torch.as_tensor(latents)
        if self.latents.shape[0] != len(dataset):
            raise DatasetError(f"{len(self.latents)} latents for a dataset of {len(dataset)} frames")
        if aligned and not torch.isfinite(self.latents[aligned_rows(dataset, frameskip)]).all():
            raise DatasetError("latents of aligned frames, which the windows draw, are missing or not finite")

    def sample(self) -> TensorDict:
        b, t = self.batch_size, self.steps
        rows = self.sampler.sample(None, b * t)[0].reshape(b, t)
        return TensorDict({"latent": self.latents[rows].float(),
                           "action": (self._blocks(rows) - self.mean) / self.std,
                           "state": self.dataset.frames["state"][rows.reshape(-1)].reshape(b, t, -1),
                           "episode": self.dataset.frames["episode"][rows.reshape(-1)].reshape(b, t)}, [b, t])
