"""A whole frozen-encoder token world model in one file: Vox-WM and Utonia-WM (paper §3.2.1, App. A).

    s_t   = tokens(o_t)                          (C, F): a fixed canonical-frame grid, never trained
    ŝ_t+1 = s_t + head(blocks(s_≤t ‖ embed(a_≤t)))  frame-block-causal over frames × cells
    z_t   = flatten(s_t)                          the latent a planner compares, C·F values
    cost  = Σ_C Σ_F (ŝ_t+H − s_goal)²             summed over tokens
    loss  = MSE(ŝ, s)                             nothing downstream of the tokens can collapse

The state comes from :mod:`~torchrl_pcjepa.models.voxel`: the 25 statistics per cell of Vox-WM, or a
frozen per-point backbone pooled per cell (``frozen-wm``, Utonia-WM when the backbone is Utonia). The
backbone is the user's code: a card only names it, and the network comes from the caller or from
:func:`register_backbone`, never from importing what a file says. Only
the action embedding and DINO-WM's token transformer train: each frame's action block is embedded,
tiled over the frame's cells and concatenated onto each token; a token attends to every token of its
own and earlier frames (the frame-block-causal mask). The readout adds a zero-initialised change to
the input tokens, so an untrained predictor says that nothing moves, which is right for most cells.

The model speaks the same interface as :class:`~torchrl_pcjepa.models.PointJEPA` (``encode``,
``predict``, ``rollout``, ``plan_cost``, ``encoder_module``, ``predictor_module``), so
:class:`~torchrl_pcjepa.planning.LatentEnv`, the planners, the training monitor and ``pcjepa eval``
take it unchanged.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_pcjepa.models.config import PRESETS, SCENE_GEOMETRY, TrainConfig, build_section
from torchrl_pcjepa.models.jepa import Encode, PredictNext, history_groups, slide_rollout
from torchrl_pcjepa.models.voxel import (GRID_DIMS, VOX_FEATURES, FrozenBackboneTokens, GroundPlane, VoxelGrid,
                                         fit_grid, fit_ground_plane, vox_tokens)

__all__ = ["TOKEN_KINDS", "CPU_GRID_DIMS", "TokenConfig", "TokenPredictorConfig", "TokenWorldModelConfig",
           "TokenWorldModel", "token_preset", "fit_canonical_frame", "block_causal_mask", "load_backbone",
           "register_backbone", "registered_backbone"]

TOKEN_KINDS = ("vox-wm", "frozen-wm")
# The CPU preset's grids, chosen on data (scripts/grid_check.py): on 60 pairs of a dataset's frames 1–25 steps apart, the
# rank correlation between the grid cost and the distance of the scene's goal targets. Attention
# over a frame's tokens dominates a CEM solve's cost and grows with their square, so each scene
# takes the best grid of at most about 75 cells. Two-Room: 5×5×3 0.773 (the paper's 10×9×3 0.773,
# 10×9×1 0.769, 7×6×3 0.531): above the floor layer a cell holds the agent's returns alone, whose
# mean offsets place it within the cell. Reacher: 8×8×1 0.835 (8×8×4 0.803, 6×6×2 0.803, 4×4×4
# 0.58). Cube: 6×6×2 0.415 (8×8×4 0.389, 4×4×4 0.29). Push-T (agent and block): 5×5×3 0.757
# (6×6×2 0.671, 8×8×1 0.657, 9×8×1 0.652, the paper's 12×11×2 0.655): the layers above the floor
# separate the block's returns from the agent's.
CPU_GRID_DIMS = {"cube": (6, 6, 2), "reacher": (8, 8, 1), "pusht": (5, 5, 3), "tworoom": (5, 5, 3)}


@dataclass
class TokenConfig:
    """The frozen state: the canonical frame, the grid, and what a cell's token holds."""

    dims: tuple[int, int, int] = (8, 8, 4)
    low: tuple[float, float, float] = (0.0, 0.0, 0.0)
    high: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fitted: bool = False  # whether plane and box come from the dataset (fit_canonical_frame)
    # frozen-wm: the name of the frozen per-point network (an nn.Module, coordinates (M, 3) →
    # features (M, backbone_features)), by convention the "module:factory" the user built it with;
    # only a name, looked up in register_backbone's registry, never imported from a card. Tokens
    # are projected to ``width``. Vox-WM: no backbone, tokens are the 25 statistics.
    backbone: str | None = None
    backbone_features: int = 0
    width: int = 192
    input_scale: float = 1.0  # Utonia's tabletop factor is 4.0
    projection_seed: int = 0

    @property
    def cells(self) -> int:
        return math.prod(self.dims)

    @property
    def features(self) -> int:
        return VOX_FEATURES if self.backbone is None else self.width

    @property
    def grid(self) -> VoxelGrid:
        return VoxelGrid(tuple(self.dims), tuple(self.low), tuple(self.high))

    @property
    def plane(self) -> GroundPlane:
        return GroundPlane(tuple(map(tuple, self.rotation)), tuple(self.origin))


@dataclass
class TokenPredictorConfig:
    """DINO-WM's frame-block-causal token transformer at the point models' depth and widths (App. A);
    its width is the token's plus the action embedding's."""

    depth: int = 6
    heads: int = 16
    head_dim: int = 64
    mlp: int = 2048
    dropout: float = 0.0
    action_embed: int = 10
    context: int = 3
    frameskip: int = 5
    action_dim: int = 10


@dataclass
class TokenWorldModelConfig:
    """Everything that defines a token world model and how its predictor trains."""

    model: str = "vox-wm"
    scene: str = "tworoom"
    preset: str = "paper"
    tokens: TokenConfig = field(default_factory=TokenConfig)
    predictor: TokenPredictorConfig = field(default_factory=TokenPredictorConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TokenWorldModelConfig":
        return cls(model=d["model"], scene=d["scene"], preset=d["preset"],
                   tokens=build_section(TokenConfig, d["tokens"]),
                   predictor=build_section(TokenPredictorConfig, d["predictor"]),
                   train=build_section(TrainConfig, d["train"]))


def token_preset(name: str, scene: str, model: str = "vox-wm", action_size: int = 2,
                 backbone: str | None = None, backbone_features: int = 0) -> TokenWorldModelConfig:
    """The configuration of a token model on ``scene`` at preset ``name`` ("paper" or "cpu").

    Paper: the scene's grid, depth 6, 16 heads × 64, MLP 2048, context 3; AdamW at 1e-3, weight
    decay 1e-3, batch 512, 100 epochs. CPU: a coarser grid (:data:`CPU_GRID_DIMS`), depth 2,
    2 heads × 16, MLP 128, context 1, batch 64, 10 epochs, fp32 (35 k parameters on Two-Room): each
    of a CEM solve's 45,000 candidate steps runs the predictor over every token of a frame, so the
    predictor must be small for a solve to take seconds on a CPU. The plane and the box are fitted
    from the dataset (:func:`fit_canonical_frame`) before training.

    Examples:
        >>> cfg = token_preset("paper", "tworoom")
        >>> cfg.tokens.dims, cfg.tokens.cells, cfg.predictor.context, cfg.train.batch_size
        ((10, 9, 3), 270, 3, 512)
        >>> token_preset("cpu", "tworoom").tokens.cells
        75
    """
    if model not in TOKEN_KINDS:
        raise ValueError(f"unknown token model {model!r}; valid: {', '.join(TOKEN_KINDS)}")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    if scene not in SCENE_GEOMETRY:
        raise ValueError(f"unknown scene {scene!r}; valid: {', '.join(sorted(SCENE_GEOMETRY))}")
    if (model == "frozen-wm") != (backbone is not None):
        raise ValueError("frozen-wm needs a backbone ('module:factory' of the frozen per-point network) and "
                         "vox-wm takes none")
    cfg = TokenWorldModelConfig(model=model, scene=scene, preset=name)
    cfg.tokens = TokenConfig(dims=GRID_DIMS[scene] if name == "paper" else CPU_GRID_DIMS[scene], backbone=backbone,
                             backbone_features=backbone_features,
                             input_scale=4.0 if backbone is not None else 1.0)
    cfg.predictor.action_dim = cfg.predictor.frameskip * action_size
    cfg.train = TrainConfig(lr=1e-3, weight_decay=1e-3, batch_size=512, epochs=100, window=4)
    if name == "cpu":
        cfg.predictor = dataclasses.replace(cfg.predictor, depth=2, heads=2, head_dim=16, mlp=128, context=1)
        cfg.train = dataclasses.replace(cfg.train, batch_size=64, epochs=10, window=2, precision="fp32")
    return cfg


def fit_canonical_frame(cfg: TokenWorldModelConfig, clouds: torch.Tensor) -> TokenWorldModelConfig:
    """``cfg`` with the ground plane and the grid's box fitted on sensor-frame scans ``(F, N, 3)``
    (a spread of the dataset's frames): seeded RANSAC, then the returns' quantiles."""
    plane = fit_ground_plane(clouds)
    grid = fit_grid(clouds, plane, cfg.tokens.dims)
    tokens = dataclasses.replace(cfg.tokens, rotation=plane.rotation, origin=plane.origin, low=grid.low,
                                 high=grid.high, fitted=True)
    return dataclasses.replace(cfg, tokens=tokens)


def load_backbone(spec: str) -> nn.Module:
    """The frozen network named by ``spec``, "module:factory" (the factory is called with no
    arguments): imports ``module``, so ``spec`` must come from the user (a command-line flag they
    typed), never from a file. A backbone that is not installed is a clear error."""
    module, _, factory = spec.partition(":")
    if not module or not factory:
        raise ValueError(f"a backbone is named 'module:factory', got {spec!r}")
    try:
        net = getattr(importlib.import_module(module), factory)()
    except (ImportError, AttributeError) as err:
        raise ValueError(f"backbone {spec!r} is not available ({err}); frozen-wm needs it installed, with its "
                         "weights (docs/models.md says how for Utonia)") from None
    if not isinstance(net, nn.Module):
        raise ValueError(f"backbone {spec!r} returned {type(net).__name__}, not an nn.Module")
    return net


_BACKBONES: dict[str, Callable[[], nn.Module]] = {}


def register_backbone(name: str, factory: Callable[[], nn.Module]) -> None:
    """Make ``factory`` (called with no arguments, returning the frozen per-point ``nn.Module``) the
    backbone of the frozen-wm configurations and cards that name ``name``.

    Examples:
        >>> register_backbone("tiny:mlp", lambda: nn.Linear(3, 8))
        >>> registered_backbone("tiny:mlp")
        Linear(in_features=3, out_features=8, bias=True)
    """
    _BACKBONES[name] = factory


def registered_backbone(name: str) -> nn.Module:
    """A new instance of the backbone registered under ``name`` (:func:`register_backbone`)."""
    if name not in _BACKBONES:
        raise ValueError(f"the frozen-wm backbone {name!r} is not registered: pass the network "
                         f"(load_world_model(..., backbone=net)), register it in your code "
                         f"(register_backbone({name!r}, factory)), or give the command --backbone {name}")
    net = _BACKBONES[name]()
    if not isinstance(net, nn.Module):
        raise ValueError(f"backbone {name!r} returned {type(net).__name__}, not an nn.Module")
    return net


def block_causal_mask(frames: int, cells: int, device=None) -> torch.Tensor:
    """``(T·C, T·C)`` boolean attention mask, True where allowed: a token sees every token of its own
    frame and of earlier frames, none of a later one.

    Examples:
        >>> block_causal_mask(2, 2).int().tolist()
        [[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]]
    """
    frame = torch.arange(frames, device=device).repeat_interleave(cells)
    return frame[:, None] >= frame[None, :]


class _Block(nn.Module):
    """Pre-norm transformer block (DINO-WM's ViT predictor block) with an attention mask."""

    def __init__(self, width: int, heads: int, head_dim: int, mlp: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp, width),
                                 nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        n, t, _ = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(n, t, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        x = x + self.out(y.transpose(1, 2).reshape(n, t, -1))
        return x + self.mlp(self.norm2(x))


class TokenWorldModel(nn.Module):
    """Vox-WM or a frozen-backbone token model (``cfg.model``): frozen grid tokens, a trained predictor.

    Args:
        cfg: the configuration; its plane and box must be fitted (:func:`fit_canonical_frame`).
        backbone: the frozen per-point network of a ``frozen-wm`` model; by default the one
            registered under ``cfg.tokens.backbone`` (:func:`register_backbone`).

    Latents are the flattened grids, ``(..., C·F)``.

    Examples:
        >>> cfg = token_preset("cpu", "tworoom")
        >>> clouds = torch.rand(2, 400, 3) * 4 - 2
        >>> cfg = fit_canonical_frame(cfg, clouds)
        >>> wm = TokenWorldModel(cfg).eval()
        >>> z = wm.encode(clouds)
        >>> z.shape, wm.predict(z[:, None], torch.zeros(2, 1, 10)).shape
        (torch.Size([2, 1875]), torch.Size([2, 1, 1875]))
    """

    def __init__(self, cfg: TokenWorldModelConfig, backbone: nn.Module | None = None) -> None:
        super().__init__()
        if not cfg.tokens.fitted:
            raise ValueError("the token grid's ground plane and box are not fitted; call fit_canonical_frame "
                             "with scans of the scene first")
        self.cfg = cfg
        t, p = cfg.tokens, cfg.predictor
        if cfg.model == "frozen-wm":
            net = backbone if backbone is not None else registered_backbone(t.backbone)
            # A submodule outside the state dict: the backbone's weights are the user's, not ours.
            self._frozen = [FrozenBackboneTokens(net, t.backbone_features, t.grid, t.plane, t.width,
                                                 t.input_scale, t.projection_seed)]
        width = t.features + p.action_embed
        self.action_embed = nn.Linear(p.action_dim, p.action_embed)
        self.pos = nn.Parameter(torch.randn(1, max(cfg.train.window, p.context), t.cells, width) * 0.02)
        self.blocks = nn.ModuleList(_Block(width, p.heads, p.head_dim, p.mlp, p.dropout) for _ in range(p.depth))
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, t.features)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @property
    def context(self) -> int:
        return self.cfg.predictor.context

    @property
    def latent_dim(self) -> int:
        return self.cfg.tokens.cells * self.cfg.tokens.features

    def tokens(self, clouds: torch.Tensor) -> torch.Tensor:
        """Sensor-frame clouds ``(B, N, 3)`` → grid tokens ``(B, C, F)`` (no gradient: they are frozen)."""
        t = self.cfg.tokens
        if self.cfg.model == "frozen-wm":
            return self._frozen[0](clouds)
        return vox_tokens(clouds, t.grid, t.plane)

    def encode(self, clouds: torch.Tensor) -> torch.Tensor:
        """Clouds ``(..., N, 3)`` → flattened token grids ``(..., C·F)``."""
        lead = clouds.shape[:-2]
        with torch.no_grad():
            s = self.tokens(clouds.reshape(-1, *clouds.shape[-2:]).float())
        return s.reshape(*lead, -1).to(self.pos.device, self.pos.dtype)

    def goal_cost(self, latents: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``Σ_C Σ_F (s − s_g)²`` over flattened grids ``(..., C·F)``."""
        return (latents - goal).square().sum(-1)

    def predict(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Next grids for every frame of a ``(B, T ≤ context, C·F)`` history and its action blocks ``(B, T, A)``."""
        t, p = self.cfg.tokens, self.cfg.predictor
        if actions.shape[-1] != p.action_dim:
            raise ValueError(f"action blocks must have {p.action_dim} values ({p.frameskip} × the scene's "
                             f"action size), got {actions.shape[-1]}")
        b, n = latents.shape[:2]
        if n > self.pos.shape[1]:
            raise ValueError(f"a history of {n} frames exceeds the predictor's {self.pos.shape[1]} frame slots")
        s = latents.reshape(b, n, t.cells, t.features)
        a = self.action_embed(actions)[:, :, None].expand(b, n, t.cells, p.action_embed)
        x = (torch.cat([s, a], -1) + self.pos[:, :n]).reshape(b, n * t.cells, -1)
        mask = None if n == 1 else block_causal_mask(n, t.cells, x.device)
        for blk in self.blocks:
            x = blk(x, mask)
        out = s + self.head(self.norm(x)).reshape(b, n, t.cells, t.features)
        return out.reshape(b, n, -1)

    def predict_last(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The grid after the last frame only, ``(B, C·F)``."""
        return self.predict(latents, actions)[:, -1]

    def rollout(self, latents: torch.Tensor, actions: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """Autoregressive grids after each planned block ``(B, H, C·F)``; as
        :meth:`~torchrl_pcjepa.models.PointJEPA.rollout` (history, executed blocks, planned blocks)."""
        return slide_rollout(self.predict_last, self.context, latents, actions, plan)

    def plan_cost(self, latent_history: torch.Tensor, action_history: torch.Tensor,
                  history_len: torch.Tensor, plans: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The terminal :meth:`goal_cost` of candidate plans ``(B, S, H, A)``: ``(B, S)``, float32 (the
        arguments as :meth:`~torchrl_pcjepa.models.PointJEPA.plan_cost` takes them)."""
        dtype = self.pos.dtype
        b, s = plans.shape[:2]
        out = torch.empty(b, s, device=plans.device)
        for n, rows in history_groups(history_len, self.context):
            rows = torch.arange(b, device=plans.device) if rows is None else rows
            z = latent_history[rows, :n].to(dtype).repeat_interleave(s, 0)
            a = action_history[rows, :n - 1].to(dtype).repeat_interleave(s, 0)
            final = self.rollout(z, a, plans[rows].to(dtype).flatten(0, 1))[:, -1]
            out[rows] = self.goal_cost(final.float().reshape(len(rows), s, -1), goal[rows, None].float())
        return out

    def forward(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        return self.loss(batch)

    def loss(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        """Prediction loss on windows of precomputed grids ``latent (B, T, C·F)``, ``action (B, T, A)``
        (or of clouds ``point_cloud (B, T, N, 3)``, tokenised here)."""
        z = batch["latent"] if "latent" in batch.keys() else self.encode(batch["point_cloud"])
        ctx = min(self.context, z.shape[1] - 1)
        pred = F.mse_loss(self.predict(z[:, :ctx], batch["action"][:, :ctx]), z[:, 1:ctx + 1])
        return {"pred": pred, "loss": pred, "latents": z.detach()}

    def encoder_module(self, in_key: str = "point_cloud", out_key: str = "latent") -> TensorDictModule:
        """``point_cloud → latent`` (the flattened grid) as a ``TensorDictModule``."""
        return TensorDictModule(Encode(self), in_keys=[in_key], out_keys=[out_key])

    def predictor_module(self) -> TensorDictModule:
        """``(latent_history, action_history, history_len) → next_latent``, as
        :meth:`~torchrl_pcjepa.models.PointJEPA.predictor_module`."""
        return TensorDictModule(PredictNext(self), in_keys=["latent_history", "action_history", "history_len"],
                                out_keys=["next_latent"])
