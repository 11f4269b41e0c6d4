"""What world-model and target-head cards share: reading, sealing and verifying them as untrusted input.

A card is a JSON file beside its weights. It is sealed by ``card_sha256``, the SHA-256 of the
canonical JSON (sorted keys, no spaces) of every other entry, the weights' own SHA-256 among them, so
that the hash identifies the configuration and the weights together: a card edited by hand (a token
count, a head size, a deleted hash) no longer matches and is refused unless its user asks to trust
it. Whatever the card says is then checked against the weights: every configuration field has the
type of its default, every tensor the shape the configuration builds, and every weight is finite.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

__all__ = ["card_digest", "seal_card", "read_card", "verify_card", "check_types", "check_entries",
           "weights_file", "file_sha256", "load_weights", "check_state"]


def _canonical(card: dict) -> bytes:
    body = {k: v for k, v in card.items() if k != "card_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode()


def card_digest(card: dict) -> str:
    """The SHA-256 of ``card``'s canonical JSON without its ``card_sha256`` entry.

    Examples:
        >>> card_digest({"b": 1, "a": [1.5]}) == card_digest({"a": [1.5], "b": 1, "card_sha256": "x"})
        True
    """
    return hashlib.sha256(_canonical(card)).hexdigest()


def seal_card(card: dict) -> dict:
    """``card`` with its ``card_sha256`` (last, so that a reader sees it beside the weights hash)."""
    body = {k: v for k, v in card.items() if k != "card_sha256"}
    return {**body, "card_sha256": card_digest(body)}


def read_card(path: Path, error, kind: str) -> dict:
    """The JSON object in ``path``; ``error`` (an exception class) names a missing, cut or foreign file."""
    if not path.is_file():
        raise error(f"{path} does not exist")
    try:
        card = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path} is truncated or not a {kind} card: {err}") from None
    if not isinstance(card, dict):
        raise error(f"{path} is not a {kind} card: it holds a JSON {type(card).__name__}")
    return card


def verify_card(path: Path, card: dict, error, trust: bool, flag: str = "--trust-card") -> None:
    """Refuse a card whose ``card_sha256`` is missing or does not match its content, unless ``trust``."""
    try:
        digest = card_digest(card)
    except ValueError:  # NaN or infinity somewhere in the card
        raise error(f"{path} holds a non-finite number (NaN or infinity)") from None
    if trust:
        return
    recorded = card.get("card_sha256")
    if recorded is None:
        raise error(f"{path} has no card_sha256, so its configuration cannot be verified; if you know "
                    f"where it comes from, load it with trust=True ({flag})")
    if recorded != digest:
        raise error(f"{path} was edited or damaged: its content does not match its card_sha256; if "
                    f"the edit is yours, load it with trust=True ({flag})")


def _type_name(t) -> str:
    return {int: "a whole number", float: "a number", bool: "true or false", str: "a string",
            list: "a list", dict: "an object"}.get(t, t.__name__)


def check_entries(path: Path, card: dict, entries: dict, error) -> None:
    """Refuse a card lacking one of ``entries`` (name → JSON type) or holding it as another type."""
    for name, kind in entries.items():
        if name not in card:
            raise error(f"{path} lacks the entry {name!r}")
        value = card[name]
        ok = isinstance(value, kind) and not (kind in (int, float) and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise error(f"{path}: {name!r} must be {_type_name(kind)}, got {value!r}")


def _check_value(where: str, default, value) -> str | None:
    """Why ``value`` cannot stand where the dataclass default is ``default`` (None: it can)."""
    if default is None or dataclasses.is_dataclass(default):
        return None  # optional fields take any JSON value; sections are checked field by field
    if isinstance(default, bool):
        return None if isinstance(value, bool) else f"{where} must be true or false, got {value!r}"
    if isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        return None if ok else f"{where} must be a whole number, got {value!r}"
    if isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        return None if ok else f"{where} must be a finite number, got {value!r}"
    if isinstance(default, str):
        return None if isinstance(value, str) else f"{where} must be a string, got {value!r}"
    if isinstance(default, tuple):
        if not isinstance(value, tuple) or len(value) != len(default):
            return f"{where} must be a list of {len(default)} values, got {value!r}"
        for i, (d, v) in enumerate(zip(default, value)):
            why = _check_value(f"{where}[{i}]", d, v)
            if why:
                return why
    return None


def check_types(cfg, where: str = "config") -> str | None:
    """Why a configuration dataclass holds a value of another type than its field's default (None:
    it holds none). Nested sections are checked too.

    Examples:
        >>> from torchrl_pcjepa.models.config import TrainConfig
        >>> check_types(TrainConfig(batch_size="64"), "config.train")
        "config.train.batch_size must be a whole number, got '64'"
    """
    for f in dataclasses.fields(cfg):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            why = check_types(value, f"{where}.{f.name}")
        else:
            why = _check_value(f"{where}.{f.name}", default, value)
        if why:
            return why
    return None


def weights_file(path: Path, card: dict, error) -> Path:
    """The weights file a card names: a plain file name in the card's own folder."""
    name = card["weights"]
    if Path(name).name != name or name in ("", ".", ".."):
        raise error(f"{path} names weights {name!r} outside its folder; a card names a file beside it")
    weights = path.with_name(name)
    if not weights.is_file():
        raise error(f"{path} names weights {name} that do not exist")
    return weights


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_weights(weights: Path, error) -> dict:
    try:
        return load_file(str(weights))
    except (SafetensorError, OSError) as err:
        raise error(f"{weights} is not a readable safetensors file: {err}") from None


def check_state(weights: Path, state: dict, model: torch.nn.Module, error, unbounded: tuple = ()) -> None:
    """Refuse weights whose tensors are not the ones ``model`` (built from the card) has, in name
    and shape, or that hold NaN, or infinities outside the ``unbounded`` tensors (bounds that may
    be open)."""
    own = model.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise error(f"{weights} does not match its configuration: missing {missing[:5]}, "
                    f"unexpected {unexpected[:5]}")
    for name, tensor in own.items():
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise error(f"{weights}: {name} has shape {tuple(state[name].shape)}, the card's configuration "
                        f"builds {tuple(tensor.shape)}")
    for name, tensor in state.items():
        if not tensor.is_floating_point():
            continue
        bad = tensor.isnan() if name in unbounded else ~torch.isfinite(tensor)
        if bool(bad.any()):
            raise error(f"{weights}: {name} holds non-finite values (NaN or infinity)")
