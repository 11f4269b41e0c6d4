"""World-model checkpoints: weights in safetensors plus a JSON card, written atomically.

``NAME.safetensors`` holds the weights; ``NAME.json`` the format tag, the architecture version, the
configuration (frameskip and context included), the scene, its workspace affine, the dataset's action
statistics, the weights' SHA-256 and the training position. A checkpoint is rebuilt from these two
files alone, and a card whose weights, statistics or architecture do not match is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.models.config import WorldModelConfig
from torchrl_pcjepa.models.jepa import PointJEPA
from torchrl_pcjepa.models.token_wm import TOKEN_KINDS, TokenWorldModel, TokenWorldModelConfig

__all__ = ["CheckpointError", "CARD_FORMAT", "save_world_model", "load_world_model", "copy_world_model",
           "WorldModel", "build_world_model", "config_from_dict"]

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
    (``backbone``: a frozen-wm model's per-point network, by default the one its config names)."""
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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_world_model(path, model: PointJEPA | TokenWorldModel, action_mean, action_std, **info) -> Path:
    """Write ``path.safetensors`` then ``path.json`` (the card last: a card always has its weights).
    A point model's card holds its workspace affine; a token model's grid and canonical frame are
    in its configuration."""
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
            "weights_sha256": _sha256(weights), **info}
    atomic_write(card, lambda p: p.write_text(json.dumps(body, indent=1)))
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


def load_world_model(path, env=None, device="cpu", backbone=None) -> WorldModel:
    """Rebuild a world model from its checkpoint alone; refuse foreign, truncated or mismatched files.
    A frozen-wm model also needs its frozen backbone: ``backbone`` (an ``nn.Module``), or the one
    its configuration names, imported.

    Examples:
        >>> wm = load_world_model("runs/tworoom/model.json")          # doctest: +SKIP
        >>> wm.model.encoder_module()                                  # doctest: +SKIP
    """
    weights, card_path = _paths(path)
    if not card_path.exists():
        raise CheckpointError(f"{card_path} does not exist")
    try:
        card = json.loads(card_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{card_path} is truncated or not a checkpoint card: {err}") from None
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise CheckpointError(f"{card_path} is not a {CARD_FORMAT} card "
                              f"(format {card.get('format') if isinstance(card, dict) else None!r})")
    if card.get("version") != CARD_VERSION:
        raise CheckpointError(f"{card_path} has card version {card.get('version')}, expected {CARD_VERSION}")
    model_kind = card.get("model")
    if card.get("architecture", 1) != _architecture(model_kind):
        raise CheckpointError(f"{card_path} holds a {model_kind} model of architecture {card.get('architecture', 1)}; "
                              f"this version builds architecture {_architecture(model_kind)}, whose weights "
                              "differ: retrain the model")
    _check_statistics(card_path, card)
    weights = card_path.with_name(card["weights"])
    if not weights.exists():
        raise CheckpointError(f"{card_path} names weights {weights.name} that do not exist")
    if weights.stat().st_size != card["weights_bytes"]:
        raise CheckpointError(f"{weights} is truncated: {weights.stat().st_size} bytes, "
                              f"{card['weights_bytes']} expected")
    if "weights_sha256" in card and _sha256(weights) != card["weights_sha256"]:
        raise CheckpointError(f"{weights} does not match the SHA-256 recorded in {card_path.name}: "
                              "the weights were changed or damaged")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as err:
        raise CheckpointError(f"{weights} is not a readable safetensors file: {err}") from None
    model = build_world_model(config_from_dict(card["config"]), backbone)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{weights} does not match its configuration: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    wm = WorldModel(model.to(device).eval(), card)
    if env is not None:
        wm.check_env(env)
    return wm


def _check_statistics(card_path: Path, card: dict) -> None:
    """Action statistics sized for the model's blocks, finite, and with positive spreads."""
    mean, std = card.get("action_mean"), card.get("action_std")
    block = card["config"]["predictor"]["action_dim"]
    fs = card["config"]["predictor"].get("frameskip", 5)
    if not isinstance(mean, list) or not isinstance(std, list) or len(mean) != len(std) \
            or len(mean) * fs != block:
        raise CheckpointError(f"{card_path}: action statistics do not match the model's blocks of {block} "
                              f"values ({fs} × the action size)")
    if not all(math.isfinite(x) for x in mean + std) or min(std) <= 0:
        raise CheckpointError(f"{card_path}: action statistics must be finite with positive std, got "
                              f"mean {mean}, std {std}")


# What save_world_model writes itself; the rest of a card (step, dataset, planning signals) is the
# caller's and travels with a copy.
_CARD_OWN = ("format", "version", "architecture", "model", "scene", "config", "frameskip", "context",
             "workspace", "action_mean", "action_std", "weights", "weights_bytes", "weights_sha256")


def copy_world_model(src, dst) -> Path:
    """Write the checkpoint ``src`` (checked as :func:`load_world_model` checks it) under the name
    ``dst``, weights and card together, keeping the card's training record.

    Examples:
        >>> copy_world_model("runs/cube/best.json", "checkpoints/cube-point-lewm-cpu")  # doctest: +SKIP
        PosixPath('checkpoints/cube-point-lewm-cpu.json')
    """
    wm = load_world_model(src)
    info = {k: v for k, v in wm.card.items() if k not in _CARD_OWN}
    return save_world_model(dst, wm.model, wm.card["action_mean"], wm.card["action_std"], **info)

