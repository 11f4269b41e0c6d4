"""Point-LeWM's loss terms of several models on the same validation windows, at a chosen sampling.

    python scripts/objective_check.py CARD [CARD ...] --data data/pusht [--batches 32]
        [--batch-size 32] [--windows-per-clip 4] [--projections 1024] [--weight 0.09]

Which latent does the objective prefer? Training curves cannot say, since each run logs its loss
on its own batches: this scores every model (as a training step sees it: BatchNorm on the batch's
statistics, dropout off) on one fixed set of
validation windows, drawn as training draws them (``--windows-per-clip 4``: clips of 4 windows;
1: independent windows), and prints the mean and standard error over batches of the prediction
term, the SIGReg statistic (at ``--projections`` fresh directions, the same directions for every
model) and their sum at ``--weight``. Used by docs/experiments/pusht-encoder-recipe.md.
"""

from __future__ import annotations

import argparse
import math

import torch

from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.data.windows import TrainingWindows
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.models.jepa import clip_windows
from torchrl_pcjepa.models.objectives import sigreg


def terms(model, batches: list, projections: int, weight: float, seed: int) -> dict:
    preds, stats = [], []
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for batch in batches:
            z = model.encode(batch["point_cloud"])
            a = batch["action"]
            z, a = clip_windows(z, model.cfg.train.window), clip_windows(a, model.cfg.train.window)
            ctx = model.context
            preds.append(float((model.predict(z[:, :ctx], a[:, :ctx]) - z[:, 1:ctx + 1]).square().mean()))
            stats.append(float(sigreg(z.transpose(0, 1), projections, generator=g)))
    loss = [p + weight * s for p, s in zip(preds, stats)]
    return {"pred": preds, "sigreg": stats, "loss": loss}


def _mean_se(v: list[float]) -> tuple[float, float]:
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1) / len(v))


def _as_trained(model):
    """The model as a training step sees it: BatchNorm on the batch's own statistics (what SIGReg
    is computed on), dropout off so that every model meets the same batches alike."""
    model.train()
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.eval()
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cards", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--batches", type=int, default=32)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--windows-per-clip", type=int, default=4)
    ap.add_argument("--projections", type=int, default=1024)
    ap.add_argument("--weight", type=float, default=0.09)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trust-card", action="store_true", help="load cards written before cards were sealed")
    args = ap.parse_args()
    ds = open_dataset(args.data)
    models = [_as_trained(load_world_model(c, trust=args.trust_card).model) for c in args.cards]
    windows = TrainingWindows(ds, models[0].cfg.train.window, "val", args.batch_size, seed=args.seed,
                              windows_per_clip=args.windows_per_clip)
    batches = [windows.sample() for _ in range(args.batches)]
    print(f"{args.batches} validation batches of {args.batch_size} windows ({args.windows_per_clip} per clip); "
          f"SIGReg at {args.projections} directions, weight {args.weight}")
    first = None
    for card, model in zip(args.cards, models):
        t = terms(model, batches, args.projections, args.weight, args.seed)
        line = ", ".join("{} {:.4f} ± {:.4f}".format(k, *_mean_se(v)) for k, v in t.items())
        if first is None:
            first = t
        else:  # paired over the same batches
            line += "; against the first, " + ", ".join(
                "Δ{} {:+.4f} ± {:.4f}".format(k, *_mean_se([a - b for a, b in zip(t[k], first[k])])) for k in t)
        print(f"{card}: {line}")


if __name__ == "__main__":
    main()
