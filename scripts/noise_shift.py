"""How far does a sensor degradation move a model's latent, against the distance planning must close?

    python scripts/noise_shift.py CARD [CARD ...] --data data/tworoom [--pairs 256] [--seed 0]

For start-goal pairs drawn as the protocol draws them (``--seed``; the goal 25 env steps after the
start, in the same episode), each card encodes the clean start, the start under each of the degradations of
``pcjepa degrade`` (:class:`~torchrl_pcjepa.transforms.RangeNoise`,
:class:`~torchrl_pcjepa.transforms.ReturnDropout`) and the clean goal, exactly as planning
encodes them. Printed per card and degradation, medians over the pairs:

- ``shift / gap``: the squared latent distance the degradation adds to the start, over the squared
  distance from the clean start to the goal (the cost the planner must close). Near 0 the
  planner's cost barely sees the degradation; near 1 it hides the goal as much as the task's own
  distance.
- ``rank kept``: for each goal, the share of the other pairs' clean starts that lie farther from
  it than its own degraded start: whether the degraded latent still says where the start is,
  relative to the goals (0.5: no nearer than a random start). The ``none`` row is the clean
  start's own share, the most a degradation can keep.
- ``goal degraded too``: the squared distance from the degraded start to its goal under the same
  degradation (an independent draw), over its squared distance to the clean goal: whether a goal
  scanned by the same degraded sensor lies nearer the degraded start (below 1) or farther (above 1),
  which is what ``pcjepa degrade``'s observation + goal conditions change for the planner.

A model whose planning falls under a degradation should show a large shift; two models compare on
the same pairs and the same perturbation draws.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from torchrl_pcjepa.analysis.degrade import CONDITIONS
from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.evaluate import start_goal_pairs
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.transforms import RangeNoise, ReturnDropout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cards", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--pairs", type=int, default=256)
    ap.add_argument("--offset", type=int, default=25, help="env steps from start to goal (the protocol's)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = open_dataset(args.data)
    rows = torch.as_tensor(start_goal_pairs(ds, args.seed, args.pairs, args.offset)[:, 0])
    directions = ds.directions()
    start = ranges_to_cloud(ds.frames["ranges"][rows], directions)
    goal = ranges_to_cloud(ds.frames["ranges"][rows + args.offset], directions)
    # the clean start (the rank its own latent keeps, the others' baseline) and goal
    degraded = {"none": (start, goal)}
    for cond in CONDITIONS[1:]:
        if cond.scope != "obs":
            continue
        t = RangeNoise(cond.noise, seed=args.seed) if cond.noise else ReturnDropout(cond.dropout, seed=args.seed)
        degraded[cond.kind] = (t.perturb(start.clone()), t.perturb(goal.clone()))  # the goal: the next draws
    print(f"{len(rows)} start-goal pairs of {args.data}, goal {args.offset} env steps on; medians over the pairs")
    print("| card | degradation | shift / gap | rank kept | goal degraded too |")
    print("|---|---|---|---|---|")
    for card in args.cards:
        wm = load_world_model(card)
        if wm.card["scene"] != ds.scene:
            raise SystemExit(f"{card} was trained on {wm.card['scene']!r}; {args.data} is {ds.scene!r}")
        model = wm.model.eval()
        with torch.no_grad():
            z0, zg = model.encode(start), model.encode(goal)
            gap = (z0 - zg).square().sum(-1)
            others = torch.cdist(z0, zg).square()  # [i, j]: clean start i to goal j
            for kind, (cloud, goal_cloud) in degraded.items():
                zd = model.encode(cloud)
                shift = (zd - z0).square().sum(-1)
                own = (zd - zg).square().sum(-1)  # degraded start i to its own goal i
                # other pairs' clean starts to goal i, the diagonal (pair i itself) left out
                beaten = (others < own[None, :]).float()
                beaten.fill_diagonal_(0)
                kept = 1 - beaten.sum(0) / (len(rows) - 1)
                both = (zd - model.encode(goal_cloud)).square().sum(-1) / own.clamp_min(1e-12)
                print(f"| {card} | {kind} | {float((shift / gap.clamp_min(1e-12)).median()):.3f} | "
                      f"{float(kept.median()):.3f} | {float(both.median()):.3f} |", flush=True)


if __name__ == "__main__":
    main()
