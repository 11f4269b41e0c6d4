"""How well a Vox-WM token grid's cost ranks true distances: what chose the CPU preset's grids.

On ``--pairs`` pairs of frames 1–25 env steps apart in episodes longer than 40 frames, the Spearman rank
correlation between the grid cost ``Σ (tokens_a − tokens_b)²`` and the distance between the two
frames' goal targets (the agent, the fingertip, the cube), for each grid named, and with ``--ckpt``
for the latent cost ``Σ (z_a − z_b)²`` of trained world models on the same pairs:

    python scripts/grid_check.py work/data/reacher 8x8x4 8x8x1 4x4x4
    python scripts/grid_check.py work/data/tworoom 5x5x3 --ckpt checkpoints/tworoom-point-lewm-cpu.json
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.stats import spearmanr

from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.models.token_wm import fit_canonical_frame, token_preset
from torchrl_pcjepa.models.voxel import vox_tokens


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="dataset folder")
    ap.add_argument("grids", nargs="*", help="grids as XxYxZ cells, e.g. 5x5x3")
    ap.add_argument("--ckpt", action="append", default=[], help="a world model's card (repeatable)")
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = open_dataset(args.data)
    directions = ds.directions()
    spread = torch.linspace(0, len(ds) - 1, 64).long()  # as training fits the canonical frame
    clouds = ranges_to_cloud(ds.frames["ranges"][spread], directions)
    rng = np.random.default_rng(args.seed)
    episodes = [e for e in ds.meta.episodes if e[1] > 40]
    pairs = []
    for i in rng.choice(len(episodes), args.pairs, replace=len(episodes) < args.pairs):
        start, n, _ = episodes[i]
        a = start + int(rng.integers(0, n - 26))
        pairs.append((a, a + int(rng.integers(1, 26))))
    pairs = torch.tensor(pairs)
    first, second = (ranges_to_cloud(ds.frames["ranges"][pairs[:, k]], directions) for k in (0, 1))
    target = ds.frames["target"]
    distance = (target[pairs[:, 0]] - target[pairs[:, 1]]).norm(dim=-1).numpy()
    print("| grid | cells | Spearman ρ (grid cost, target distance) |\n|---|---|---|")
    for grid in args.grids:
        cfg = token_preset("cpu", ds.scene)
        cfg.tokens.dims = tuple(int(v) for v in grid.split("x"))
        t = fit_canonical_frame(cfg, clouds).tokens
        cost = (vox_tokens(first, t.grid, t.plane) - vox_tokens(second, t.grid, t.plane)).square().sum((-1, -2))
        print(f"| {grid} | {t.cells} | {spearmanr(cost.numpy(), distance).correlation:.3f} |")
    for card in args.ckpt:
        wm = load_world_model(card)
        with torch.no_grad():
            cost = (wm.model.encode(first) - wm.model.encode(second)).square().sum(-1)
        print(f"| {card} ({wm.card['model']} latent) | | {spearmanr(cost.numpy(), distance).correlation:.3f} |")


if __name__ == "__main__":
    main()
