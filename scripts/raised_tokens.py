"""What does the plainest summary of a scan's tokens hold? No learnt weights: the encoder's own FPS
centres and ball groups (eval grouping), the sinusoidal code of each normalised centre, averaged over
the tokens whose ball holds a point raised above the fitted ground plane, then ridge-probed for the
scene's properties on the probe's frames and episode-disjoint splits:

    python scripts/raised_tokens.py checkpoints/pusht-point-lewm-cpu.json --data data/pusht

The average of the centre codes is what one attention head that picks out the raised tokens and reads
their centre codes computes: their first moment. A trained latent whose probes match this row's has
learnt that much and no more of the scene's geometry. Printed beside it, the same average over every
token (what the ground's FPS centres already say).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from torchrl_pcjepa.analysis.probe import episode_splits, fit_ridge, probe_rows, property_values, r2_score
from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.models.encoder import fourier_features
from torchrl_pcjepa.models.grouping import group
from torchrl_pcjepa.models.voxel import fit_ground_plane
from torchrl_pcjepa.progress import progress_bar

RAISED = 0.05  # m above the ground plane: above its 1 cm fit band, below every scene's moving parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt", help="a Point-LeWM or Point-Delta-JEPA card: its tokenizer's configuration")
    ap.add_argument("--data", required=True)
    ap.add_argument("--every", type=int, default=40, help="one frame in this many")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_world_model(args.ckpt).model.cfg.encoder
    ds = open_dataset(args.data)
    rows = probe_rows(ds, args.every)
    directions = ds.directions()

    def clouds(r):
        return ranges_to_cloud(ds.frames["ranges"][torch.as_tensor(r)], directions)

    plane = fit_ground_plane(clouds(rows[:64]), seed=args.seed)
    centre = torch.tensor(cfg.centre)
    feats = {"every token": [], f"tokens with a point {RAISED * 100:.0f} cm above the ground": []}
    bar = progress_bar(total=len(rows), desc="grouping", unit="frame")
    for i in range(0, len(rows), 64):
        c = clouds(rows[i:i + 64])
        centres, groups = group(c, cfg.tokens, cfg.radius, cfg.group_size, 0)
        code = fourier_features((centres - centre) / cfg.scale, cfg.fourier_bands, *cfg.wavelengths)
        height = plane.to_canonical(groups.reshape(len(c), -1, 3))[..., 2].reshape(groups.shape[:-1])
        raised = (height > RAISED).any(-1).float()[..., None]
        feats["every token"].append(code.mean(1))
        feats[f"tokens with a point {RAISED * 100:.0f} cm above the ground"].append(
            (code * raised).sum(1) / raised.sum(1).clamp(min=1))
        bar.update(len(c))
    bar.close()
    fr = ds.frames.select("state", "target", "episode")[torch.as_tensor(rows)]
    values = property_values(ds.scene, fr["state"].numpy(), fr["target"].numpy())
    split = episode_splits(fr["episode"].numpy(), args.seed)
    tr, va, te = split["train"], split["val"], split["test"]
    print(f"{len(rows)} frames of {args.data} ({cfg.tokens} tokens of {cfg.group_size} points); "
          "ridge test R² of the mean centre code over")
    print("| tokens | " + " | ".join(values) + " |")
    print("|---" * (len(values) + 1) + "|")
    for name, f in feats.items():
        x = torch.cat(f).double().numpy()
        r2 = [r2_score(y[te], fit_ridge(x[tr], y[tr], x[va], y[va]).predict(x[te])) for y in values.values()]
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r2) + " |")


if __name__ == "__main__":
    main()
