"""How well a shortcut target head maps a target to its latent at each step size it was trained on.

    python scripts/shortcut_steps.py HEAD.json --data data/tworoom-probe [--frames 512] [--seed 0]

The head samples its goal latent in one step of size 1 from noise. Self-consistency learns that
step from two of size 1/2, those from steps of 1/4, and so on down to the finest step flow matching
trains, so a head whose one-step map failed can still hold a good flow at the finest step. For
frames of ``--data`` (the head's scene; a collection the head did not train on), this integrates
from the same noise with 2^k steps of size 2^-k for every k up to the head's ``max_doublings``,
and prints the mean squared error to the frame's own latent in the head's standardised units
(a latent drawn at random from the data: about 2; the conditional mean: the MLP head's error).
Heads conditioned on z_t are refused: a single frame does not give one.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.models.target import load_target_head


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("head")
    ap.add_argument("--data", required=True)
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    card = json.loads(Path(args.head).with_suffix(".json").read_text())
    wm = load_world_model(card["world_model"])
    head = load_target_head(args.head, wm).eval()
    if head.cfg.head != "shortcut":
        raise SystemExit(f"{args.head} is an {head.cfg.head} head: it has no steps to integrate")
    if head.cfg.use_z:
        raise SystemExit(f"{args.head} is conditioned on z_t, which a single frame does not give")
    ds = open_dataset(args.data)
    ds.check_scene(wm.scene)
    g = torch.Generator().manual_seed(args.seed)
    rows = torch.randperm(len(ds.frames["target"]), generator=g)[:args.frames]
    with torch.no_grad():
        latent = torch.cat([wm.model.encode(ranges_to_cloud(ds.frames["ranges"][chunk], ds.directions()))
                            for chunk in rows.split(64)])
        target = ds.frames["target"][rows].float()
        x1 = head.standardise(latent)
        pos, others = head.inputs(target, None)
        cond = head.net.cond(pos, others)
        noise = torch.randn(len(rows), head.latent_dim, generator=g)
        print(f"{args.head}: {len(rows)} frames of {args.data}; mean squared error to the frame's latent "
              "(standardised)")
        print("| steps × size | error |")
        print("|---|---|")
        for k in range(head.cfg.max_doublings + 1):
            n, x = 2 ** k, noise.clone()
            for i in range(n):
                t = torch.full((len(rows),), i / n)
                x = x + head.net.velocity(x, t, torch.full_like(t, 1 / n), cond) / n
            print(f"| {n} × 1/{n} | {float((x - x1).square().mean()):.3f} |")
        print(f"| a random other frame's latent | {float((x1[torch.randperm(len(rows), generator=g)] - x1).square().mean()):.3f} |")


if __name__ == "__main__":
    main()
