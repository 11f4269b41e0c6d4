"""Target-to-latent heads: a commanded 3-D target (and optionally the current latent) → a goal latent.

The planner is usually told where to go by a goal scan, encoded by the world model. A head trained
here replaces that scan by the low-dimensional target the env emits as ``goal_target`` (paper §3.2.2):
the cube's position (Cube), the agent's (Two-Room), agent and block positions plus the block's
heading (Push-T), wrist and fingertip (Reacher), all in the sensor frame. Positions are normalised
by the encoder's workspace map ``(p − c) / s`` and lifted by 32-band Fourier features plus the raw
coordinates; headings and the current latent ``z_t`` enter by a Linear added to that code.

Two heads share this interface:

- ``mlp``: a pre-norm residual MLP regressing the (standardised) goal latent, the conditional mean;
- ``shortcut``: a one-step flow model (Frans et al., shortcut models). An AdaLN-zero residual MLP
  predicts the velocity from noise to latent, conditioned on the target code, the flow time and the
  step size; trained by flow matching plus self-consistency (one step of ``2d`` = two steps of ``d``
  of an EMA copy), sampled in one step of size 1. Where several latents share a target (Cube: the
  arm is free at the goal) it returns one of them rather than their average.

Without ``z_t`` a target that leaves part of the scene free maps to the average over that part; with
it (``use_z``) the head only has to supply what changes. A head belongs to the world model whose
frozen encoder made its training latents: :class:`TargetHead` records that model's weights hash and
refuses any other (:meth:`TargetHead.check_world_model`).

Examples:
    >>> cfg = TargetConfig(head="shortcut", use_z=True, width=32, hidden=64, blocks=2)
    >>> head = TargetHead(cfg, scene="tworoom", latent_dim=8, centre=(4.29, 0.0, 0.29), scale=1.77)
    >>> head(torch.tensor([[4.0, 0.2, 0.1]]), z=torch.zeros(1, 8)).shape
    torch.Size([1, 8])
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.models.cards import (check_entries, check_state, check_types, file_sha256, load_weights,
                                         read_card, seal_card, verify_card, weights_file)
from torchrl_pcjepa.models.encoder import fourier_features
from torchrl_pcjepa.versions import package_versions

__all__ = ["TargetConfig", "TargetHead", "TargetMLP", "TargetShortcut", "TARGET_POSITIONS", "HEADS",
           "target_preset", "save_target_head", "load_target_head", "TargetHeadError", "ema_copy"]

HEADS = ("mlp", "shortcut")
HEAD_FORMAT = "torchrl-pcjepa-target-head"
# Values of a scene's target that are positions (3 per point); the rest are unit headings.
TARGET_POSITIONS = {"cube": 3, "tworoom": 3, "pusht": 6, "reacher": 6}


class TargetHeadError(ValueError):
    """A target head that cannot be used: unreadable files, or another world model's head."""


@dataclass
class TargetConfig:
    """A head and its training (paper Appendix B): 32 Fourier bands over 0.013–2.0, width 1024,
    hidden 2048, 4 residual blocks; pairs ±5…±25 env steps apart with 5 mm jitter; AdamW 3e-4,
    weight decay 1e-4, 60 epochs at batch 4096; shortcut: EMA 0.999, steps down to 1/128."""

    head: str = "mlp"
    use_z: bool = False
    bands: int = 32
    wavelengths: tuple[float, float] = (2.0, 0.013)
    width: int = 1024
    hidden: int = 2048
    blocks: int = 4
    min_offset: int = 5
    max_offset: int = 25
    jitter: float = 0.005
    lr: float = 3e-4
    weight_decay: float = 1e-4
    epochs: int = 60
    batch_size: int = 4096
    ema: float = 0.999
    max_doublings: int = 7  # smallest shortcut step 2^-7 = 1/128
    bootstrap_fraction: float = 0.25
    seed: int = 0

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"unknown target head {self.head!r}; valid: {', '.join(HEADS)}")
        if not 1 <= self.min_offset <= self.max_offset:
            raise ValueError(f"offsets must satisfy 1 <= min_offset <= max_offset, got "
                             f"{self.min_offset}, {self.max_offset}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TargetConfig":
        """The configuration a card holds; a field this version does not know is refused."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown TargetConfig fields {sorted(unknown)}")
        d = dict(d)
        if isinstance(d.get("wavelengths"), list):
            d["wavelengths"] = tuple(d["wavelengths"])
        return cls(**d)


def target_preset(name: str, head: str = "mlp", use_z: bool = False) -> TargetConfig:
    """The paper's head (``"paper"``) or one that trains in minutes on two CPU cores (``"cpu"``:
    width 256, hidden 512, 3 blocks, batch 256, EMA 0.995, shortcut steps down to 1/16; 30 epochs
    for the MLP, 150 for the shortcut).

    A CPU run takes a few thousand steps: over those a 0.999 average would still hold mostly the
    initial weights, and self-consistency has to carry the one-step map up through fewer doublings
    (on a two-mode test, 1,500 steps put 88 % of one-step samples on a mode with steps down to 1/8).
    It carries it up one doubling at a time: on 100 Two-Room episodes (24 steps an epoch) the
    one-step sample's validation error stays near that of a random latent (1.8 against the MLP's
    0.06, standardised) through 30 epochs and falls to 0.08 by epoch 150.

    Examples:
        >>> target_preset("cpu", "shortcut").epochs, target_preset("cpu").epochs, target_preset("paper").hidden
        (150, 30, 2048)
    """
    cfg = TargetConfig(head=head, use_z=use_z)
    if name == "cpu":
        return dataclasses.replace(cfg, width=256, hidden=512, blocks=3, batch_size=256, ema=0.995, max_doublings=4,
                                   epochs=150 if head == "shortcut" else 30)
    if name != "paper":
        raise ValueError(f"unknown preset {name!r}; valid: paper, cpu")
    return cfg


class _Residual(nn.Module):
    """Pre-norm residual MLP block."""

    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class _AdaLNZero(nn.Module):
    """Residual MLP block whose LayerNorm shift, scale and output gate come from a conditioning
    vector; the gate starts at zero, so every block starts as the identity."""

    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))
        self.mod = nn.Sequential(nn.SiLU(), nn.Linear(width, 3 * width))
        nn.init.zeros_(self.mod[1].weight)
        nn.init.zeros_(self.mod[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale, gate = self.mod(cond).chunk(3, -1)
        return x + gate * self.mlp(self.norm(x) * (1 + scale) + shift)


class _Conditioning(nn.Module):
    """Fourier code of the normalised positions plus a Linear of the headings and ``z_t``."""

    def __init__(self, cfg: TargetConfig, positions: int, others: int, width: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.code = nn.Linear(positions * (2 * cfg.bands + 1), width)
        self.others = nn.Linear(others, width) if others else None

    def forward(self, pos: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        code = torch.cat([fourier_features(pos, self.cfg.bands, *self.cfg.wavelengths), pos], -1)
        h = self.code(code)
        return h if self.others is None else h + self.others(others)


class TargetMLP(nn.Module):
    """The residual MLP head: conditioning → ``blocks`` pre-norm residual blocks → standardised latent."""

    def __init__(self, cfg: TargetConfig, positions: int, others: int, latent_dim: int) -> None:
        super().__init__()
        self.cond = _Conditioning(cfg, positions, others, cfg.width)
        self.blocks = nn.Sequential(*(_Residual(cfg.width, cfg.hidden) for _ in range(cfg.blocks)))
        self.out = nn.Sequential(nn.LayerNorm(cfg.width), nn.Linear(cfg.width, latent_dim))

    def forward(self, pos: torch.Tensor, others: torch.Tensor | None) -> torch.Tensor:
        return self.out(self.blocks(self.cond(pos, others)))


def _scalar_code(x: torch.Tensor, width: int) -> torch.Tensor:
    """Sinusoidal code of a scalar in [0, 1] (flow time, step size), as diffusion models embed time."""
    freqs = torch.exp(torch.linspace(0, math.log(1000.0), width // 2, device=x.device))
    ang = x[..., None] * freqs
    return torch.cat([ang.sin(), ang.cos()], -1)


class TargetShortcut(nn.Module):
    """The shortcut head: velocity ``v(x_t, t, d | target, z_t)`` of the flow from noise to latent."""

    def __init__(self, cfg: TargetConfig, positions: int, others: int, latent_dim: int) -> None:
        super().__init__()
        self.cond = _Conditioning(cfg, positions, others, cfg.width)
        self.time = nn.Sequential(nn.Linear(64, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
        self.step = nn.Sequential(nn.Linear(64, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
        self.inp = nn.Linear(latent_dim, cfg.width)
        self.blocks = nn.ModuleList(_AdaLNZero(cfg.width, cfg.hidden) for _ in range(cfg.blocks))
        self.final = _AdaLNZero(cfg.width, cfg.hidden)
        self.out = nn.Linear(cfg.width, latent_dim)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = cond + self.time(_scalar_code(t, 64)) + self.step(_scalar_code(d, 64))
        h = self.inp(x)
        for blk in self.blocks:
            h = blk(h, c)
        return self.out(self.final(h, c))

    def forward(self, pos: torch.Tensor, others: torch.Tensor | None, noise: torch.Tensor) -> torch.Tensor:
        """One step of size 1 from ``noise`` (standard normal) to a standardised latent."""
        cond = self.cond(pos, others)
        zeros = noise.new_zeros(noise.shape[:-1])
        return noise + self.velocity(noise, zeros, zeros + 1, cond)


class TargetHead(nn.Module):
    """A target-to-latent head with its normalisations and input checks.

    Holds the target layout of its scene, the encoder's workspace affine, the standardisation of the
    training latents, and the range of the training targets: a target outside that range by more
    than a quarter of its span (plus 5 cm) is refused as outside the workspace the head has seen.

    Args:
        cfg: the head (:class:`TargetConfig`).
        scene: the scene (sets how many target values are positions, :data:`TARGET_POSITIONS`).
        latent_dim: the world model's latent width.
        centre, scale: the world model's workspace affine.
        target_dim: the scene's target size (positions + headings).
    """

    def __init__(self, cfg: TargetConfig, scene: str, latent_dim: int, centre, scale: float,
                 target_dim: int | None = None) -> None:
        super().__init__()
        if scene not in TARGET_POSITIONS:
            raise ValueError(f"unknown scene {scene!r}; valid: {', '.join(sorted(TARGET_POSITIONS))}")
        self.cfg, self.scene, self.latent_dim = cfg, scene, latent_dim
        self.positions = TARGET_POSITIONS[scene]
        self.target_dim = target_dim or self.positions + (3 if scene == "pusht" else 0)
        headings = self.target_dim - self.positions
        others = headings + (latent_dim if cfg.use_z else 0)
        net = TargetShortcut if cfg.head == "shortcut" else TargetMLP
        self.net = net(cfg, self.positions, others, latent_dim)
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32).repeat(self.positions // 3))
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.register_buffer("latent_mean", torch.zeros(latent_dim))
        self.register_buffer("latent_std", torch.ones(latent_dim))
        self.register_buffer("target_low", torch.full((self.positions,), -math.inf))
        self.register_buffer("target_high", torch.full((self.positions,), math.inf))
        self.world_model_sha256: str | None = None

    def set_statistics(self, latents: torch.Tensor, targets: torch.Tensor) -> None:
        """Standardise with the training latents; accept targets within the training range (+ margin)."""
        self.latent_mean.copy_(latents.mean(0))
        self.latent_std.copy_(latents.std(0).clamp_min(1e-6))
        pos = targets[:, :self.positions]
        lo, hi = pos.amin(0), pos.amax(0)
        margin = 0.25 * (hi - lo) + 0.05
        self.target_low.copy_(lo - margin)
        self.target_high.copy_(hi + margin)

    def check_target(self, target: torch.Tensor) -> None:
        """Refuse a target of the wrong size, with non-finite values, or far outside the workspace."""
        if target.shape[-1] != self.target_dim:
            raise ValueError(f"a {self.scene} target has {self.target_dim} values "
                             f"({self.positions} position, {self.target_dim - self.positions} heading), "
                             f"got shape {tuple(target.shape)}")
        if not torch.isfinite(target).all():
            raise ValueError(f"target holds non-finite values: {target.tolist()}")
        pos = target[..., :self.positions]
        out = (pos < self.target_low) | (pos > self.target_high)
        if out.any():
            i = int(out.reshape(-1, self.positions).any(0).nonzero()[0])
            raise ValueError(f"target position value {i} = {pos.reshape(-1, self.positions)[:, i].tolist()} m "
                             f"lies outside the {self.scene} workspace the head was trained on "
                             f"([{float(self.target_low[i]):.3f}, {float(self.target_high[i]):.3f}] m, "
                             "sensor frame)")

    def check_world_model(self, weights_sha256: str) -> None:
        """Refuse to serve a world model other than the one whose encoder made the training latents."""
        if self.world_model_sha256 is not None and weights_sha256 != self.world_model_sha256:
            raise TargetHeadError(f"this target head was trained on the latents of the world model with "
                                  f"weights {self.world_model_sha256[:12]}…, not {weights_sha256[:12]}…: "
                                  "train a head for this model (pcjepa train-goal)")

    def inputs(self, target: torch.Tensor, z: torch.Tensor | None):
        """Normalised positions and the Linear's input (headings ‖ standardised ``z_t``)."""
        pos = (target[..., :self.positions] - self.centre) / self.scale
        others = [target[..., self.positions:]] if self.target_dim > self.positions else []
        if self.cfg.use_z:
            if z is None:
                raise ValueError("this head is conditioned on the current latent: pass z")
            others.append(self.standardise(z))
        return pos, (torch.cat(others, -1) if others else None)

    def standardise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.latent_mean) / self.latent_std

    def forward(self, target: torch.Tensor, z: torch.Tensor | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """Goal latents ``(..., D)`` for targets ``(..., T)`` (and current latents ``z`` (..., D)).

        The shortcut head samples from ``noise`` (standard normal, drawn from torch's global
        generator when omitted); the MLP head ignores it.
        """
        self.check_target(target)
        pos, others = self.inputs(target.float(), None if z is None else z.float())
        if self.cfg.head == "shortcut":
            if noise is None:
                noise = torch.randn(*target.shape[:-1], self.latent_dim, device=target.device)
            std = self.net(pos, others, noise)
        else:
            std = self.net(pos, others)
        return std * self.latent_std + self.latent_mean

    def loss(self, target: torch.Tensor, z_goal: torch.Tensor, z: torch.Tensor | None = None,
             ema: nn.Module | None = None) -> torch.Tensor:
        """The training loss on a batch of pairs (standardised latent units).

        MLP: mean squared error to the goal latent. Shortcut: flow matching on ``1 −
        bootstrap_fraction`` of the batch, self-consistency against ``ema`` (the EMA copy of the
        velocity network) on the rest. Flow matching trains the finest step, ``2^-max_doublings``,
        the smallest one the self-consistency targets query: each larger step is then learnt from
        two of the next smaller, down to one the data fits (at step 0 instead, the finest step
        would never be trained and the one-step sample would stand on an untrained chain).
        """
        pos, others = self.inputs(target, z)
        x1 = self.standardise(z_goal)
        if self.cfg.head == "mlp":
            return (self.net(pos, others) - x1).square().mean()
        net, cfg = self.net, self.cfg
        b = x1.shape[0]
        nb = int(round(b * cfg.bootstrap_fraction))
        x0 = torch.randn_like(x1)
        cond = net.cond(pos, others)
        # Flow matching: uniform t on the finest grid, the finest step size, velocity x1 − x0.
        finest = 2 ** cfg.max_doublings
        t = torch.randint(0, finest, (b - nb,), device=x1.device) / finest
        xt = (1 - t[:, None]) * x0[nb:] + t[:, None] * x1[nb:]
        flow = (net.velocity(xt, t, torch.full_like(t, 1 / finest), cond[nb:]) - (x1[nb:] - x0[nb:])).square().mean()
        if nb == 0:
            return flow
        # Self-consistency: a step of 2d equals two EMA steps of d, with t on the grid of 2d.
        k = torch.randint(1, cfg.max_doublings + 1, (nb,), device=x1.device)
        d = 0.5 ** k.float()
        t = torch.floor(torch.rand(nb, device=x1.device) / (2 * d)) * 2 * d
        xt = (1 - t[:, None]) * x0[:nb] + t[:, None] * x1[:nb]
        teacher = net if ema is None else getattr(ema, "module", ema)
        with torch.no_grad():
            c = teacher.cond(pos[:nb], None if others is None else others[:nb])
            v1 = teacher.velocity(xt, t, d, c)
            v2 = teacher.velocity(xt + d[:, None] * v1, t + d, d, c)
        boot = (net.velocity(xt, t, 2 * d, cond[:nb]) - (v1 + v2) / 2).square().mean()
        return (flow * (b - nb) + boot * nb) / b


def save_target_head(path, head: TargetHead, **info) -> Path:
    """Write ``path.safetensors`` then its card ``path.json`` (format, config, scene, the world
    model it belongs to, weights hash, ``info``, the package versions), sealed by its ``card_sha256``."""
    stem = Path(path).with_suffix("") if Path(path).suffix in (".json", ".safetensors") else Path(path)
    weights, card = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}
    atomic_write(weights, lambda p: save_file(state, str(p)))
    body = seal_card({"format": HEAD_FORMAT, "scene": head.scene, "config": head.cfg.to_dict(),
                      "latent_dim": head.latent_dim, "target_dim": head.target_dim,
                      "workspace": {"centre": head.centre[:3].tolist(), "scale": float(head.scale)},
                      "world_model_sha256": head.world_model_sha256, "weights": weights.name,
                      "weights_sha256": file_sha256(weights), **info, "versions": package_versions()})
    atomic_write(card, lambda p: p.write_text(json.dumps(body, indent=1, allow_nan=False)))
    return card


# A head card's entries and their JSON types.
_ENTRIES = {"scene": str, "config": dict, "latent_dim": int, "target_dim": int, "workspace": dict,
            "weights": str, "weights_sha256": str}


def load_target_head(path, world_model=None, trust: bool = False) -> TargetHead:
    """Rebuild a head from its card and weights, refusing edited, damaged or mismatched files; with
    ``world_model`` (a loaded :class:`~torchrl_pcjepa.models.WorldModel`), refuse a head trained
    for another model or of another latent size. ``trust`` loads a card whose ``card_sha256`` is
    missing or does not match, or that names no world model.

    Examples:
        >>> head = load_target_head("runs/cube-goal/head.json", load_world_model("cube.json"))  # doctest: +SKIP
    """
    card_path = Path(path).with_suffix(".json")
    card = read_card(card_path, TargetHeadError, HEAD_FORMAT)
    if card.get("format") != HEAD_FORMAT:
        raise TargetHeadError(f"{card_path} is not a {HEAD_FORMAT} card")
    verify_card(card_path, card, TargetHeadError, trust, "--trust-card")
    check_entries(card_path, card, _ENTRIES, TargetHeadError)
    if card["scene"] not in TARGET_POSITIONS:
        raise TargetHeadError(f"{card_path}: unknown scene {card['scene']!r}; valid: {', '.join(sorted(TARGET_POSITIONS))}")
    ws = card["workspace"]
    check_entries(card_path, ws, {"centre": list, "scale": float}, TargetHeadError)
    try:
        cfg = TargetConfig.from_dict(card["config"])
    except (TypeError, ValueError) as err:
        raise TargetHeadError(f"{card_path}: its configuration is malformed: {err}") from None
    why = check_types(cfg)
    if why:
        raise TargetHeadError(f"{card_path}: {why}")
    weights = weights_file(card_path, card, TargetHeadError)
    if file_sha256(weights) != card["weights_sha256"]:
        raise TargetHeadError(f"{weights} does not match the SHA-256 in {card_path.name}")
    state = load_weights(weights, TargetHeadError)
    wm_sha = card.get("world_model_sha256")
    if not isinstance(wm_sha, str) and not (wm_sha is None and trust):
        raise TargetHeadError(f"{card_path} names no world model (world_model_sha256 {wm_sha!r}), so it "
                              "cannot be checked against one; load it with trust=True (--trust-card) to use it anyway")
    try:
        head = TargetHead(cfg, card["scene"], card["latent_dim"], ws["centre"], ws["scale"], card["target_dim"])
    except (ValueError, TypeError, RuntimeError) as err:
        raise TargetHeadError(f"{card_path}: its configuration does not build a head ({err})") from None
    # A head saved before its statistics were set accepts any target: its range is infinite.
    check_state(weights, state, head, TargetHeadError, unbounded=("target_low", "target_high"))
    head.load_state_dict(state)
    head.world_model_sha256 = wm_sha
    head.card = card
    if world_model is not None:
        if world_model.scene != head.scene:
            raise TargetHeadError(f"{card_path} is a {head.scene} head, the world model is for {world_model.scene}")
        head.check_world_model(world_model.card["weights_sha256"])
        latent = world_model.model.latent_dim
        if head.latent_dim != latent:
            raise TargetHeadError(f"{card_path} makes latents of {head.latent_dim} values, the world model's "
                                  f"have {latent}")
    return head.eval()


def ema_copy(head: TargetHead, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """The EMA copy of a head's network that the shortcut's self-consistency targets come from."""
    return torch.optim.swa_utils.AveragedModel(
        copy.deepcopy(head.net), multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay))
