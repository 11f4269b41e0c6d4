"""What is a latent a function of? The reverse of `pcjepa probe`: an MLP regresses the latents a probe
run cached from views of the true state, and the held-out R² (over all latent dimensions) says how much
of the latent each view explains:

    pcjepa probe --ckpt checkpoints/pusht-point-lewm-cpu.json --data data/pusht --out runs/probe-pusht
    python scripts/state_to_latent.py runs/probe-pusht --data data/pusht

A probe asks whether the latent holds a property; this asks whether it holds anything else. A view
that explains nearly all of the latent while the probe cannot read another property back says the
latent spends itself on that view alone. The frames, splits and MLP are the probe's own (one frame in
``--every``, episode-disjoint 72/8/20 splits).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from torchrl_pcjepa.analysis.probe import episode_splits, fit_mlp, probe_rows, property_values, r2_score
from torchrl_pcjepa.data.dataset import open_dataset


def views(scene: str, state: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """Named views of the state, each a concatenation of the probe's properties."""
    p = property_values(scene, state, target)
    if scene == "pusht":
        block = np.c_[p["block position"], p["block angle (heading)"]]
        return {"agent position": p["agent position"],
                "block centre of mass": p["block centre of mass"],
                "block pose (position, heading)": block,
                "agent position and block pose": np.c_[p["agent position"], block],
                "the whole state": np.c_[p["agent position"], block, p["agent velocity"]]}
    return {name: v for name, v in p.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probe_dir", help="a `pcjepa probe --out` folder (its latents/ cache is read)")
    ap.add_argument("--data", required=True, help="the dataset the probe encoded")
    ap.add_argument("--every", type=int, default=10, help="the probe's --every")
    ap.add_argument("--seed", type=int, default=0, help="the probe's --seed (its splits)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = open_dataset(args.data)
    rows = probe_rows(ds, args.every)
    chunks = sorted((Path(args.probe_dir) / "latents").glob("*.npy"))
    if not chunks:
        raise SystemExit(f"{args.probe_dir}/latents holds no cached latents; run `pcjepa probe` first")
    z = np.concatenate([np.load(c) for c in chunks]).astype(np.float64)
    if len(z) != len(rows):
        raise SystemExit(f"the cache holds {len(z)} latents, the dataset has {len(rows)} probe frames at "
                         f"--every {args.every}: not the same run")
    fr = ds.frames.select("state", "target", "episode")[torch.as_tensor(rows)]
    split = episode_splits(fr["episode"].numpy(), args.seed)
    tr, va, te = split["train"], split["val"], split["test"]
    print(f"{args.probe_dir}: {len(z)} frames, latent variance summed over {z.shape[1]} dimensions "
          f"{z.var(0).sum():.2f}")
    print("| state view | MLP state → latent, test R² |\n|---|---|")
    for name, x in views(ds.scene, fr["state"].numpy(), fr["target"].numpy()).items():
        mlp = fit_mlp(x[tr], z[tr], x[va], z[va], epochs=60, patience=10, seed=args.seed)
        print(f"| {name} | {r2_score(z[te], mlp.predict(x[te])):.3f} |", flush=True)


if __name__ == "__main__":
    main()
