"""World-model checkpoints: weights in safetensors plus a JSON card, written atomically.

``NAME.safetensors`` holds the weights; ``NAME.json`` the format tag, the architecture version, the
configuration (frameskip and context included), the scene, its workspace affine, the dataset's action
statistics, the weights' SHA-256, the training position, the versions of the packages that wrote it
and ``card_sha256``, the hash of all of that (:mod:`~torchrl_pcjepa.models.cards`). A checkpoint is
rebuilt from these two files alone; a card that was edited, or whose weights, statistics,
architecture or shapes do not match, is refused. A card names no code: a frozen-wm model's backbone
comes from the caller (``backbone=``) or from :func:`~torchrl_pcjepa.models.token_wm.register_backbone`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from safetensors.torch import save_file

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.models.cards import (check_entries, check_state, check_types, file_sha256, load_weights,
                                         read_card, seal_card, verify_card, weights_file)
from torchrl_pcjepa.models.config import MODEL_KINDS, PRESETS, SCENE_GEOMETRY, WorldModelConfig
from torchrl_pcjepa.models.jepa import PointJEPA
from torchrl_pcjepa.models.token_wm import TOKEN_KINDS, TokenWorldModel, TokenWorldModelConfig
from torchrl_pcjepa.versions import package_versions

__all__ = ["CheckpointError", "CARD_FORMAT", "save_world_model", "load_world_model", "copy_world_model",
           "WorldModel", "build_world_model", "config_from_dict", "world_model_kind"]

CARD_FORMAT = "torchrl-pcjepa-world-model"
CARD_VERSION = 1
# 2: the reference predictor block (affine LayerNorms inside attention and MLP, qkv without bias,
# output dropout, time embedding at std 1) and Point-Delta-JEPA predicting over its whole window.
ARCHITECTURE = 2
# Token models (Vox-WM, frozen-wm) count their own architectures.
TOKEN_ARCHITECTURE = 1


def config_from_dict(d: dict):
    """A card's or trainer state's configuration, as the dataclass of its model kind."""
    return (TokenWorldModelConfig if d["model"] in TOKEN_KINDS else WorldModelConfig).from_dict(d)


def build_world_model(cfg, backbone=None):
    """An untrained model of ``cfg``'s kind: :class:`PointJEPA` or :class:`TokenWorldModel`
    (``backbone``: a frozen-wm model's per-point network, by default the one registered under the
    name its config gives, :func:`~torchrl_pcjepa.models.token_wm.register_backbone`)."""
    if isinstance(cfg, TokenWorldModelConfig):
        return TokenWorldModel(cfg, backbone)
    return PointJEPA(cfg)


def _architecture(model: str) -> int:
    return TOKEN_ARCHITECTURE if model in TOKEN_KINDS else ARCHITECTURE


class CheckpointError(ValueError):
    """A file that is not, or no longer, a loadable world-model checkpoint."""


def _paths(path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".json", ".safetensors") else p
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def world_model_kind(path) -> str | None:
    """The ``model`` a world-model card names (``point-lewm``, ``vox-wm``, ...), read without
    loading its weights or building its backbone (a missing or unreadable card: CheckpointError)."""
    return read_card(_paths(path)[1], CheckpointError, "world-model").get("model")


def save_world_model(path, model: PointJEPA | TokenWorldModel, action_mean, action_std, **info) -> Path:
    """Write ``path.safetensors`` then ``path.json`` (the card last: a card always has its weights).
    A point model's card holds its workspace affine; a token model's grid and canonical frame are
    in its configuration. The card records the package versions it was written under and is sealed
    by its ``card_sha256``."""
    weights, card = _paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write(weights, lambda p: save_file(state, str(p)))
    cfg = model.cfg
    geometry = ({} if cfg.model in TOKEN_KINDS else
                {"workspace": {"centre": list(cfg.encoder.centre), "scale": cfg.encoder.scale}})
    body = {"format": CARD_FORMAT, "version": CARD_VERSION, "architecture": _architecture(cfg.model),
            "model": cfg.model, "scene": cfg.scene, "config": cfg.to_dict(),
            "frameskip": cfg.predictor.frameskip, "context": cfg.predictor.context, **geometry,
            "action_mean": list(map(float, action_mean)), "action_std": list(map(float, action_std)),
            "weights": weights.name, "weights_bytes": weights.stat().st_size,
            "weights_sha256": file_sha256(weights), **info, "versions": package_versions()}
    sealed = seal_card(body)
    atomic_write(card, lambda p: p.write_text(json.dumps(sealed, indent=1, allow_nan=False)))
    return card


class WorldModel:
    """A loaded checkpoint: the model (:class:`PointJEPA` or :class:`TokenWorldModel`) in eval mode
    and its card."""

    def __init__(self, model: PointJEPA | TokenWorldModel, card: dict) -> None:
        self.model, self.card = model, card

    @property
    def scene(self) -> str:
        return self.card["scene"]

    @property
    def action_mean(self) -> torch.Tensor:
        return torch.tensor(self.card["action_mean"], dtype=torch.float32)

    @property
    def action_std(self) -> torch.Tensor:
        return torch.tensor(self.card["action_std"], dtype=torch.float32)

    def check_env(self, env) -> None:
        """Refuse an env of another scene, or with another action size, than the model's."""
        scene = getattr(env, "scene", None)
        name = getattr(scene, "name", None)
        if name != self.scene:
            raise CheckpointError(f"checkpoint was trained on scene {self.scene!r}, the env is {name!r}")
        if scene.action_dim != len(self.card["action_mean"]):
            raise CheckpointError(f"checkpoint has actions of {len(self.card['action_mean'])} values, the "
                                  f"{name} env takes {scene.action_dim}")


def load_world_model(path, env=None, device="cpu", backbone=None, trust: bool = False) -> WorldModel:
    """Rebuild a world model from its checkpoint alone; refuse foreign, edited, truncated or
    mismatched files.

    Args:
        path: the card (``NAME.json``), its weights, or ``NAME``.
        env: an env to check the model against (:meth:`WorldModel.check_env`).
        device: where the model goes.
        backbone: a frozen-wm model's frozen per-point network (an ``nn.Module``); by default the
            one registered under the name its card gives. A card never names code that is run.
        trust: load a card whose ``card_sha256`` is missing or does not match (one you edited or
            that predates the hash); its fields are still checked against the weights.

    Examples:
        >>> wm = load_world_model("runs/tworoom/model.json")          # doctest: +SKIP
        >>> wm.model.encoder_module()                                  # doctest: +SKIP
    """
    _, card_path = _paths(path)
    card = read_card(card_path, CheckpointError, CARD_FORMAT)
    if card.get("format") != CARD_FORMAT:
        raise CheckpointError(f"{card_path} is not a {CARD_FORMAT} card (format {card.get('format')!r})")
    if card.get("version") != CARD_VERSION:
        raise CheckpointError(f"{card_path} has card version {card.get('version')}, expected {CARD_VERSION}")
    verify_card(card_path, card, CheckpointError, trust)
    check_entries(card_path, card, _ENTRIES, CheckpointError)
    model_kind = card["model"]
    if model_kind not in MODEL_KINDS + TOKEN_KINDS:
        raise CheckpointError(f"{card_path} holds an unknown model {model_kind!r}; valid: "
                              f"{', '.join(MODEL_KINDS + TOKEN_KINDS)}")
    if card.get("architecture", 1) != _architecture(model_kind):
        raise CheckpointError(f"{card_path} holds a {model_kind} model of architecture {card.get('architecture', 1)}; "
                              f"this version builds architecture {_architecture(model_kind)}, whose weights "
                              "differ: retrain the model")
    cfg = _card_config(card_path, card)
    _check_statistics(card_path, card)
    weights = weights_file(card_path, card, CheckpointError)
    if not isinstance(card.get("weights_sha256", ""), str):
        raise CheckpointError(f"{card_path}: 'weights_sha256' must be a string, got {card['weights_sha256']!r}")
    if "weights_sha256" not in card and not trust:
        raise CheckpointError(f"{card_path} has no weights_sha256, so its weights cannot be verified; "
                              "load it with trust=True (--trust-card) if you know where they come from")
    if weights.stat().st_size != card["weights_bytes"]:
        raise CheckpointError(f"{weights} is truncated: {weights.stat().st_size} bytes, "
                              f"{card['weights_bytes']} expected")
    if "weights_sha256" in card and file_sha256(weights) != card["weights_sha256"]:
        raise CheckpointError(f"{weights} does not match the SHA-256 recorded in {card_path.name}: "
                              "the weights were changed or damaged")
    state = load_weights(weights, CheckpointError)
    try:
        model = build_world_model(cfg, backbone)
    except (AssertionError, ValueError, TypeError, ZeroDivisionError, RuntimeError) as err:
        raise CheckpointError(f"{card_path}: its configuration does not build a {model_kind} model "
                              f"({err or type(err).__name__})") from None
    check_state(weights, state, model, CheckpointError)
    model.load_state_dict(state)
    wm = WorldModel(model.to(device).eval(), card)
    if env is not None:
        wm.check_env(env)
    return wm


# A card's entries and their JSON types (a point model's card adds its workspace).
_ENTRIES = {"model": str, "scene": str, "config": dict, "frameskip": int, "context": int, "action_mean": list,
            "action_std": list, "weights": str, "weights_bytes": int}


def _card_config(card_path: Path, card: dict):
    """The card's configuration, refused when a field has the wrong type or disagrees with the rest
    of the card (kind, scene, frameskip, context, workspace)."""
    raw = card["config"]
    token = card["model"] in TOKEN_KINDS
    sections = ("tokens", "predictor", "train") if token else ("encoder", "predictor", "objective", "train")
    for name in ("model", "scene", "preset", *sections):
        if name not in raw:
            raise CheckpointError(f"{card_path}: the configuration lacks its {name!r} entry")
    for name in sections:
        if not isinstance(raw[name], dict):
            raise CheckpointError(f"{card_path}: config.{name} must be an object, got {raw[name]!r}")
    try:
        cfg = config_from_dict(raw)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{card_path}: its configuration is malformed: {err}") from None
    why = check_types(cfg)
    if why:
        raise CheckpointError(f"{card_path}: {why}")
    checks = [("model", card["model"], cfg.model), ("scene", card["scene"], cfg.scene),
              ("frameskip", card["frameskip"], cfg.predictor.frameskip),
              ("context", card["context"], cfg.predictor.context)]
    if not token:
        check_entries(card_path, card, {"workspace": dict}, CheckpointError)
        ws = card["workspace"]
        checks += [("workspace.centre", ws.get("centre"), list(cfg.encoder.centre)),
                   ("workspace.scale", ws.get("scale"), cfg.encoder.scale)]
    for name, theirs, ours in checks:
        if theirs != ours:
            raise CheckpointError(f"{card_path}: {name} is {theirs!r}, its configuration says {ours!r}")
    if cfg.scene not in SCENE_GEOMETRY:
        raise CheckpointError(f"{card_path}: unknown scene {cfg.scene!r}; valid: {', '.join(sorted(SCENE_GEOMETRY))}")
    if cfg.preset not in PRESETS:
        raise CheckpointError(f"{card_path}: unknown preset {cfg.preset!r}; valid: {', '.join(PRESETS)}")
    return cfg


def _check_statistics(card_path: Path, card: dict) -> None:
    """Action statistics sized for the model's blocks, finite, and with positive spreads."""
    mean, std = card["action_mean"], card["action_std"]
    block = card["config"]["predictor"]["action_dim"]
    fs = card["config"]["predictor"]["frameskip"]
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in mean + std):
        raise CheckpointError(f"{card_path}: action statistics must be lists of numbers, got "
                              f"mean {mean}, std {std}")
    if len(mean) != len(std) or len(mean) * fs != block:
        raise CheckpointError(f"{card_path}: action statistics do not match the model's blocks of {block} "
                              f"values ({fs} × the action size)")
    if not all(math.isfinite(x) for x in mean + std) or min(std) <= 0:
        raise CheckpointError(f"{card_path}: action statistics must be finite with positive std, got "
                              f"mean {mean}, std {std}")


# What save_world_model writes itself; the rest of a card (step, dataset, planning signals) is the
# caller's and travels with a copy.
_CARD_OWN = ("format", "version", "architecture", "model", "scene", "config", "frameskip", "context",
             "workspace", "action_mean", "action_std", "weights", "weights_bytes", "weights_sha256",
             "versions", "card_sha256")


def copy_world_model(src, dst, backbone=None, trust: bool = False) -> Path:
    """Write the checkpoint ``src`` (checked as :func:`load_world_model` checks it) under the name
    ``dst``, weights and card together, keeping the card's training record; the copy's card is
    sealed anew.

    Examples:
        >>> copy_world_model("runs/cube/best.json", "checkpoints/cube-point-lewm-cpu")  # doctest: +SKIP
        PosixPath('checkpoints/cube-point-lewm-cpu.json')
    """
    wm = load_world_model(src, backbone=backbone, trust=trust)
    info = {k: v for k, v in wm.card.items() if k not in _CARD_OWN}
    return save_world_model(dst, wm.model, wm.card["action_mean"], wm.card["action_std"], **info)

