"""Training a target-to-latent head on a frozen world model's latents (``pcjepa train-goal``).

1. The dataset's frames (every frame of ``episodes`` episodes drawn by the seed, or all) go once
   through the frozen encoder; the latents are cached in whole chunks under ``OUT/latents`` (or a
   shared ``--cache``), so a killed run re-encodes nothing it finished.
2. Pairs are two frames of one episode ``min_offset``…``max_offset`` env steps apart in either
   direction: ``z_t`` from the first, target and goal latent from the second, with Gaussian jitter
   (5 mm) on the target's positions. Episodes split into training and validation as the world
   model's own training splits them (same fraction and seed), so validation episodes are unseen.
3. After each epoch the head is scored on fixed validation pairs; the best epoch is kept as
   ``OUT/head.json`` / ``.safetensors`` (for the shortcut head, its EMA weights, which it samples
   with), the trainer state in ``OUT/trainer.pt``, one row per epoch in ``OUT/log.jsonl``.

The validation score is the mean squared error of the predicted goal latent in standardised latent
units (``val_mse``); ``val_ratio`` is the median of ``|ẑ_g − z_g|² / |z_t − z_g|²``, below 1 when the
head lands closer to the true goal latent than the current latent is.
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa.paths import recorded_path
from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.data.latents import encode_rows
from torchrl_pcjepa.data.windows import split_episodes
from torchrl_pcjepa.models.checkpoint import load_world_model
from torchrl_pcjepa.models.config import SCENE_GEOMETRY
from torchrl_pcjepa.models.target import TargetConfig, TargetHead, ema_copy, save_target_head
from torchrl_pcjepa.progress import progress_bar

__all__ = ["train_goal", "PairSampler"]


class PairSampler:
    """Same-episode frame pairs ``(i, j)`` with ``min ≤ |j − i| ≤ max`` over cached frame indices.

    Args:
        bounds: ``(E, 2)`` first cache index and frame count of each episode.
        min_offset, max_offset: the offset range in env steps.
        generator: the torch generator that draws pairs.

    Examples:
        >>> s = PairSampler(torch.tensor([[0, 30], [30, 40]]), 5, 25, torch.Generator().manual_seed(0))
        >>> i, j = s.sample(1000)
        >>> bool(((j - i).abs() >= 5).all() and ((j - i).abs() <= 25).all())
        True
    """

    def __init__(self, bounds: torch.Tensor, min_offset: int, max_offset: int, generator: torch.Generator) -> None:
        bounds = bounds[bounds[:, 1] > min_offset]
        if len(bounds) == 0:
            raise ValueError(f"no episode has more than {min_offset} frames: no pair {min_offset} steps apart")
        frames = torch.cat([torch.arange(s, s + n) for s, n in bounds.tolist()])
        first = torch.cat([torch.full((n,), s) for s, n in bounds.tolist()])
        last = first + torch.cat([torch.full((n,), n - 1) for _, n in bounds.tolist()])
        self.lo, self.hi, self.generator = min_offset, max_offset, generator
        # Frames in the middle of a short episode may have no partner at all: they are not drawn.
        has = self._partners(frames, first, last).sum(0) > 0
        self.frames, self.first, self.last = frames[has], first[has], last[has]

    def _partners(self, i, first, last) -> torch.Tensor:
        """``(2, n)`` how many valid partners lie before and after each frame."""
        span = self.hi - self.lo + 1
        return torch.stack([(i - self.lo - first + 1).clamp(0, span), (last - i - self.lo + 1).clamp(0, span)])

    def __len__(self) -> int:
        return len(self.frames)

    def sample(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.generator
        pick = torch.randint(len(self.frames), (n,), generator=g)
        i = self.frames[pick]
        # The partner is drawn among the offsets the episode allows, so every draw is a valid pair.
        below, above = self._partners(i, self.first[pick], self.last[pick])
        u = (torch.rand(n, generator=g) * (below + above)).long()
        j = torch.where(u < below, i - self.lo - u, i + self.lo + (u - below))
        return i, j


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _episode_subset(train_ids: torch.Tensor, val_ids: torch.Tensor, episodes: int | None, seed: int) -> torch.Tensor:
    """``episodes`` episode ids drawn by ``seed``, training and validation episodes in the split's
    proportion (at least one of each), or all of them."""
    total = len(train_ids) + len(val_ids)
    if episodes is None or episodes >= total:
        return torch.cat([train_ids, val_ids]).sort().values
    n_val = min(len(val_ids), max(1, round(episodes * len(val_ids) / total)))
    g = torch.Generator().manual_seed(seed)
    pick = [ids[torch.randperm(len(ids), generator=g)[:n]] for ids, n in ((train_ids, episodes - n_val), (val_ids, n_val))]
    return torch.cat(pick).sort().values


def train_goal(ckpt, data, out, cfg: TargetConfig, episodes: int | None = None, resume: bool = False,
               cache=None, val_pairs: int = 2048, batch_encode: int = 64, progress: bool = True,
               backbone=None, trust: bool = False) -> dict:
    """Train ``cfg``'s head for the world model ``ckpt`` on the dataset ``data`` into ``out``.

    Returns the best epoch's log row. ``episodes`` limits the encoded episodes (drawn by
    ``cfg.seed``, which also seeds the head's initial weights and its pairs); ``resume`` continues
    ``out``'s run from its last finished epoch; ``cache`` is the latent cache (default
    ``out/latents``): heads of one model on one dataset can share one. ``backbone`` and ``trust``
    go to :func:`~torchrl_pcjepa.models.load_world_model`. A non-finite target or training loss
    stops the run before anything of its epoch is saved.
    """
    out = Path(out)
    if (out / "trainer.pt").exists() and not resume:
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    wm = load_world_model(ckpt, backbone=backbone, trust=trust)
    ds = open_dataset(data)
    ds.check_scene(wm.scene)
    card = wm.card
    num = len(ds.meta.episodes)
    train_ids, val_ids = split_episodes(num, card["config"]["train"]["val_fraction"], card["config"]["train"]["seed"])
    chosen = _episode_subset(train_ids, val_ids, episodes, cfg.seed)
    bounds = ds.episode_bounds[chosen]
    rows = np.concatenate([np.arange(s, s + n) for s, n in bounds.tolist()])
    key = {"world_model_sha256": card.get("weights_sha256"),
           "dataset_meta_sha256": _sha256(Path(ds.folder) / "meta.json")}
    latents = torch.from_numpy(encode_rows(wm.model, ds, rows, cache or out / "latents", key, batch_encode,
                                           progress=progress))
    targets = ds.frames["target"][torch.as_tensor(rows)].float()
    if not torch.isfinite(targets).all():
        bad = int(rows[int((~torch.isfinite(targets)).any(1).nonzero()[0])])
        raise FloatingPointError(f"{ds.folder}: the target of row {bad} holds non-finite values")
    starts = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.int64), bounds[:, 1]]), 0)[:-1]
    cache_bounds = torch.stack([starts, bounds[:, 1]], 1)
    is_val = torch.isin(chosen, val_ids)
    if is_val.all() or not is_val.any():
        raise ValueError(f"{len(chosen)} episodes give no training/validation split: use more episodes")

    # A point model's own affine; a token model has none, and the scene's (the same numbers) serves.
    geo = SCENE_GEOMETRY[wm.scene]
    ws = card.get("workspace", {"centre": geo.centre, "scale": geo.scale})
    torch.manual_seed(cfg.seed)  # the head's initial weights, then the shortcut's noise
    head = TargetHead(cfg, wm.scene, latents.shape[1], ws["centre"], ws["scale"], ds.meta.target_dim)
    head.world_model_sha256 = card.get("weights_sha256")
    train_frames = torch.cat([torch.arange(s, s + n) for s, n in cache_bounds[~is_val].tolist()])
    head.set_statistics(latents[train_frames], targets[train_frames])
    gen = torch.Generator().manual_seed(cfg.seed)
    pairs = PairSampler(cache_bounds[~is_val], cfg.min_offset, cfg.max_offset, gen)
    vi, vj = PairSampler(cache_bounds[is_val], cfg.min_offset, cfg.max_offset,
                         torch.Generator().manual_seed(cfg.seed + 1)).sample(val_pairs)
    val_noise = torch.randn(val_pairs, latents.shape[1], generator=torch.Generator().manual_seed(cfg.seed + 2))
    opt = torch.optim.AdamW(head.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = ema_copy(head, cfg.ema) if cfg.head == "shortcut" else None
    steps_per_epoch = max(1, len(pairs) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * steps_per_epoch)
    epoch, best = 0, None
    state_path, log_path = out / "trainer.pt", out / "log.jsonl"
    if resume and state_path.exists():
        saved = _trainer_state(state_path)
        if saved["config"] != cfg.to_dict() or saved["key"] != key or saved["episodes"] != chosen.tolist():
            raise ValueError(f"--resume: {out} was started with another head, world model or dataset")
        try:
            head.load_state_dict(saved["head"])
            opt.load_state_dict(saved["optimizer"])
            sched.load_state_dict(saved["scheduler"])
            if ema is not None:
                ema.load_state_dict(saved["ema"])
            gen.set_state(saved["generator"])
            torch.set_rng_state(saved["torch_rng"])
        except (RuntimeError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"--resume: {state_path} does not fit this head ({err}); delete it to start "
                             "over") from None
        epoch, best = saved["epoch"], saved["best"]
    if log_path.exists():  # rows of epochs the checkpoint never saved go
        kept = [line for line in log_path.read_text().splitlines() if (_row_epoch(line) or epoch + 1) <= epoch]
        atomic_write(log_path, lambda tmp: tmp.write_text("".join(line + "\n" for line in kept)))
    jitter = torch.zeros(head.target_dim)
    jitter[:head.positions] = cfg.jitter
    bar = progress_bar(total=cfg.epochs * steps_per_epoch, initial=epoch * steps_per_epoch,
                       desc=f"training {cfg.head} head{' with z_t' if cfg.use_z else ''} on {wm.scene}",
                       disable=not progress)
    t0 = time.time()
    while epoch < cfg.epochs:
        head.train()
        for _ in range(steps_per_epoch):
            i, j = pairs.sample(cfg.batch_size)
            target = targets[j] + torch.randn(len(j), head.target_dim, generator=gen) * jitter
            loss = head.loss(target, latents[j], latents[i] if cfg.use_z else None, ema)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"{out}: the training loss is {loss.item()} in epoch {epoch + 1}; the "
                                         "run stops before saving anything of this epoch")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(head.net)
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        epoch += 1
        scored = _with_net(head, ema)
        row = {"epoch": epoch, "train_loss": loss.item(), "seconds": time.time() - t0,
               **validate(scored, targets[vj], latents[vj], latents[vi], val_noise)}
        if best is None or row["val_mse"] < best["val_mse"]:
            best = row
            save_target_head(out / "head", scored, world_model=recorded_path(ckpt),
                             dataset=recorded_path(ds.folder), episodes=len(chosen), **row)
        out.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        state = {"config": cfg.to_dict(), "key": key, "episodes": chosen.tolist(), "head": head.state_dict(),
                 "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                 "ema": None if ema is None else ema.state_dict(), "generator": gen.get_state(),
                 "torch_rng": torch.get_rng_state(), "epoch": epoch, "best": best}
        atomic_write(state_path, lambda tmp: torch.save(state, tmp))
    bar.close()
    return best


# What a trainer.pt holds; a file without one of these is not this trainer's.
_STATE_KEYS = ("config", "key", "episodes", "head", "optimizer", "scheduler", "ema", "generator", "torch_rng",
               "epoch", "best")


def _trainer_state(path: Path) -> dict:
    """The saved trainer state, refused with one line when the file is not one."""
    try:
        saved = torch.load(path, weights_only=True)
    except Exception as err:  # torch.load raises many types for a damaged or foreign file
        raise ValueError(f"--resume: {path} is not a readable trainer state ({type(err).__name__}: "
                         f"{str(err).splitlines()[0] if str(err) else ''}); delete it to start over") from None
    missing = [k for k in _STATE_KEYS if not isinstance(saved, dict) or k not in saved]
    if missing:
        raise ValueError(f"--resume: {path} is not a train-goal trainer state (it lacks {', '.join(missing)}); "
                         "delete it to start over")
    return saved


def _row_epoch(line: str):
    """A log row's epoch, or None for a line a kill cut short."""
    try:
        return json.loads(line).get("epoch")
    except (json.JSONDecodeError, AttributeError):
        return None


def _with_net(head: TargetHead, ema) -> TargetHead:
    """The head as it is scored and saved: the shortcut samples with its EMA network."""
    if ema is None:
        return head
    scored = copy.deepcopy(head)
    scored.net.load_state_dict(ema.module.state_dict())
    return scored


@torch.no_grad()
def validate(head: TargetHead, target: torch.Tensor, z_goal: torch.Tensor, z_now: torch.Tensor,
             noise: torch.Tensor) -> dict:
    """``val_mse`` (standardised units) and ``val_ratio`` (median |ẑ_g − z_g|² / |z_t − z_g|²)."""
    head.eval()
    pred = head(target, z_now if head.cfg.use_z else None, noise)
    mse = (head.standardise(pred) - head.standardise(z_goal)).square().mean()
    ratio = (pred - z_goal).square().sum(-1) / (z_now - z_goal).square().sum(-1).clamp_min(1e-12)
    return {"val_mse": float(mse), "val_ratio": float(ratio.median()),
            "val_closer": float((ratio < 1).float().mean())}
