"""Latents of a dataset's frames through a frozen encoder, cached on disk in whole chunks.

Probing and the target-to-latent heads both read every selected frame's latent many times; encoding
is the slow part, so it happens once, resumably, beside the run that needs it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa.atomic import atomic_write
from torchrl_pcjepa.progress import progress_bar

__all__ = ["encode_rows"]


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:  # np.save given a name would append ".npy" to the temporary's
        np.save(f, array)



def encode_rows(model, ds, rows: np.ndarray, cache, key: dict, batch_size: int = 64, device="cpu",
                progress: bool = True, chunk: int = 512) -> np.ndarray:
    """Latents ``(len(rows), D)`` float32 of the dataset's clouds at ``rows``, cached under ``cache``.

    The cache holds ``key.json`` (what was encoded: checkpoint weights, dataset, rows) and one
    ``.npy`` per ``chunk`` rows, each written to a temporary file and renamed, so a kill leaves only
    whole chunks; a rerun encodes only the missing ones. A cache of another key is refused rather
    than mixed. Clouds go through the encoder ``batch_size`` at a time.
    """
    from torchrl_pcjepa.data.dataset import ranges_to_cloud

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows_sha1 = hashlib.sha1(np.asarray(rows, np.int64).tobytes()).hexdigest()
    # Through JSON, as the stored key was: tuples and lists then compare equal.
    key = json.loads(json.dumps({**key, "rows": len(rows), "rows_sha1": rows_sha1, "chunk": chunk}))
    key_file = cache / "key.json"
    if key_file.exists():
        theirs = json.loads(key_file.read_text())
        if theirs != key:
            diff = sorted(k for k in key if theirs.get(k) != key[k])
            raise ValueError(f"{cache} caches latents of another run (different {', '.join(diff)}); "
                             f"use another --out or delete {cache}")
    else:
        atomic_write(key_file, lambda tmp: tmp.write_text(json.dumps(key, indent=1)))
    directions = ds.directions()
    parts = []
    bar = progress_bar(total=len(rows), desc="encoding", unit="frame", disable=not progress)
    for start in range(0, len(rows), chunk):
        path = cache / f"{start:08d}.npy"
        if path.exists():
            z = np.load(path)
            bar.update(len(z))
        else:
            z, todo = [], rows[start:start + chunk]
            for b in range(0, len(todo), batch_size):
                batch = todo[b:b + batch_size]
                clouds = ranges_to_cloud(ds.frames["ranges"][torch.as_tensor(batch)], directions)
                with torch.inference_mode():
                    z.append(model.encode(clouds.to(device)).float().cpu().numpy())
                bar.update(len(batch))
            z = np.concatenate(z)
            atomic_write(path, lambda tmp: _save_npy(tmp, z))
        parts.append(z)
    bar.close()
    return np.concatenate(parts)
