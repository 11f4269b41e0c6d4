"""How far does a model's latent cost lead a planner whose dynamics are perfect? For start–goal
pairs of the protocol (validation episodes, 25 env steps apart), CEM searches the 25 steps' actions
with every candidate played in the simulator instead of the predictor, scored by

- ``latent``: the squared distance of the encoded final scan to the goal's latent (the model's
  planning cost with a perfect predictor);
- ``target``: the distance of the final 3-D target to the goal's (docs/goals.md), a cost that
  leads to the goal, which checks that the search's budget suffices;
- ``margin``: the scene's success margin (each error of its success rule over its tolerance, the
  largest; the rule holds under 1), the cost that asks exactly what the protocol scores:

    python scripts/oracle_plan.py checkpoints/pusht-point-lewm-cpu.json --data data/pusht

Printed: per cost, the share of pairs whose final plan reaches the goal on the way (the scene's
success rule, as a protocol episode ends) and the median final target distance, beside the data's
own actions and the start. By default one open-loop plan per pair; ``--replans 2`` plays the
protocol's budget (a plan of 25 steps, then a second from where it ended), and with the protocol's
search (``--samples 300 --iterations 30 --elites 30``) the ``margin`` row is about the rate a
perfect model would reach on these pairs, the ceiling of the protocol itself (``--costs target
margin``: no raycasts, about half a minute a Push-T plan). A latent cost that the ``margin`` and
``target`` rows solve and the ``latent`` row does not caps every predictor trained on that encoder.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from plan_check import OFFSET, load_pairs, play
from torchrl_pcjepa.planning import LatentEnv
from torchrl_pcjepa.progress import progress_bar


def simulated_cem(score, shape, samples: int, iterations: int, elites: int, gen: torch.Generator):
    """CEM over z-scored action blocks ``shape`` with ``score(plans (S, *shape)) -> costs (S,)``;
    sample 0 is the current mean, as in the protocol's CEM. Returns the final mean."""
    mean, std = torch.zeros(shape), torch.ones(shape)
    for _ in range(iterations):
        plans = mean + std * torch.randn(samples, *shape, generator=gen)
        plans[0] = mean
        best = plans[np.argsort(score(plans))[:elites]]
        mean, std = best.mean(0), best.std(0)
    return mean


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--data", required=True, help="dataset folder of the model's scene")
    ap.add_argument("--pairs", type=int, default=24, help="start-goal pairs from validation episodes")
    ap.add_argument("--samples", type=int, default=64, help="CEM candidates per iteration")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--elites", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--replans", type=int, default=1,
                    help="plans per pair, each played whole before the next: the protocol's budget of "
                         "50 env steps is 2")
    ap.add_argument("--costs", nargs="+", choices=("latent", "target", "margin"),
                    default=("latent", "target"),
                    help="the costs to search on; `target` and `margin` (the scene's success margin: the "
                         "largest error over its tolerance) need no raycasts, so the protocol's 300 x 30 "
                         "search costs seconds to a minute a pair")
    args = ap.parse_args()
    wm, env, pairs = load_pairs(args.ckpt, args.data, args.pairs, args.seed)
    model = wm.model
    offset, fs = OFFSET, model.cfg.predictor.frameskip
    latent = LatentEnv(model, wm.action_mean, wm.action_std)
    gen = torch.Generator().manual_seed(args.seed)
    shape = (offset // fs, fs * len(wm.action_mean))
    out = {name: [] for name in args.costs}
    data_reached, data_dist, start_dist = [], [], []
    for i in progress_bar(range(len(pairs.rows)), desc="pairs", unit="pair"):
        start, goal = pairs.start_state[i], pairs.goal_state[i]
        goal_target = env.target_of(goal)
        with torch.no_grad():
            zg = model.encode(pairs.goal_cloud[i][None])[0]

        def raw(plans):  # as the env gets them
            return latent.raw_actions(plans).reshape(len(plans), offset, -1).numpy()

        def cost(name, played):
            def score(plans):  # each candidate replayed from the start after the steps already played,
                # as a state without the block's velocity would not restore the scene
                ends = []  # the final scan (latent), target distance (target) or margin (margin)
                for a in raw(plans):
                    cloud, t, _ = play(env, start, goal, np.concatenate([played, a]), sense=name == "latent")
                    ends.append(cloud if name == "latent" else float(np.linalg.norm(t - goal_target))
                                if name == "target" else env.scene.success_margin(env.scene.get_state(), goal))
                if name != "latent":
                    return np.array(ends)
                with torch.no_grad():
                    z = model.encode(torch.stack(ends))
                return (z - zg).square().sum(-1).numpy()
            return score

        for name in out:
            played = np.zeros((0, len(wm.action_mean)), np.float32)
            for _ in range(args.replans):  # plan, play the whole plan, replan from where it ended
                plan = simulated_cem(cost(name, played), shape, args.samples, args.iterations, args.elites, gen)
                played = np.concatenate([played, raw(plan[None])[0]])
                _, t, reached = play(env, start, goal, played, sense=False)
                if reached:
                    break
            out[name].append((reached, float(np.linalg.norm(t - goal_target))))
        _, t, reached = play(env, start, goal, pairs.raw_actions[i].numpy(), sense=False)
        data_reached.append(reached)
        data_dist.append(float(np.linalg.norm(t - goal_target)))
        start_dist.append(float(np.linalg.norm(env.target_of(start) - goal_target)))

    n = len(pairs.rows)
    print(f"\n{wm.scene}, {n} pairs, CEM in the simulator ({args.samples} samples x {args.iterations} "
          f"iterations, top {args.elites}, {args.replans} plan(s) of {offset} steps):")
    print("| cost | goal reached % | median final target distance |")
    print("|---|---|---|")
    for name, rows in out.items():
        print(f"| {name} | {100 * np.mean([r for r, _ in rows]):.1f} | {np.median([d for _, d in rows]):.3f} |")
    print(f"| the data's own actions | {100 * np.mean(data_reached):.1f} | {np.median(data_dist):.3f} |")
    print(f"| (the start) | | {np.median(start_dist):.3f} |")


if __name__ == "__main__":
    main()
