"""Can the point encoder hold a scene's state at all, when asked to? A probe of a trained model
(`pcjepa probe`) says what its objective put into the latent; this trains a fresh encoder of the
CPU preset, with a linear head, to regress the probe's properties directly (standardised, mean
squared error, AdamW), and prints each property's held-out R² in the probe's split of episodes:

    python scripts/supervised_ceiling.py --data data/pusht --tokens 64 --min-height 0.03

A property this reaches and a self-supervised model's probe does not is missing from that latent
because its objective did not ask for it, not because the tokenizer or trunk cannot carry it. Every
``--every``-th frame of each episode enters, as in the probe; a few hundred steps, not convergence:
the numbers are a lower bound on what the architecture can hold.

The head reads the latent planning uses (the encoder and its projector, ``PointJEPA.encode``).
``--out CARD`` saves that model, its projector's statistics recomputed on the training frames and
its predictor untrained, so that a predictor stage (``pcjepa train --frozen-encoder --init-from
CARD``, the same ``--tokens`` and ``--min-height``) and ``pcjepa eval`` ask whether a latent that
holds the state plans: it separates what the encoder lacks from what the predictor and planner do.
Such a model used the simulator's state to train; it is a diagnostic, not a Point-LeWM, and its
card, like every card trained from it, names the properties it was fitted to (``supervised_state``).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from torchrl_pcjepa.analysis.probe import episode_splits, probe_rows, property_values, r2_score
from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.models.checkpoint import save_world_model
from torchrl_pcjepa.models.config import preset
from torchrl_pcjepa.models.jepa import PointJEPA
from torchrl_pcjepa.progress import progress_bar


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--tokens", type=int, default=None, help="FPS centres (None: the CPU preset's)")
    ap.add_argument("--min-height", type=float, default=None, help="ground removal, as pcjepa train's")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="save the encoder as a model card (predictor untrained)")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    ds = open_dataset(args.data)
    rows = probe_rows(ds, args.every)
    values = property_values(ds.scene, ds.frames["state"][rows].numpy(), ds.frames["target"][rows].numpy())
    names = [n for n, v in values.items() if v.std(0).max() > 0]  # a constant property has no R²
    dims = np.cumsum([0] + [values[n].shape[1] for n in names])
    y = np.concatenate([values[n] for n in names], 1)
    split = episode_splits(ds.frames["episode"][rows].numpy(), args.seed)
    train, test = np.flatnonzero(split["train"]), np.flatnonzero(split["test"])
    mean, std = y[train].mean(0), np.where(y[train].std(0) > 0, y[train].std(0), 1.0)
    target = torch.tensor((y - mean) / std, dtype=torch.float32)

    # The configuration `pcjepa train --tokens T --min-height H` builds, so a stage can --init-from it.
    model_cfg = preset("cpu", ds.scene, action_size=ds.meta.action_dim)
    cfg = model_cfg.encoder
    if args.tokens is not None:
        cfg = dataclasses.replace(cfg, tokens=args.tokens)
    if args.min_height is not None:
        cfg = dataclasses.replace(cfg, ground=ds.ground_plane(), min_height=args.min_height)
    model_cfg.encoder = cfg
    model = PointJEPA(model_cfg)
    head = torch.nn.Linear(cfg.latent, y.shape[1])
    opt = torch.optim.AdamW([*model.encoder.parameters(), *model.projector.parameters(), *head.parameters()],
                            args.lr)
    directions = ds.directions()

    def clouds(idx):
        return ranges_to_cloud(ds.frames["ranges"][rows[idx]], directions)

    rng = np.random.default_rng(args.seed)
    bar = progress_bar(range(args.steps), desc="supervised encoder", unit="step")
    for _ in bar:
        batch = rng.choice(train, args.batch_size)
        loss = torch.nn.functional.mse_loss(head(model.encode(clouds(batch))), target[batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
    with torch.no_grad():
        # The projector's BatchNorm: statistics of the final weights, a plain average over 8 batches.
        for bn in model.projector.modules():
            if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
                bn.reset_running_stats()
                bn.momentum = None
        for _ in range(8):
            model.encode(clouds(rng.choice(train, args.batch_size)))
        model.eval()
        pred = torch.cat([head(model.encode(clouds(test[i:i + 128]))) for i in range(0, len(test), 128)]).numpy()
    truth = target[test].numpy()
    print(f"{ds.scene}: encoder of {cfg.tokens} tokens, min height {cfg.min_height if cfg.ground else None}, "
          f"{args.steps} steps of {args.batch_size} frames; test R² on {len(test)} frames of held-out episodes")
    print("\n| property | R² |\n|---|---|")
    for n, a, b in zip(names, dims[:-1], dims[1:]):
        print(f"| {n} | {r2_score(truth[:, a:b], pred[:, a:b]):.3f} |")
    if args.out is not None:
        card = save_world_model(args.out, model, ds.meta.action_mean, ds.meta.action_std, step=args.steps,
                                dataset=str(ds.folder), supervised_state=names)
        print(f"saved {card} (encoder trained on the state; predictor untrained)")


if __name__ == "__main__":
    main()
