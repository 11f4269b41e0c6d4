"""Latents of a dataset's frames through a frozen encoder, cached on disk in whole chunks.

Probing and the target-to-latent heads both read every selected frame's latent many times; encoding
is the slow part, so it happens once, resumably, beside the run that needs it. A cache is an input
like any other: each chunk's shape and SHA-256 are recorded in ``key.json`` when it is written, and
a chunk that no longer matches them (shifted, zeroed, cut, widened, NaN) is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.progress import progress_bar

__all__ = ["encode_rows", "CacheError"]


class CacheError(ValueError):
    """A latent cache that belongs to another run or whose chunks were changed."""


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:  # np.save given a name would append ".npy" to the temporary's
        np.save(f, array)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _read_key(key_file: Path) -> dict:
    try:
        theirs = json.loads(key_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CacheError(f"{key_file} is damaged ({err}); delete {key_file.parent} to encode again") from None
    if not isinstance(theirs, dict) or not isinstance(theirs.get("chunks", {}), dict):
        raise CacheError(f"{key_file} is not a latent cache key; delete {key_file.parent} to encode again")
    return theirs


def _load_chunk(path: Path, record: dict, rows: int, width: int | None) -> np.ndarray:
    """A cached chunk, refused unless it is the ``(rows, width)`` float32 array of finite values
    whose shape and SHA-256 ``key.json`` recorded when it was written."""
    fix = f"delete {path} to encode it again"
    shape = (rows, width) if width is not None else (rows, record.get("shape", [None, None])[1])
    if record.get("shape") != list(shape) or _sha256(path) != record.get("sha256"):
        raise CacheError(f"{path} does not match the shape and SHA-256 recorded in key.json when it was "
                         f"written (the chunk was changed or damaged); {fix}")
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise CacheError(f"{path} is not a readable chunk ({err}); {fix}") from None
    if z.dtype != np.float32 or z.shape != shape or not np.isfinite(z).all():
        raise CacheError(f"{path} holds {z.dtype} {z.shape}, expected finite float32 {shape}; {fix}")
    return z


def encode_rows(model, ds, rows: np.ndarray, cache, key: dict, batch_size: int = 64, device="cpu",
                progress: bool = True, chunk: int = 512) -> np.ndarray:
    """Latents ``(len(rows), D)`` float32 of the dataset's clouds at ``rows``, cached under ``cache``.

    The cache holds ``key.json`` (what was encoded: checkpoint weights, dataset, rows, and each
    chunk's shape and SHA-256) and one ``.npy`` per ``chunk`` rows, each written to a temporary file
    and renamed before it is recorded, so a kill leaves only whole chunks; a rerun encodes only the
    missing ones. A cache of another key is refused rather than mixed, and so is a chunk that no
    longer matches its record. Clouds go through the encoder ``batch_size`` at a time; an encoder
    that returns non-finite latents stops the run.
    """
    from torchrl_pcjepa.data.dataset import ranges_to_cloud

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows_sha1 = hashlib.sha1(np.asarray(rows, np.int64).tobytes()).hexdigest()
    # Through JSON, as the stored key was: tuples and lists then compare equal.
    key = json.loads(json.dumps({**key, "rows": len(rows), "rows_sha1": rows_sha1, "chunk": chunk}))
    key_file = cache / "key.json"
    chunks: dict = {}
    if key_file.exists():
        theirs = _read_key(key_file)
        chunks = theirs.pop("chunks", {})
        if theirs != key:
            diff = sorted(k for k in key if theirs.get(k) != key[k])
            raise CacheError(f"{cache} caches latents of another run (different {', '.join(diff)}); "
                             f"use another --out or delete {cache}")

    def record() -> None:
        atomic_write(key_file, lambda tmp: tmp.write_text(json.dumps({**key, "chunks": chunks}, indent=1)))

    record()
    width = getattr(model, "latent_dim", None)
    directions = ds.directions()
    parts = []
    bar = progress_bar(total=len(rows), desc="encoding", unit="frame", disable=not progress)
    for start in range(0, len(rows), chunk):
        path = cache / f"{start:08d}.npy"
        todo = rows[start:start + chunk]
        if path.exists() and path.name in chunks:
            z = _load_chunk(path, chunks[path.name], len(todo), width)
            bar.update(len(z))
        else:  # missing, or written by a run killed before it recorded the chunk
            z = []
            for b in range(0, len(todo), batch_size):
                batch = todo[b:b + batch_size]
                clouds = ranges_to_cloud(ds.frames["ranges"][torch.as_tensor(batch)], directions)
                with torch.inference_mode():
                    z.append(model.encode(clouds.to(device)).float().cpu().numpy())
                bar.update(len(batch))
            z = np.concatenate(z)
            if not np.isfinite(z).all():
                bad = int(todo[np.flatnonzero(~np.isfinite(z).all(1))[0]])
                raise FloatingPointError(f"the encoder made non-finite latents (first at row {bad} of "
                                         f"{ds.folder}); nothing was cached for them")
            atomic_write(path, lambda tmp: _save_npy(tmp, z))
            chunks[path.name] = {"shape": list(z.shape), "sha256": _sha256(path)}
            record()
        parts.append(z)
    bar.close()
    return np.concatenate(parts)
