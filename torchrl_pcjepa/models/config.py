"""World-model configuration as data: the paper's sizes, a CPU preset, and per-scene geometry.

Per-scene values (workspace affine, ball radius, token count) come from :data:`SCENE_GEOMETRY`,
never from branches in model code. ``preset("paper", scene, model)`` reproduces the paper's
configuration (docs/models.md) exactly; ``preset("cpu", ...)`` shrinks widths, depth and token count
so that a useful model trains on two CPU cores in about an hour (see :func:`cpu_preset` for the
sizes and why).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = ["SceneGeometry", "SCENE_GEOMETRY", "EncoderConfig", "PredictorConfig", "ObjectiveConfig",
           "TrainConfig", "WorldModelConfig", "preset", "build_section", "MODEL_KINDS", "PRESETS"]

MODEL_KINDS = ("point-lewm", "point-delta-jepa")
PRESETS = ("paper", "cpu")


@dataclass(frozen=True)
class SceneGeometry:
    """The fixed workspace map ``p ↦ (p − centre) / scale`` and the tokenizer's scale for a scene;
    ``cpu_tokens`` is the CPU preset's (smaller) number of FPS centres."""

    tokens: int
    radius: float
    centre: tuple[float, float, float]
    scale: float
    cpu_tokens: int


# The paper's tokenizer per scene (docs/models.md): FPS centres, ball radius (m), affine centre c
# (sensor frame, m) and scale s. The CPU token counts are the fewest whose balls reach the moving
# entity in over 90 % of a dataset's frames: Two-Room's agent is about 20 returns among 8,000, and
# 64 balls reach it in only half of the frames (128: 93 %), while 64 suffice for Push-T and Reacher
# (100 %).
SCENE_GEOMETRY = {
    "cube": SceneGeometry(512, 0.03, (1.27, 0.0, 0.25), 0.75, cpu_tokens=128),
    "tworoom": SceneGeometry(256, 0.15, (4.29, 0.0, 0.29), 1.77, cpu_tokens=128),
    "pusht": SceneGeometry(256, 0.18, (4.88, 0.0, 0.33), 2.01, cpu_tokens=256),
    "reacher": SceneGeometry(256, 0.04, (0.98, 0.0, 0.17), 0.48, cpu_tokens=64),
}


@dataclass
class EncoderConfig:
    """Point-BERT tokenizer + LayerNorm-only ViT trunk (docs/models.md)."""

    tokens: int = 256
    radius: float = 0.15
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    group_size: int = 32
    tokenizer_hidden: tuple[int, int] = (128, 256)
    width: int = 192
    depth: int = 12
    heads: int = 3
    mlp: int = 768
    fourier_bands: int = 32
    wavelengths: tuple[float, float] = (2.0, 0.013)
    latent: int = 192
    # Ground removal before tokenizing, as a LiDAR pipeline segments the floor away: returns less
    # than ``min_height`` metres above the plane ``ground`` = (n, d) of the sensor frame (a point p
    # lies n·p + d above it; RangeSensor.ground_plane) become misses. None: every return is
    # tokenized, as in the paper. On Push-T 97 % of the returns are floor and the FPS centres fall
    # on it; above 3 cm only the T and the pusher remain (docs/models.md).
    ground: tuple[float, float, float, float] | None = None
    min_height: float = 0.0


@dataclass
class PredictorConfig:
    """LeWorldModel's causal AdaLN-zero predictor and its action embedder (docs/models.md)."""

    width: int = 192
    depth: int = 6
    heads: int = 16
    head_dim: int = 64
    mlp: int = 2048
    dropout: float = 0.1
    context: int = 3  # latents the predictor sees; Point-Delta-JEPA: its whole window less one
    frameskip: int = 5  # raw env steps per model step
    action_dim: int = 10  # frameskip raw actions × the scene's action size
    action_conv: int = 10
    action_hidden: int = 768
    projector_hidden: int = 2048


@dataclass
class ObjectiveConfig:
    """The anti-collapse term: SIGReg (Point-LeWM) or action reconstruction (Point-Delta-JEPA)."""

    kind: str = "sigreg"
    sigreg_weight: float = 0.09
    sigreg_knots: int = 17
    sigreg_projections: int = 1024
    action_weight: float = 10.0
    action_horizon: int = 5
    decoder_depth: int = 3
    decoder_heads: int = 8
    decoder_head_dim: int = 64
    decoder_ffn: int = 512


@dataclass
class TrainConfig:
    """Optimisation (docs/models.md)."""

    lr: float = 5e-5
    weight_decay: float = 1e-3
    batch_size: int = 128
    warmup: float = 0.01
    epochs: int = 10
    schedule_epochs: int | None = None  # the cosine schedule's length; None: ``epochs``
    grad_clip: float = 1.0
    precision: str = "bf16"  # autocast dtype of the forward pass ("bf16" or "fp32")
    window: int = 4
    # Windows cut from each sampled clip of ``window + windows_per_clip - 1`` consecutive model
    # steps: with 8, a batch of 32 windows encodes 44 clouds instead of 128 (the encoder is 95 % of
    # a CPU step), and every window's loss is the one it has alone. 1: independent windows (docs/models.md).
    windows_per_clip: int = 1
    # Point-LeWM: frames drawn independently from the training episodes at every step and encoded
    # for SIGReg's statistic alone, which then no longer reads the windows' latents. The statistic
    # is N times a mean, so its pull grows with the frames it sees, and clips' neighbouring frames
    # are not independent draws; this buys the paper's 128 independent samples for 128 encoder
    # passes instead of the 512 of 128 windows (docs/models.md). 0: over the windows, as the paper.
    sigreg_frames: int = 0
    # The point encoder's learning rate as a multiple of ``lr`` (the predictor, its projectors and
    # the action embedder keep ``lr``). The paper trains all parts at one rate; a CPU run takes ~1 %
    # of its steps, and the encoder's weights are what move least in that budget (docs/models.md).
    encoder_lr_scale: float = 1.0
    val_fraction: float = 0.1
    steps_per_epoch: int | None = None  # None: one pass over the training windows' start frames
    seed: int = 0
    # Where FPS starts while training: "first" (the lexicographically smallest point, docs/models.md) or
    # "random" (another valid point per cloud and call, so the encoder sees many centre sets of a
    # scan). Evaluation always starts at the first point.
    fps_start: str = "first"
    # Train only the action embedder, the predictor and its projector, on latents of the frozen
    # encoder of the ``--init-from`` model, encoded once (in eval mode, as planning encodes) for
    # the frames of windows aligned to the frameskip. A CPU step then costs a few milliseconds
    # instead of seconds, and the predictor learns the latents that planning will give it, not
    # ones normalised by batch statistics of 32 windows.
    frozen_encoder: bool = False
    # With a frozen encoder: also roll the predictor out open loop over this many blocks from the
    # start of each window (history of 1 to ``context`` latents, drawn per step) and add the mean
    # squared error of its latents to the loss. CEM scores plans by a 5-block rollout from one
    # latent at an episode's first solve; a predictor trained on one-step targets alone sees its
    # own outputs only there, and the planner finds where they drift (docs/models.md). 0: off.
    rollout_steps: int = 0


@dataclass
class WorldModelConfig:
    """Everything that defines a world model and how it trains."""

    model: str = "point-lewm"
    scene: str = "tworoom"
    preset: str = "paper"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldModelConfig":
        return cls(model=d["model"], scene=d["scene"], preset=d["preset"],
                   encoder=build_section(EncoderConfig, d["encoder"]),
                   predictor=build_section(PredictorConfig, d["predictor"]),
                   objective=build_section(ObjectiveConfig, d["objective"]),
                   train=build_section(TrainConfig, d["train"]))


def build_section(kind, values: dict):
    """The dataclass ``kind`` from a card's section ``values`` (JSON lists back to tuples); a field
    this version does not know is refused, one it has added takes its default."""
    unknown = set(values) - {f.name for f in dataclasses.fields(kind)}
    if unknown:
        raise ValueError(f"unknown {kind.__name__} fields {sorted(unknown)}")
    return kind(**{k: _tuples(v) for k, v in values.items()})


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _check(model: str, preset_name: str, scene: str) -> None:
    if model not in MODEL_KINDS:
        raise ValueError(f"unknown model {model!r}; valid: {', '.join(MODEL_KINDS)}")
    if preset_name not in PRESETS:
        raise ValueError(f"unknown preset {preset_name!r}; valid: {', '.join(PRESETS)}")
    if scene not in SCENE_GEOMETRY:
        raise ValueError(f"unknown scene {scene!r}; valid: {', '.join(sorted(SCENE_GEOMETRY))}")


def preset(name: str, scene: str, model: str = "point-lewm", action_size: int = 2) -> WorldModelConfig:
    """The configuration of ``model`` on ``scene`` at preset ``name`` ("paper" or "cpu").

    Examples:
        >>> cfg = preset("paper", "cube", "point-delta-jepa", action_size=5)
        >>> cfg.encoder.tokens, cfg.encoder.radius, cfg.predictor.action_dim, cfg.train.window
        (512, 0.03, 25, 6)
        >>> cfg.predictor.context, cfg.train.epochs, cfg.train.schedule_epochs
        (5, 10, 50)
    """
    _check(model, name, scene)
    geo = SCENE_GEOMETRY[scene]
    cfg = WorldModelConfig(model=model, scene=scene, preset=name)
    cfg.encoder = dataclasses.replace(cfg.encoder, tokens=geo.tokens, radius=geo.radius,
                                      centre=geo.centre, scale=geo.scale)
    cfg.predictor.action_dim = cfg.predictor.frameskip * action_size
    if model == "point-delta-jepa":
        cfg.objective.kind = "action"
        cfg.train.window = 6
        cfg.predictor.context = 5  # the reference predicts over the whole window
    if scene == "cube":
        # The paper's Cube models follow a 50-epoch cosine schedule, checkpointed at epoch 10.
        cfg.train.schedule_epochs = 50
    return cpu_preset(cfg) if name == "cpu" else cfg


def cpu_preset(cfg: WorldModelConfig) -> WorldModelConfig:
    """Shrink a paper configuration for two CPU cores.

    Sizes and why: a quarter or half of the tokens (``SceneGeometry.cpu_tokens``: 64, 128 on Cube
    and Two-Room), since grouping and attention cost grow with them, and that many metric balls
    still reach the moving entities; Push-T keeps the paper's 256, since with fewer its small
    pusher lies in no ball in many frames (tested); 16 points per ball; a 96-wide,
    4-deep, 3-head trunk (0.51 M parameters against 5.5 M); a 3-block predictor of 4 heads × 32 with
    a 384 MLP (0.54 M against 10.8 M) at the encoder's latent width; projector hidden 512 (1.27 M
    parameters in all); learning rate 3e-4 and batch 32 windows, since a small model trained for
    about an hour needs larger steps than the paper's 10 epochs at 5e-5; fp32, since bf16 autocast
    cannot resolve Two-Room's small agent.
    """
    e, p, o, t = cfg.encoder, cfg.predictor, cfg.objective, cfg.train
    cfg.encoder = dataclasses.replace(e, tokens=SCENE_GEOMETRY[cfg.scene].cpu_tokens, group_size=16, tokenizer_hidden=(64, 128),
                                      width=96, depth=4, heads=3, mlp=384, latent=96)
    cfg.predictor = dataclasses.replace(p, width=96, depth=3, heads=4, head_dim=32, mlp=384,
                                        action_hidden=192, projector_hidden=512)
    cfg.objective = dataclasses.replace(o, decoder_depth=2, decoder_heads=4, decoder_head_dim=32,
                                        decoder_ffn=256, sigreg_projections=256)
    # fp32: under bf16 autocast a Two-Room model's validation prediction loss was 1.37 where the
    # same weights gave 0.081 in fp32 (the agent's few returns move the latent by less than bf16
    # resolves); Cube's was 0.033 either way.
    cfg.train = dataclasses.replace(t, lr=3e-4, batch_size=32, epochs=4, schedule_epochs=None,
                                    precision="fp32")
    return cfg
