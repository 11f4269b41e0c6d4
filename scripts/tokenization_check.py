"""How much of a point model's latent is the scan and how much is the tokenization's draw.

Training tokenizes each cloud with a fresh draw (ball neighbours by the call's seed, and with
``--fps-start random`` the FPS start); evaluation always uses one fixed draw (FPS from the first
point, seed 0). On ``--frames`` frames of the dataset this encodes every frame once as evaluation
does and ``--draws`` times as training does, and prints the latent variance (summed over
dimensions) across frames and within a frame, and how far the evaluation latents' mean lies from
the training draws' mean:

    python scripts/tokenization_check.py checkpoints/tworoom-point-lewm-cpu.json work/data/tworoom

A latent that follows the scene varies more across frames than within one, and its evaluation
latents lie among its training latents (offset small beside the spread). Within-frame variance
above the across-frame one means the training draws, not the scene, fill the space SIGReg spreads.
"""

from __future__ import annotations

import argparse

import torch

from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models import load_world_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt", help="a point world model's card")
    ap.add_argument("data", help="a dataset folder of the model's scene")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    wm = load_world_model(args.ckpt)
    if not hasattr(wm.model, "encoder") or not hasattr(wm.model.encoder, "random_fps"):
        raise SystemExit(f"{args.ckpt} is a {wm.card['model']} model; this check needs a point encoder")
    ds = open_dataset(args.data)
    ds.check_scene(wm.scene)
    g = torch.Generator().manual_seed(args.seed)
    idx = torch.randperm(len(ds), generator=g)[:args.frames].sort().values
    clouds = ranges_to_cloud(torch.as_tensor(ds.frames["ranges"][idx]), ds.directions())
    model = wm.model.eval()
    with torch.no_grad():
        z_eval = model.encode(clouds)
        model.encoder.train()  # the tokenization draws of training; the projector stays in eval mode
        z_train = torch.stack([model.encode(clouds) for _ in range(args.draws)])
        model.encoder.eval()
    across_eval = float(z_eval.var(0).sum())
    within = float(z_train.var(0).mean(0).sum())
    across_train = float(z_train.mean(0).var(0).sum())
    offset = float((z_eval.mean(0) - z_train.mean((0, 1))).norm())
    fps = "random" if model.encoder.random_fps else "first"
    print(f"{args.ckpt} ({wm.card['model']}, trained with FPS start {fps}), {args.frames} frames, "
          f"{args.draws} training draws each:")
    print(f"  evaluation tokenization: variance across frames {across_eval:.2f}")
    print(f"  training draws: variance across frames {across_train:.2f}, within a frame {within:.2f}")
    print(f"  evaluation latents' mean from the training draws' mean: {offset:.2f} "
          f"(spread of the training latents {(across_train + within) ** 0.5:.2f})")


if __name__ == "__main__":
    main()
