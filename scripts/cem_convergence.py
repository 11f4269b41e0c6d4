"""How far the CEM mean still moves in a protocol solve's last iterations, on a dataset's start–goal pairs.

    python scripts/cem_convergence.py CARD --data data/pusht [--pairs 6] [--seed 1]

For each of the protocol's first ``--pairs`` start–goal pairs of ``--seed`` (a history of one
latent, the episode's first solve), runs the protocol's CEM (300 × 30, top 30, horizon 5) and
prints, every third iteration, the largest absolute difference between that iteration's mean
plan and the final one (z-scored action units), and the model's cost of the mean. A solve whose
mean still moves in its last iterations cannot stop early without planning something else.
"""

from __future__ import annotations

import argparse

import torch

from torchrl_pcjepa.data.dataset import open_dataset, ranges_to_cloud
from torchrl_pcjepa.evaluate import start_goal_pairs
from torchrl_pcjepa.models import load_world_model
from torchrl_pcjepa.planning import CEMConfig, LatentEnv, make_planner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("card")
    ap.add_argument("--data", required=True)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    wm = load_world_model(args.card)
    ds = open_dataset(args.data)
    env = LatentEnv(wm.model, wm.action_mean, wm.action_std)
    planner = make_planner("ours", env, CEMConfig(), seed=0)
    score = planner.terminal_cost
    means = []

    def traced(td, plans):  # sample 0 of every iteration is that iteration's mean
        cost = score(td, plans)
        means.append((plans[:, 0].clone(), cost[:, 0].clone()))
        return cost

    planner.terminal_cost = traced
    directions = ds.directions()
    print("pair | max |mean_i − final plan| at iterations 0, 3, …, 27 | cost of the mean at those iterations → at iteration 29")
    for i, (start, goal) in enumerate(start_goal_pairs(ds, args.seed, args.pairs)):
        with torch.no_grad():
            z = wm.model.eval().encode(ranges_to_cloud(ds.frames["ranges"][[start, goal]], directions))
        means.clear()
        planner.set_seed(i)
        plan = planner.plan(env.initial_state(z[0], z[1]))
        moved = [float((m.reshape(-1) - plan.reshape(-1)).abs().max()) for m, _ in means[::3]]
        costs = [float(c.reshape(-1)[0]) for _, c in means[::3]]
        print(f"{i} | {' '.join(f'{x:.2f}' for x in moved)} | {' '.join(f'{x:.3g}' for x in costs)} "
              f"→ {float(means[-1][1].reshape(-1)[0]):.3g}", flush=True)


if __name__ == "__main__":
    main()
